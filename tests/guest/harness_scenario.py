"""Runs INSIDE the QEMU guest (tools/vcan_guest.py): the harness on real SocketCAN.

1. the example C joint (examples/c_joint) as joint-3 on vcan0/vcan1: the joint
   suite of `robot-emu conformance joint-3` against it;
2. examples/scenarios_socketcan/error_frames.yaml with `robot-emu test
   --external joint-3`: every axis moves, the C joint in joint-3's place and the
   other eight nodes started by the harness, with error frames sent onto both
   buses mid-move. One short run holds both claims (a foreign joint, a fault only
   SocketCAN has): a cycle costs some 200 ms under TCG.

Environment: GUEST_C_JOINT (the binary, built on the host), GUEST_CONFORMANCE_CONF
and GUEST_SCENARIO_CONF (its config files), GUEST_SCENARIO_TIMEOUT_MS and
GUEST_PREPARED (`robot-emu test --write-prepared` on the host: validating the gains
takes minutes under TCG).  What the host checks is copied into $GUEST_OUT.  Exit
status: 0 (the host judges).
"""
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from robot_emu.guest import stop_process

ROOT = Path(__file__).resolve().parents[2]
OUT = Path(os.environ.get("GUEST_OUT", "/run/guest-results"))
SCRATCH = Path(os.environ.get("TMPDIR", "/tmp"))
SCENARIO = ROOT / "examples" / "scenarios_socketcan" / "error_frames.yaml"


def scenario_args(timeout_ms: str) -> list[str]:
    """`robot-emu test` arguments of the guest's run (the host prepares with the same
    ones: --write-prepared)."""
    return [str(SCENARIO), "--external", "joint-3", "--pacing", "lockstep",
            "--startup-timeout-s", "900", "--timeout-ms", timeout_ms]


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


def run_robot_emu(name: str, args: list[str]) -> int:
    """`robot-emu ARGS`; its output and exit status as OUT/NAME.stdout, NAME.exit."""
    r = subprocess.run([sys.executable, "-m", "robot_emu", *args],
                       capture_output=True, text=True, cwd=ROOT)
    (OUT / f"{name}.stdout").write_text(r.stdout + r.stderr)
    (OUT / f"{name}.exit").write_text(str(r.returncode))
    return r.returncode


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    joint = start_joint(os.environ["GUEST_CONFORMANCE_CONF"], "c_joint.conformance.stderr")
    run_robot_emu("conformance", ["conformance", "joint-3", "--interface", "socketcan",
                                  "--startup-timeout-s", "120",
                                  "--junit", str(OUT / "conformance.xml"),
                                  "--json", str(OUT / "conformance.json")])
    stop_process(joint, grace_s=10)

    joint = start_joint(os.environ["GUEST_SCENARIO_CONF"], "c_joint.scenario.stderr")
    results = SCRATCH / "scenario"
    code = run_robot_emu("scenario", [
        "test", *scenario_args(os.environ["GUEST_SCENARIO_TIMEOUT_MS"]),
        "--prepared", os.environ["GUEST_PREPARED"],
        "--out", str(results), "--jobs", "1", "--no-capture"])
    stop_process(joint, grace_s=10)
    if code != 0:                          # a failed run's node logs, flat
        for log in sorted(results.glob("*/logs/*.log")):
            shutil.copy(log, OUT / f"scenario.{log.name}")
    for record in results.glob("*/record.json"):
        shutil.copy(record, OUT / "scenario.record.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
