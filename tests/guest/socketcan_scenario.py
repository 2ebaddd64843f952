"""Runs INSIDE the QEMU guest (tools/vcan_guest.py): the emulator on real SocketCAN.

1. candump -L records vcan0 (robot bus) and vcan1 (plant bus), each alone and
   both into one log;
2. `robot-emu launch --run-config $GUEST_RUN_CONFIG --record launch.mcap` runs the
   nine processes in lockstep on socketcan beside a recorder (the host prepared
   that configuration: validating gains and the model's extrema take seconds on
   the host, many minutes in the guest);
3. once the robot is cycling, cansend/cangen inject bad frames onto vcan0;
4. canplayer plays $GUEST_PLAY_LOG (a capture the host converted to a candump
   log) onto vcan0, and again remapped `vcan1=vcan0`, while `robot-emu record`
   records both buses;
5. a recorder stopped with SIGSTOP while cangen floods vcan0 must count the
   frames its socket dropped;
6. cansend sends frames python-can's candump reader and logger would change while
   candump -L, `robot-emu record` and `python -m can.logger` record them;
7. everything the host test checks is copied, flat, into $GUEST_OUT.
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
BAD_COMMAND_RANGE = ("200##1" + "0100" + "017f" + ("ffffff7f" + "0000" + "0000") * 7  # q2d, torque, velocity
                     + "00000000")
INJECT = [
    ["cansend", "vcan0", "200##1010203"],            # COMMAND with 3 bytes
    ["cansend", "vcan0", "123#DEADBEEF"],            # unknown COB-ID
    ["cansend", "vcan0", BAD_COMMAND_RANGE],         # a past cycle, set-points beyond the limits
    ["cansend", "vcan0", "181##100"],                # STATUS of joint 1 with 1 byte
    ["cangen", "vcan0", "-I", "7F0", "-L", "8", "-n", "5", "-g", "5"],   # unknown IDs
    ["cangen", "vcan0", "-I", "200", "-L", "5", "-n", "3", "-g", "5"],   # classic, short COMMAND
]


# candump's socket buffer: with the default (~200 kB) a candump on the TCG guest,
# descheduled beside nine nodes and a recorder, once lost two cycles' frames
CANDUMP_BUFFER = str(16 << 20)


def wait_receiver(iface: str, timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        text = "".join(Path(p).read_text() for p in Path("/proc/net/can").glob("rcvlist_*"))
        if any(line.split()[:1] == [iface] for line in text.splitlines()):
            return
        time.sleep(0.1)
    raise SystemExit(f"no CAN receiver on {iface} after {timeout_s} s")


def start_recorder(out: Path, *args: str) -> subprocess.Popen:
    ready = SCRATCH / f"{out.stem}.ready"
    proc = subprocess.Popen([sys.executable, "-m", "robot_emu", "record", str(out),
                             "--interface", "socketcan", "--ready-file", str(ready), "--json",
                             "--quiet", *args],
                            stdout=open(OUT / f"{out.stem}.record.stdout", "w"),
                            stderr=open(OUT / f"{out.stem}.record.stderr", "w"))
    t_end = time.monotonic() + 600
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > t_end:
            raise SystemExit(f"recorder for {out.name} did not start")
        time.sleep(0.1)
    return proc


def play_and_record() -> None:
    """canplayer onto vcan0 as logged, then remapped onto vcan1, recorded by robot-emu."""
    play_log = os.environ["GUEST_PLAY_LOG"]
    # the log is an in-process lockstep run: hundreds of frames within a few ms. vcan
    # echoes every frame through the per-CPU backlog (netdev_max_backlog, 1000), which the
    # slow TCG guest can overflow; those drops reach no socket (softnet_stat counts them)
    Path("/proc/sys/net/core/netdev_max_backlog").write_text("100000\n")
    # and a socket buffer that holds the whole burst whichever way the recorder asks
    # for it (SO_RCVBUF is capped by rmem_max, SO_RCVBUFFORCE is not)
    for knob in ("rmem_max", "rmem_default"):
        Path(f"/proc/sys/net/core/{knob}").write_text(f"{64 << 20}\n")
    softnet = Path("/proc/net/softnet_stat").read_text()
    rec = start_recorder(OUT / "played.mcap")
    subprocess.run(["canplayer", "-I", play_log], check=True, timeout=600)
    subprocess.run(["canplayer", "-I", play_log, "vcan1=vcan0"], check=True, timeout=600)
    time.sleep(1.0)
    rec.send_signal(signal.SIGINT)
    (OUT / "played.exit").write_text(f"{rec.wait(timeout=300)}\n")
    (OUT / "softnet_stat.txt").write_text(softnet + "--\n" + Path("/proc/net/softnet_stat").read_text())


FLOOD_FRAMES = 5000


def recorder_drops() -> None:
    """A stalled recorder with a small socket buffer: the kernel drops, the recorder counts."""
    rec = start_recorder(OUT / "drops.mcap", "--buses", "robot", "--receive-buffer-kib", "64",
                         "--no-decode")
    rec.send_signal(signal.SIGSTOP)
    subprocess.run(["cangen", "vcan0", "-I", "7F1", "-L", "8", "-D", "i", "-g", "0",
                    "-n", str(FLOOD_FRAMES)], check=True, timeout=600)
    rec.send_signal(signal.SIGCONT)
    time.sleep(2.0)
    rec.send_signal(signal.SIGINT)
    (OUT / "drops.exit").write_text(f"{rec.wait(timeout=300)}\n")


# frames whose meaning python-can's own candump reader and logger changed: a remote
# frame asking for 5 bytes, 8 bytes with a raw DLC of 0xD, an extended id, and an error
# frame of class "controller problem" (RX buffer overflow in data[1])
FOREIGN = ["123#R5", "124#0011223344556677_D", "1F334455#0102", "20000004#0001000000000000"]


def receivers(iface: str) -> int:
    text = "".join(Path(p).read_text() for p in Path("/proc/net/can").glob("rcvlist_*"))
    return sum(1 for line in text.splitlines() if line.split()[:1] == [iface])


def foreign_frames() -> None:
    """cansend (another process) sends FOREIGN onto vcan0 while candump -L, robot-emu
    record and python-can's own logger (python -m can.logger, .mcap through the plugin)
    each record them."""
    rec = start_recorder(OUT / "foreign.mcap", "--buses", "robot", "--no-decode")
    before = receivers("vcan0")
    # every data frame (0:0) and every error class (#FFFFFFFF); candump's -e is for its
    # human-readable views and refuses -L
    dump = subprocess.Popen(["stdbuf", "-oL", "candump", "-L", "vcan0,0:0,#FFFFFFFF"],
                            stdout=open(OUT / "foreign.log", "w"),
                            stderr=open(OUT / "foreign_candump.stderr", "w"))
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcan", "-c",
                               "vcan0", "--fd", "-f", str(OUT / "foreign_logger.mcap")],
                              stdout=open(OUT / "foreign_logger.stdout", "w"),
                              stderr=open(OUT / "foreign_logger.stderr", "w"))
    # each listens to data frames (rcvlist_all) and to error frames (rcvlist_err)
    t_end = time.monotonic() + 300
    while receivers("vcan0") < before + 4:
        if time.monotonic() > t_end or dump.poll() is not None or logger.poll() is not None:
            raise SystemExit("candump or python -m can.logger did not start listening")
        time.sleep(0.1)
    for frame in FOREIGN:
        subprocess.run(["cansend", "vcan0", frame], check=True, timeout=60)
    time.sleep(1.0)
    for proc in (dump, logger, rec):
        proc.send_signal(signal.SIGINT)
    for name, proc in (("foreign_candump", dump), ("foreign_logger", logger),
                       ("foreign", rec)):
        (OUT / f"{name}.exit").write_text(f"{proc.wait(timeout=300)}\n")


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    dumps = []
    for iface in ("vcan0", "vcan1"):
        dumps.append(subprocess.Popen(["stdbuf", "-oL", "candump", "-L", "-r", CANDUMP_BUFFER, iface],
                                      stdout=open(OUT / f"{iface}.log", "w")))
        wait_receiver(iface)
    dumps.append(subprocess.Popen(["stdbuf", "-oL", "candump", "-L", "-r", CANDUMP_BUFFER, "vcan0", "vcan1"],
                                  stdout=open(OUT / "both.log", "w")))
    run = SCRATCH / "launch"
    launch = subprocess.Popen(
        [sys.executable, "-m", "robot_emu", "launch", "--run-config",
         os.environ["GUEST_RUN_CONFIG"], "--out", str(run), "--record", str(OUT / "launch.mcap")],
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
    play_and_record()
    recorder_drops()
    foreign_frames()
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
