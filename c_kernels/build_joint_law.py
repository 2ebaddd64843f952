"""cffi build script (out-of-line API mode) for the joint law.

The one law source is compiled twice, as static libraries with the strict
flags (the fixed-point one also with -mgeneral-regs-only, so no floating
point can hide in it): ``jl_float`` and ``jl_fixed``; the fixed one also holds
the joint's cycle on wire payloads (joint_wire.c, integer only as well).  They are linked into
the private module ``c_kernels._joint_law`` together with the host's SI <-> Q
conversions (``jl_host``) and the host-only timing helpers; the cffi glue itself is built with the compiler's default flags,
since generated code is not -pedantic clean.  The cdef is read from
joint_law.h and joint_wire.h between their CDEF markers, so the headers are the
single declaration of the C interface.
"""
import platform
from pathlib import Path

from cffi import FFI

HERE = Path(__file__).resolve().parent
STRICT_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
# x86 and AArch64 GCC/Clang know the flag; elsewhere the fixed variant still
# builds, it is just not proven float-free by the compiler.
GENERAL_REGS_ONLY = (["-mgeneral-regs-only"]
                     if platform.machine().lower() in ("x86_64", "amd64", "aarch64", "arm64")
                     else [])

# setuptools build_clib entries: (name, build_info), paths relative to the project root.
C_LIBRARIES = [
    ("jl_float", {"sources": ["c_kernels/joint_law_float.c"],
                  "include_dirs": ["c_kernels"], "cflags": STRICT_FLAGS}),
    ("jl_fixed", {"sources": ["c_kernels/joint_law_fixed.c", "c_kernels/joint_wire.c"],
                  "include_dirs": ["c_kernels"],
                  "cflags": STRICT_FLAGS + GENERAL_REGS_ONLY}),
    # the host's SI <-> Q conversions (floating point: not in the DSP kernel)
    ("jl_host", {"sources": ["c_kernels/joint_host.c"],
                 "include_dirs": ["c_kernels"], "cflags": STRICT_FLAGS}),
]


def read_cdef(header: Path) -> str:
    text = header.read_text()
    begin, end = "/* CDEF BEGIN */", "/* CDEF END */"
    return text[text.index(begin) + len(begin):text.index(end)]


HEADERS = ("joint_law.h", "joint_wire.h", "joint_host.h")
PREAMBLE = "".join(f'#include "{h}"\n' for h in HEADERS)


def cdef(source_dir: Path = HERE) -> str:
    return "".join(read_cdef(source_dir / h) for h in HEADERS)


ffibuilder = FFI()
ffibuilder.cdef(cdef())
ffibuilder.set_source(
    "c_kernels._joint_law",
    PREAMBLE,
    sources=["c_kernels/joint_law_bench.c"],
    include_dirs=[str(HERE)],
    libraries=[name for name, _ in C_LIBRARIES] + ["m"],
)

