"""cffi build script (out-of-line API mode) for the plant's RK4 stages.

``rk4.c`` is compiled as a static library with the strict flags and
``-ffp-contract=off`` (no fused multiply-add: every operation rounds as numpy's
does, so the plant integrates to the bit what the numpy formulation did), and
linked into the private module ``plant._rk4``.  The cdef is read from rk4.h
between its CDEF markers.  It lives in the plant package, not in c_kernels (the
joint law's): the plant shares no code with a controller.
"""
from pathlib import Path

from cffi import FFI

from build_joint_law import STRICT_FLAGS, read_cdef   # setup.py puts c_kernels on sys.path

HERE = Path(__file__).resolve().parent
FP_FLAGS = ["-ffp-contract=off", "-fno-fast-math"]

C_LIBRARIES = [
    ("plant_rk4", {"sources": ["plant/rk4.c"], "include_dirs": ["plant"],
                   "cflags": STRICT_FLAGS + FP_FLAGS}),
]

ffibuilder = FFI()
ffibuilder.cdef(read_cdef(HERE / "rk4.h"))
ffibuilder.set_source(
    "plant._rk4",
    '#include "rk4.h"',
    include_dirs=[str(HERE)],
    libraries=[name for name, _ in C_LIBRARIES] + ["m"],
    extra_compile_args=FP_FLAGS,
)
