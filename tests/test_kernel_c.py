"""The C kernel as C: strict compilation, no floating point and no libm in the
fixed variant and the joint's wire cycle, no globals, and a run under AddressSanitizer and
UndefinedBehaviorSanitizer (tests/c/sanitize_joint_law.c)."""
import platform
import shutil
import subprocess
from pathlib import Path

import pytest

from c_kernels import SOURCE_DIR
from conftest import require

STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
DRIVER = Path(__file__).resolve().parent / "c" / "sanitize_joint_law.c"


def cc() -> str:
    compiler = shutil.which("gcc") or shutil.which("cc")
    require(compiler is not None, "no C compiler on PATH")
    return compiler


def compile_object(tmp_path: Path, source: str, extra: list[str]) -> Path:
    obj = tmp_path / (Path(source).stem + ".o")
    subprocess.run([cc(), *STRICT, "-O2", *extra, "-I", str(SOURCE_DIR), "-c",
                    str(SOURCE_DIR / source), "-o", str(obj)], check=True,
                   capture_output=True, text=True)
    return obj


def symbols(obj: Path) -> list[tuple[str, str]]:
    nm = shutil.which("nm")
    require(nm is not None, "nm (binutils) not on PATH")
    out = subprocess.run([nm, str(obj)], check=True, capture_output=True, text=True).stdout
    rows = []
    for line in out.splitlines():
        parts = line.split()
        rows.append((parts[-2], parts[-1]))  # (type letter, name)
    return rows


@pytest.mark.parametrize("source", ["joint_law_float.c", "joint_law_fixed.c", "joint_wire.c",
                                    "joint_host.c"])
@pytest.mark.parametrize("opt", ["-O0", "-O2", "-O3"])
def test_both_variants_compile_strict(tmp_path, source, opt):
    compile_object(tmp_path, source, [opt])


def test_fixed_variant_is_integer_only(tmp_path):
    require(platform.machine().lower() in ("x86_64", "amd64", "aarch64", "arm64"),
            "-mgeneral-regs-only is an x86/AArch64 flag")
    obj = compile_object(tmp_path, "joint_law_fixed.c", ["-mgeneral-regs-only"])
    rows = symbols(obj)
    undefined = [name for kind, name in rows if kind == "U"]
    assert undefined == [], f"fixed kernel calls out (libm/libc?): {undefined}"
    exported = {name for kind, name in rows if kind == "T"}
    assert {"jlq_step", "jlq_step_n", "jlq_reset"} <= exported
    assert not any(name.startswith("jlf_") for name in exported)


def test_wire_cycle_is_integer_only_and_calls_only_the_fixed_law(tmp_path):
    require(platform.machine().lower() in ("x86_64", "amd64", "aarch64", "arm64"),
            "-mgeneral-regs-only is an x86/AArch64 flag")
    rows = symbols(compile_object(tmp_path, "joint_wire.c", ["-mgeneral-regs-only"]))
    assert [name for kind, name in rows if kind == "U"] == ["jlq_step"]
    assert {name for kind, name in rows if kind == "T"} == {"jlw_step", "jlw_status_torque"}


def test_general_regs_only_really_rejects_floating_point(tmp_path):
    # The flag is a real guard: any float operation in that build is an error.
    require(platform.machine().lower() in ("x86_64", "amd64", "aarch64", "arm64"),
            "-mgeneral-regs-only is an x86/AArch64 flag")
    probe = tmp_path / "probe.c"
    probe.write_text("double twice(double x) { return 2.0 * x; }\n")
    result = subprocess.run([cc(), *STRICT, "-mgeneral-regs-only", "-c", str(probe),
                             "-o", str(tmp_path / "probe.o")], capture_output=True, text=True)
    assert result.returncode != 0


@pytest.mark.parametrize("source", ["joint_law_float.c", "joint_law_fixed.c", "joint_wire.c",
                                    "joint_host.c"])
def test_kernel_has_no_globals(tmp_path, source):
    obj = compile_object(tmp_path, source, ["-O2"])
    data = [(kind, name) for kind, name in symbols(obj) if kind in "DdBbCcGgSs"]
    assert data == [], f"kernel keeps state outside the caller's struct: {data}"


def test_kernel_under_address_and_ub_sanitizers(tmp_path):
    exe = tmp_path / "sanitize_joint_law"
    build = subprocess.run(
        [cc(), "-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", "-g",
         "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
         "-I", str(SOURCE_DIR), str(DRIVER),
         str(SOURCE_DIR / "joint_law_float.c"), str(SOURCE_DIR / "joint_law_fixed.c"),
         "-o", str(exe)], capture_output=True, text=True)
    require(build.returncode == 0 or "sanitize" not in build.stderr,
            f"compiler lacks sanitizer runtimes: {build.stderr[-300:]}")
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=300,
                         env={"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0",
                              "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"})
    assert run.returncode == 0, run.stdout + run.stderr
    assert "runtime error" not in run.stderr and "AddressSanitizer" not in run.stderr
    checks = int(run.stdout.split("checks=")[1].split()[0])
    assert checks > 1_000_000 and "failures=0" in run.stdout
