"""Runs INSIDE the QEMU guest (tools/vcan_guest.py): the harness on real SocketCAN.

1. the example C joint (examples/c_joint) as joint-3 on vcan0/vcan1: the joint
   suite of `robot-emu conformance joint-3` against it;
2. the shipped default move (examples/scenarios/default_move.yaml) with
   `robot-emu test --interface socketcan --external joint-3`: the other eight
   nodes started by the harness, the C joint in joint-3's place;
3. examples/scenarios_socketcan/error_frames.yaml: the nine nodes of the project
   with error frames sent onto both buses mid-move.

Environment: GUEST_C_JOINT (the binary, built on the host), GUEST_CONFORMANCE_CONF
and GUEST_SCENARIO_CONF (its config files), GUEST_SCENARIO_TIMEOUT_MS, and
GUEST_PREPARED_DEFAULT_MOVE / GUEST_PREPARED_ERROR_FRAMES (`robot-emu test
--write-prepared` on the host: validating the gains takes minutes under TCG).  What the
host checks is copied into $GUEST_OUT.  Exit status: 0 (the host judges).
"""
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OUT = Path(os.environ.get("GUEST_OUT", "/run/guest-results"))
SCRATCH = Path(os.environ.get("TMPDIR", "/tmp"))


def start_joint(conf: str, log: str) -> subprocess.Popen:
    proc = subprocess.Popen([os.environ["GUEST_C_JOINT"], "--config", conf],
                            stdout=subprocess.DEVNULL, stderr=open(OUT / log, "w"))
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end:       # its sockets are bound: it is on the bus
        text = "".join(p.read_text() for p in Path("/proc/net/can").glob("rcvlist_*"))
        if "vcan1" in text and proc.poll() is None:
            return proc
        time.sleep(0.05)
    raise SystemExit(f"the C joint did not come up: {(OUT / log).read_text()}")


def stop_joint(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def default_move_args(timeout_ms: str) -> list[str]:
    """`robot-emu test` arguments of the default move with the C joint as joint-3 (the
    host prepares with the same ones: --write-prepared)."""
    return [str(ROOT / "examples" / "scenarios" / "default_move.yaml"),
            "--interface", "socketcan", "--external", "joint-3", "--pacing", "lockstep",
            "--startup-timeout-s", "900", "--timeout-ms", timeout_ms]


def error_frames_args(timeout_ms: str) -> list[str]:
    return [str(ROOT / "examples" / "scenarios_socketcan" / "error_frames.yaml"),
            "--pacing", "lockstep", "--startup-timeout-s", "900", "--timeout-ms", timeout_ms]


def keep_logs(results: Path, name: str) -> None:
    """A failed run's node logs, flat, for the host's message."""
    for log in sorted(results.glob("*/logs/*.log")):
        shutil.copy(log, OUT / f"{name}.{log.name}")


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    joint = start_joint(os.environ["GUEST_CONFORMANCE_CONF"], "c_joint.conformance.stderr")
    r = subprocess.run([sys.executable, "-m", "robot_emu", "conformance", "joint-3",
                        "--interface", "socketcan", "--startup-timeout-s", "120",
                        "--junit", str(OUT / "conformance.xml"),
                        "--json", str(OUT / "conformance.json")],
                       capture_output=True, text=True, cwd=ROOT)
    (OUT / "conformance.stdout").write_text(r.stdout + r.stderr)
    (OUT / "conformance.exit").write_text(str(r.returncode))
    stop_joint(joint)

    joint = start_joint(os.environ["GUEST_SCENARIO_CONF"], "c_joint.scenario.stderr")
    results = SCRATCH / "scenario"
    timeout_ms = os.environ["GUEST_SCENARIO_TIMEOUT_MS"]
    r = subprocess.run([sys.executable, "-m", "robot_emu", "test",
                        *default_move_args(timeout_ms),
                        "--prepared", os.environ["GUEST_PREPARED_DEFAULT_MOVE"],
                        "--out", str(results), "--jobs", "1", "--no-capture"],
                       capture_output=True, text=True, cwd=ROOT)
    (OUT / "scenario.stdout").write_text(r.stdout + r.stderr)
    (OUT / "scenario.exit").write_text(str(r.returncode))
    stop_joint(joint)
    if r.returncode != 0:
        keep_logs(results, "scenario")
    for name, target in (("junit.xml", "scenario.junit.xml"),
                         ("default_move/record.json", "scenario.record.json")):
        if (results / name).exists():
            shutil.copy(results / name, OUT / target)

    results = SCRATCH / "error_frames"
    r = subprocess.run([sys.executable, "-m", "robot_emu", "test",
                        *error_frames_args(timeout_ms),
                        "--prepared", os.environ["GUEST_PREPARED_ERROR_FRAMES"],
                        "--out", str(results), "--jobs", "1", "--no-capture"],
                       capture_output=True, text=True, cwd=ROOT)
    (OUT / "error_frames.stdout").write_text(r.stdout + r.stderr)
    (OUT / "error_frames.exit").write_text(str(r.returncode))
    if r.returncode != 0:
        keep_logs(results, "error_frames")
    if (results / "error_frames" / "record.json").exists():
        shutil.copy(results / "error_frames" / "record.json", OUT / "error_frames.record.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
