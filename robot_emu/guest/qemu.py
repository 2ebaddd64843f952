"""Running one command in the guest: its environment, its script, QEMU itself (killed
on timeout, interrupt or exception, and with its parent)."""
from __future__ import annotations

import dataclasses
import os
import shlex
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable

from robot_bus.realtime import die_with_parent

from .cache import (GUEST_RESULTS, GUEST_SCRATCH, GuestError, KERNEL_CMDLINE, POLL_S,
                    PrerequisiteError, TIMEOUT_EXIT, _missing_message, _read_current, cache_dir,
                    missing_packages)
from .initramfs import initramfs_path


@dataclasses.dataclass
class GuestResult:
    """What one command did in the guest.

    returncode is the command's exit status (124 with timed_out=True if the
    timeout struck first); boot_s is host wall time from QEMU start until the
    guest was about to run the command; wall_s is host wall time for the
    whole run.
    """
    returncode: int
    stdout: str
    stderr: str
    boot_s: float
    wall_s: float
    timed_out: bool = False


ENV_PASSTHROUGH = ("PATH", "HOME", "LANG", "LC_ALL", "LC_CTYPE", "VIRTUAL_ENV", "PYTHONPATH",
                   "CI")


def guest_env(extra: dict | None = None) -> dict[str, str]:
    """The command's environment in the guest (see the module docstring)."""
    env = {k: os.environ[k] for k in ENV_PASSTHROUGH if k in os.environ}
    env.setdefault("PATH", "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin")
    env.setdefault("HOME", "/root")
    env["TMPDIR"] = GUEST_SCRATCH
    env["MPLCONFIGDIR"] = GUEST_SCRATCH + "/matplotlib"
    env["ROBOT_EMU_IN_GUEST"] = "1"
    # QEMU 7.2's TCG emulation of AVX2 crashes numpy's AVX2 sort (np.argsort ->
    # SIGSEGV, seen in Debian 12's qemu-system-x86): keep numpy below x86-64-v3.
    env["NPY_DISABLE_CPU_FEATURES"] = "X86_V3"
    for k, v in (extra or {}).items():
        if not k or "=" in k:
            raise ValueError(f"bad environment variable name: {k!r}")
        env[str(k)] = str(v)
    return env


def _command_script(argv: list[str], cwd: str, env: dict[str, str]) -> str:
    envcmd = "/usr/bin/env" if os.path.exists("/usr/bin/env") else "env"
    assigns = " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())
    return (f"# written by robot_emu.guest, run by the guest's /init under chroot\n"
            f"exec </dev/null >{GUEST_RESULTS}/stdout 2>{GUEST_RESULTS}/stderr\n"
            f"cd {shlex.quote(cwd)} || exit 125\n"
            f"exec {envcmd} -i {assigns} {' '.join(shlex.quote(a) for a in argv)}\n")


def _pdeathsig() -> None:  # runs in the child between fork and exec
    die_with_parent(signal.SIGKILL)


def stop_process(proc: subprocess.Popen, grace_s: float = 3.0) -> None:
    """SIGTERM, then SIGKILL after grace_s: QEMU here, a foreign node in a guest run."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


RUN_DIR_PREFIX = "vcan-guest-"


def _remove_stale_run_dirs() -> None:
    """Remove results dirs left by runs whose process was SIGKILLed (QEMU
    itself dies with its parent through PR_SET_PDEATHSIG)."""
    tmp = Path(tempfile.gettempdir())
    for p in tmp.glob(RUN_DIR_PREFIX + "*-*"):
        pid = p.name[len(RUN_DIR_PREFIX):].split("-", 1)[0]
        if not pid.isdigit() or not p.is_dir():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except PermissionError:
            pass


def run_in_guest(argv: list[str], *, timeout_s: float, cwd: str | None = None,
                 env: dict | None = None, memory_mb: int = 1024, smp: int = 2,
                 keep_logs: str | os.PathLike | None = None,
                 on_output: Callable[[str, bytes], None] | None = None) -> GuestResult:
    """Boot a guest, run argv there, power it off, and return the result.

    timeout_s bounds the whole run (boot included); on expiry QEMU is killed
    and the result has returncode 124 and timed_out=True. cwd defaults to the
    host's current directory (the same path in the guest). env adds to (and
    overrides) guest_env(). keep_logs copies the console log, the QEMU
    command line and the result files into that directory. on_output, if
    given, is called with ("stdout"|"stderr", bytes) as output arrives.
    Raises PrerequisiteError if a package or the prepared cache is missing,
    GuestError if the guest died without an exit status.
    """
    if not argv:
        raise ValueError("argv is empty")
    t0 = time.monotonic()
    missing = missing_packages()
    if missing:
        raise PrerequisiteError(_missing_message(missing))
    manifest = _read_current(cache_dir())
    if manifest is None:
        raise PrerequisiteError(f"no guest kernel prepared in {cache_dir()}: "
                                "run python3 tools/vcan_guest.py --prepare")
    initrd = initramfs_path(manifest, build=True)
    cwd = os.path.abspath(cwd if cwd is not None else os.getcwd())
    _remove_stale_run_dirs()
    results = Path(tempfile.mkdtemp(prefix=f"{RUN_DIR_PREFIX}{os.getpid()}-"))
    proc = None
    try:
        (results / "cmd.sh").write_text(_command_script(list(map(str, argv)), cwd, guest_env(env)))
        console = results / "console.log"
        qemu = ["qemu-system-x86_64", "-accel", "tcg", "-cpu", "max",
                "-m", str(int(memory_mb)), "-smp", str(int(smp)),
                "-nodefaults", "-no-user-config", "-display", "none", "-vga", "none",
                "-monitor", "none", "-serial", f"file:{console}",
                "-no-reboot", "-nic", "none",
                "-kernel", str(Path(manifest["dir"]) / manifest["kernel"]), "-initrd", str(initrd),
                "-append", KERNEL_CMDLINE,
                "-fsdev", "local,id=r,path=/,security_model=passthrough,readonly=on,multidevs=remap",
                "-device", "virtio-9p-pci,fsdev=r,mount_tag=hostroot",
                "-fsdev", f"local,id=o,path={results},security_model=none",
                "-device", "virtio-9p-pci,fsdev=o,mount_tag=results"]
        (results / "qemu.cmdline").write_text(shlex.join(qemu) + "\n")
        qemu_err = open(results / "qemu.stderr", "wb")
        t_start = time.monotonic()
        proc = subprocess.Popen(qemu, stdin=subprocess.DEVNULL, stdout=qemu_err,
                                stderr=qemu_err, start_new_session=True,
                                preexec_fn=_pdeathsig)
        qemu_err.close()
        deadline = t0 + timeout_s
        offsets = {"stdout": 0, "stderr": 0}
        boot_s = float("nan")
        timed_out = False

        def pump() -> None:
            if on_output is None:
                return
            for name in offsets:
                try:
                    with open(results / name, "rb") as f:
                        f.seek(offsets[name])
                        data = f.read()
                except FileNotFoundError:
                    continue
                if data:
                    offsets[name] += len(data)
                    on_output(name, data)

        while proc.poll() is None:
            if boot_s != boot_s and (results / "booted").exists():
                boot_s = time.monotonic() - t_start
            pump()
            if time.monotonic() >= deadline:
                timed_out = True
                stop_process(proc)
                break
            time.sleep(POLL_S)
        if boot_s != boot_s and (results / "booted").exists():
            boot_s = time.monotonic() - t_start
        pump()
        wall_s = time.monotonic() - t0

        def read(name: str) -> str:
            try:
                return (results / name).read_bytes().decode("utf-8", "replace")
            except FileNotFoundError:
                return ""

        status = read("status").strip()
        if keep_logs is not None:
            keep = Path(keep_logs)
            keep.mkdir(parents=True, exist_ok=True)
            for p in results.iterdir():
                if p.is_file():
                    shutil.copyfile(p, keep / p.name)
        if timed_out and not status:
            return GuestResult(TIMEOUT_EXIT, read("stdout"), read("stderr"), boot_s, wall_s,
                               timed_out=True)
        if not status:
            tail = "\n".join(read("console.log").splitlines()[-15:])
            why = read("guest-error").strip() or f"QEMU exited with {proc.returncode}"
            qerr = read("qemu.stderr").strip()
            raise GuestError(f"the guest gave no exit status: {why}"
                             + (f"\nqemu: {qerr}" if qerr else "")
                             + (f"\nconsole tail:\n{tail}" if tail else
                                "\nthe console is empty: the kernel never started "
                                "(too little --memory-mb?)"))
        return GuestResult(int(status), read("stdout"), read("stderr"), boot_s, wall_s)
    finally:
        if proc is not None:
            stop_process(proc)
        shutil.rmtree(results, ignore_errors=True)
