"""Runs INSIDE the QEMU guest (tools/vcan_guest.py): the emulator on real SocketCAN.

1. candump -L records vcan0 (robot bus) and vcan1 (plant bus);
2. `robot-emu launch --run-config $GUEST_RUN_CONFIG` runs the nine processes in
   lockstep on socketcan (the host prepared that configuration: validating gains
   and the model's extrema take seconds on the host, many minutes in the guest);
3. once the robot is cycling, cansend/cangen inject bad frames onto vcan0;
4. everything the host test checks is copied, flat, into $GUEST_OUT.
Exit status: the launcher's.
"""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = Path(os.environ.get("GUEST_OUT", "/run/guest-results"))
SCRATCH = Path(os.environ.get("TMPDIR", "/tmp"))

# Frames that must be rejected (and counted) while the robot runs.
# COMMAND: cycle 1, mode TRACK, all axes enabled, q2d = 128 rad (raw 0x7fffffff) on every axis
BAD_COMMAND_RANGE = "200##1" + "0100" + "017f" + ("ffffff7f" + "0000") * 7 + "0000"
INJECT = [
    ["cansend", "vcan0", "200##1010203"],            # COMMAND with 3 bytes
    ["cansend", "vcan0", "123#DEADBEEF"],            # unknown COB-ID
    ["cansend", "vcan0", BAD_COMMAND_RANGE],         # set-points far beyond the limits
    ["cansend", "vcan0", "181##100"],                # STATUS of joint 1 with 1 byte
    ["cangen", "vcan0", "-I", "7F0", "-L", "8", "-n", "5", "-g", "5"],   # unknown IDs
    ["cangen", "vcan0", "-I", "200", "-L", "5", "-n", "3", "-g", "5"],   # classic, short COMMAND
]


def wait_receiver(iface: str, timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        text = "".join(Path(p).read_text() for p in Path("/proc/net/can").glob("rcvlist_*"))
        if any(line.split()[:1] == [iface] for line in text.splitlines()):
            return
        time.sleep(0.1)
    raise SystemExit(f"no CAN receiver on {iface} after {timeout_s} s")


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    dumps = []
    for iface in ("vcan0", "vcan1"):
        dumps.append(subprocess.Popen(["stdbuf", "-oL", "candump", "-L", iface],
                                      stdout=open(OUT / f"{iface}.log", "w")))
        wait_receiver(iface)
    run = SCRATCH / "launch"
    launch = subprocess.Popen(
        [sys.executable, "-m", "robot_emu", "launch", "--run-config",
         os.environ["GUEST_RUN_CONFIG"], "--out", str(run)],
        stdout=open(OUT / "launch.stdout", "w"), stderr=open(OUT / "launch.stderr", "w"))
    # inject once the robot cycles: the first STATUS of joint 7 on the bus
    while True:
        first = subprocess.run(["candump", "-n", "1", "-T", "5000", "vcan0,187:7FF"],
                               capture_output=True, text=True, timeout=120)
        if first.stdout.strip():
            break
        if launch.poll() is not None:      # it ended (or died) before cycling
            (OUT / "first_status.txt").write_text("none\n")
            return launch.returncode or 1
    (OUT / "first_status.txt").write_text(first.stdout)
    injected = []
    for argv in INJECT:
        subprocess.run(argv, check=True, timeout=60)
        injected.append(" ".join(argv))
    (OUT / "injected.txt").write_text("\n".join(injected) + "\n")
    code = launch.wait(timeout=1800)
    time.sleep(0.5)
    for d in dumps:
        d.send_signal(signal.SIGINT)
        d.wait(timeout=30)
    for src, dst in ((run / "trace.npz", "trace.npz"), (run / "reports.json", "reports.json"),
                     (run / "logs" / "run_config.json", "run_config.json")):
        if src.exists():
            shutil.copyfile(src, OUT / dst)
    if (run / "nodes" / "robot-controller.npz").exists():
        shutil.copyfile(run / "nodes" / "robot-controller.npz", OUT / "robot-controller.npz")
    for log in (run / "logs").glob("*.stderr.log"):
        shutil.copyfile(log, OUT / log.name)
    return code


if __name__ == "__main__":
    sys.exit(main())
