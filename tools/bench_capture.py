#!/usr/bin/env python3
"""Capture benchmarks, one independent section each; every section prints a table.

    python tools/bench_capture.py                 # every section
    python tools/bench_capture.py --only replay   # one section
    python tools/bench_capture.py --quick         # CI-speed smoke of each

Sections:

- ``replay``: the timing error of ``robot-emu replay``'s scheduler
  (robot_bus.capture.replay.play) against python-can's ``can.MessageSync`` +
  ``bus.send``, on the same frames, in the same run, alternating, onto a
  host-local udp_multicast bus (hop_limit=0, a unique port) and onto
  ``virtual``.  The frames: a synthetic capture of 48-byte CAN FD frames
  1 ms apart (1 kHz), written to MCAP and read back.  Both are measured the
  same way: the instant right before ``bus.send`` minus the frame's due
  instant (start + (t_i - t_0) / speed).  MessageSync's start is taken when
  it pulls its first message, a moment after its own, so its errors read a
  little small, never large.  Four rows: the replay as the command runs it
  (SCHED_FIFO where permitted, 1 ns timer slack) and without real-time
  priority; MessageSync as python-can users get it (SCHED_OTHER, 50 us
  timer slack, gc on) and under the same SCHED_FIFO priority as ours, so the
  ratios compare like with like.  Medians over the repetitions.

- ``record``: frames/s the recorder sustains.  The write path alone
  (``Recorder`` + ``CaptureWriter`` fed from memory with synthetic emulator
  traffic, 23 cyclic frames per cycle; CPU time, per compression, raw frames
  only and with the decoded channels) and bytes per frame on disk; then
  ``robot-emu record`` end to end on udp_multicast (hop_limit=0, a unique
  port) against a sender at 16k/s (the full emulator), 50k/s and full speed:
  frames recorded, interface drops the recorder counted, frames lost.

A section is a function ``(args) -> None`` registered with ``@section("name")``;
add one without touching the others.
"""
from __future__ import annotations

import argparse
import array
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SECTIONS: dict[str, Callable[[argparse.Namespace], dict]] = {}   # name -> its --json part


def section(name: str):
    def register(fn):
        SECTIONS[name] = fn
        return fn
    return register


def unique_port() -> int:
    return random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000, 2)


# --- replay timing ----------------------------------------------------------------------------

def synthetic_capture(path: Path, n: int, spacing_ns: int = 1_000_000):
    """n COMMAND-sized CAN FD frames, spacing_ns apart, written to MCAP; read back."""
    from robot_bus.capture.frames import CapturedFrame
    from robot_bus.capture.reader import Capture
    from robot_bus.capture.writer import CaptureWriter
    t0 = time.time_ns()
    with CaptureWriter(path) as w:
        for i in range(n):
            w.write_frame(CapturedFrame(t0 + i * spacing_ns, "robot_bus", 0x200,
                                        (i % 65536).to_bytes(2, "little") + bytes(46), True,
                                        False, True))
    return list(Capture(path).frames())


def message_sync_run(frames, bus, channel: str) -> tuple[array.array, array.array]:
    """python-can's player loop: MessageSync + bus.send, measured like play()."""
    import can
    n = len(frames)
    msgs = [f.to_message(channel=channel) for f in frames]
    offsets = [f.time_ns - frames[0].time_ns for f in frames]
    err, dur = array.array("q", bytes(8 * n)), array.array("q", bytes(8 * n))
    perf = time.perf_counter_ns
    start = [0]

    def source():
        start[0] = perf()   # MessageSync took its playback start just before this pull
        yield from msgs

    i = 0
    for msg in can.MessageSync(source(), timestamps=True):
        t = perf()
        bus.send(msg)
        dur[i] = perf() - t
        err[i] = t - (start[0] + offsets[i])
        i += 1
    return err, dur


def under(fn, *, slack_1ns: bool, priority: int | None):
    """fn() with timer slack 1 ns and/or SCHED_FIFO ``priority``; both undone after."""
    from robot_bus.realtime import realtime_setup, set_timer_slack_ns, timer_slack_ns
    undo_slack = None
    if not slack_1ns:   # realtime_setup always sets the slack: keep the default here
        old = timer_slack_ns()
        undo_slack = lambda: set_timer_slack_ns(old)   # noqa: E731
    notes, undo = realtime_setup(priority=priority)
    if undo_slack is not None:
        undo_slack()
    try:
        return fn(), notes
    finally:
        undo()


def drained(bus) -> int:
    n = 0
    while bus.recv(0.05 if n == 0 else 0.01) is not None:
        n += 1
    return n


#: (label, scheduler, under SCHED_FIFO): the replay as the command runs it and
#: without real-time priority; MessageSync as python-can users get it and with
#: the same priority as ours
REPLAY_ROWS = (("robot-emu replay", "replay", True), ("robot-emu replay, no RT", "replay", False),
               ("MessageSync", "message_sync", False),
               ("MessageSync, SCHED_FIFO", "message_sync", True))
#: (numerator, denominator, what the ratio compares)
REPLAY_RATIOS = (("MessageSync", "robot-emu replay, no RT", "both SCHED_OTHER"),
                 ("MessageSync, SCHED_FIFO", "robot-emu replay", "both SCHED_FIFO"),
                 ("MessageSync", "robot-emu replay", "each as shipped"))


@section("replay")
def bench_replay(args) -> dict:
    from robot_bus.capture import replay as rp
    from robot_bus.transport import bus_config, open_bus
    n, reps = (1000, 1) if args.quick else (args.frames, args.reps)
    port = args.port or unique_port()
    with tempfile.TemporaryDirectory() as tmp:
        frames = synthetic_capture(Path(tmp) / "1khz.mcap", n)
    selected = rp.select_frames(frames, rp.Selection())
    transports = {"udp_multicast": bus_config("udp_multicast", robot_port=port),
                  "virtual": bus_config("virtual", f"bench-replay-{os.getpid()}")}
    results = {(t, r[0]): [] for t in transports for r in REPLAY_ROWS}
    print(f"replay timing: {n} frames at 1 kHz (48-byte CAN FD), {reps} repetition(s), "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs, RT rows at "
          f"SCHED_FIFO {args.rt_priority}; udp_multicast port {port} (hop_limit=0)", flush=True)
    refused = set()
    buses = {}
    try:
        for name, cfg in transports.items():
            buses[name] = (open_bus(cfg.robot, fd=True), open_bus(cfg.robot, fd=True))
        for rep in range(reps):
            for name, cfg in transports.items():
                sender, listener = buses[name]
                order = REPLAY_ROWS if rep % 2 == 0 else tuple(reversed(REPLAY_ROWS))
                for label, kind, rt in order:
                    priority = args.rt_priority if rt else None
                    steal0 = rp.host_steal_ns() or 0
                    if kind == "replay":
                        plan = rp.Plan.build(selected, rp.resolve_targets(["robot_bus"], {}, {}, cfg))
                        report, notes = under(lambda: rp.play(plan, {"robot_bus": sender}),
                                              slack_1ns=True, priority=priority)
                        err, dur = report.error_ns, report.send_ns
                    else:
                        (err, dur), notes = under(
                            lambda: message_sync_run(frames, sender, cfg.robot.channel),
                            slack_1ns=False, priority=priority)
                    steal = (rp.host_steal_ns() or 0) - steal0
                    refused.update(x for x in notes if x.startswith("no SCHED_FIFO"))
                    e, d = rp.TimingStats.of(err), rp.TimingStats.of(dur)
                    results[(name, label)].append((e.p50_ns, e.p99_ns, e.max_ns, d.p50_ns,
                                                   steal, drained(listener)))
                    print(f"  rep {rep + 1} {name:<13} {label:<24} p50 {e.p50_ns / 1e3:7.1f} "
                          f"p99 {e.p99_ns / 1e3:7.1f} max {e.max_ns / 1e3:8.1f} us, "
                          f"steal {steal / 1e6:.0f} ms",
                          file=sys.stderr, flush=True)
    finally:
        for pair in buses.values():
            for b in pair:
                b.shutdown()
    print()
    print(f"{'transport':<14} {'scheduler':<26} {'p50_us':>8} {'p99_us':>8} {'max_us':>9} "
          f"{'send_us':>8} {'steal_ms':>8} {'received':>10}")
    record = {"frames": n, "repetitions": reps, "rt_priority": args.rt_priority,
              "rt_refused": sorted(refused), "transports": {}}
    for name in transports:
        med = {}
        for label, _, _ in REPLAY_ROWS:
            rows = results[(name, label)]
            med[label] = [statistics.median(r[c] for r in rows) for c in range(5)]
            received = min(r[5] for r in rows)
            print(f"{name:<14} {label:<26} {med[label][0] / 1e3:8.1f} {med[label][1] / 1e3:8.1f} "
                  f"{med[label][2] / 1e3:9.1f} {med[label][3] / 1e3:8.1f} "
                  f"{med[label][4] / 1e6:8.0f} {received:>5}/{n}")
            record["transports"].setdefault(name, {})[label] = dict(
                zip(("error_p50_ns", "error_p99_ns", "error_max_ns", "send_p50_ns", "steal_ns"),
                    med[label]), received_min=received)
        for num, den, what in REPLAY_RATIOS:
            ratio = [med[num][c] / med[den][c] if med[den][c] else float("inf") for c in range(3)]
            print(f"{name:<14} {'ratio, ' + what:<26} {ratio[0]:7.0f}x {ratio[1]:7.1f}x "
                  f"{ratio[2]:8.1f}x")
    print("timing error = instant before bus.send - due instant (medians of the repetitions); "
          "ratio = MessageSync / robot-emu replay; send_us = bus.send's own time (p50); "
          "steal_ms = CPU time the hypervisor took during a run (all CPUs; stalls every "
          "process, RT or not); received = fewest frames a listener got in one run")
    if refused:
        print(f"note: {sorted(refused)[0]}: the RT rows ran without real-time priority")
    record["dense"] = dense_replay(args, rp, transports["udp_multicast"], open_bus)
    return record


def dense_replay(args, rp, cfg, open_bus) -> list[dict]:
    """A dense capture under SCHED_FIFO, with and without the replay's spin budget.

    Spinning through 50 us gaps keeps the CPU busy all the time; the kernel's
    RT throttling (sched_rt_runtime_us, 95 % of each second) then stops the
    process for ~50 ms.  The budget (replay.RT_BUSY_FRACTION) avoids that.
    """
    spacing_ns = 50_000
    n = (1 if args.quick else 3) * 1_000_000_000 // spacing_ns
    with tempfile.TemporaryDirectory() as tmp:
        frames = synthetic_capture(Path(tmp) / "20khz.mcap", n, spacing_ns)
    selected = rp.select_frames(frames, rp.Selection())
    plan = rp.Plan.build(selected, rp.resolve_targets(["robot_bus"], {}, {}, cfg))
    print()
    print(f"dense replay: {n} frames at 20 kHz onto udp_multicast, SCHED_FIFO {args.rt_priority}")
    print(f"{'spin budget':<32} {'p50_us':>8} {'p99_us':>8} {'max_us':>9} {'cpu_%':>6} {'steal_ms':>8}")
    bus = open_bus(cfg.robot, fd=True)
    rows = []
    try:
        for label, fraction in ((f"{rp.RT_BUSY_FRACTION:.0%} awake per 100 ms (default)", None),
                                ("none (spin through)", 1.0)):
            steal0 = rp.host_steal_ns() or 0
            cpu0 = time.process_time()
            report, _ = under(lambda: rp.play(plan, {"robot_bus": bus}, max_busy_fraction=fraction),
                              slack_1ns=True, priority=args.rt_priority)
            cpu = (time.process_time() - cpu0) / report.duration_s
            t = report.timing
            print(f"{label:<32} {t.p50_ns / 1e3:8.1f} {t.p99_ns / 1e3:8.1f} {t.max_ns / 1e3:9.1f} "
                  f"{cpu * 100:6.0f} {((rp.host_steal_ns() or 0) - steal0) / 1e6:8.0f}", flush=True)
            rows.append({"spin_budget": label, "frames": n, "p50_ns": t.p50_ns, "p99_ns": t.p99_ns,
                         "max_ns": t.max_ns, "cpu_fraction": cpu})
    finally:
        bus.shutdown()
    return rows


# ---------------------------------------------------------------- recording throughput

def _cycle_frames(k: int, t0_ns: int, robot: str, plant: str):
    """One emulator cycle's 23 cyclic frames (what the recorder sees 1000 times a second)."""
    from robot_bus import protocol as p
    from robot_bus.capture.frames import CapturedFrame
    out = [CapturedFrame(t0_ns, robot, p.SYNC_ID, p.encode_sync(k), True, False, True),
           CapturedFrame(t0_ns + 5_000, robot, p.COMMAND_ID,
                         p.encode_command(k, p.CommandMode.TRACK, 0x7F, [0.1 * k % 1] * 7,
                                          [1.0] * 7), True, False, True)]
    for a in p.JOINT_NODE_IDS:
        out.append(CapturedFrame(t0_ns + 10_000 + a, plant, p.SENSORS_BASE + a,
                                 p.encode_sensors(k, 0, 0.01 * a, 0.01 * a + 1e-4 * k, 0.5), True,
                                 False, True))
        out.append(CapturedFrame(t0_ns + 20_000 + a, plant, p.MOTOR_TORQUE_BASE + a,
                                 p.encode_motor_torque(k, 0, 0, 0.3 * a), True, False, True))
        out.append(CapturedFrame(t0_ns + 30_000 + a, robot, p.STATUS_BASE + a,
                                 p.encode_status(k, p.JointState.OPERATIONAL, 0, 0.01 * a, 0.5,
                                                 0.3 * a), True, False, True))
    return out


class _ListSource:
    drops = 0

    def __init__(self, name, role, frames):
        self.name, self.role, self.frames, self.i = name, role, frames, 0

    def fileno(self):
        return None

    def read(self, limit=512):
        batch = self.frames[self.i:self.i + limit]
        self.i += limit
        return batch

    def close(self):
        pass


def bench_write_path(n_cycles: int, reps: int, tmp: Path) -> list[dict]:
    """Recorder + CaptureWriter on one core, frames from memory: the recorder's own cost."""
    from robot_bus.capture.recorder import Recorder
    from robot_bus.capture.writer import CaptureWriter
    from robot_emu.capture_run import decoder_for_sources
    frames = [f for k in range(n_cycles)
              for f in _cycle_frames(k, 1_765_000_000_000_000_000 + k * 1_000_000, "vcan0", "vcan1")]
    rows = []
    for compression in ("zstd", "lz4", "none"):
        for decode in (False, True):
            rates, size = [], 0
            for _ in range(reps):
                path = tmp / f"write_{compression}_{decode}.mcap"
                src = _ListSource("vcan0", "robot", frames)
                writer = CaptureWriter(path, compression=compression)
                dec = decoder_for_sources([src, _ListSource("vcan1", "plant", [])]) if decode else None
                rec = Recorder([src], writer, decoder=dec)
                cpu0 = time.process_time()
                rec.drain()
                rec.finish()
                rates.append(len(frames) / (time.process_time() - cpu0))
                size = path.stat().st_size
            rows.append({"what": f"write path, {compression}, {'decoded' if decode else 'raw'}",
                         "frames_per_s": statistics.median(rates),
                         "bytes_per_frame": size / len(frames), "drops": 0})
    return rows


def bench_udp_recorder(n_frames: int, decode: bool, tmp: Path, rate_per_s: float | None) -> dict:
    """`robot-emu record` on udp_multicast (hop_limit=0) against a sender at ``rate_per_s``.

    The sender sends a burst every millisecond (None: as fast as it can).  Loopback
    multicast passes the kernel's per-CPU backlog (net.core.netdev_max_backlog,
    1000): a sender at full speed overflows it, and those losses never reach the
    recorder's socket counter; they show as "lost".
    """
    from can.interfaces.udp_multicast.utils import pack_message
    from robot_bus import compat
    from robot_bus.capture.reader import Capture
    from robot_bus.transport import bus_config, open_bus
    port = random.Random(time.time_ns()).randrange(40000, 60000, 2)
    path = tmp / f"udp_{decode}_{rate_per_s}.mcap"
    ready = tmp / f"udp_{decode}_{rate_per_s}.ready"
    cmd = [sys.executable, "-m", "robot_emu", "record", str(path), "--interface", "udp_multicast",
           "--port", str(port), "--buses", "robot", "--ready-file", str(ready), "--json",
           "--quiet", "--force"] + ([] if decode else ["--no-decode"])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while not ready.exists():
        if proc.poll() is not None:
            raise SystemExit(f"recorder failed: {proc.communicate()[1]}")
        time.sleep(0.02)
    bus = open_bus(bus_config("udp_multicast", robot_port=port).robot)   # hop_limit=0
    cyc = _cycle_frames(0, 0, "x", "x")
    packed = [pack_message(f.to_message()) for f in cyc]
    sock, destination = compat.udp_multicast_socket(bus), compat.udp_multicast_destination(bus)

    def send(datagram):               # python-can's own socket; no Message per frame
        sock.sendto(datagram, destination)
    t0 = time.perf_counter()
    if rate_per_s is None:
        for i in range(n_frames):
            send(packed[i % len(packed)])
    else:
        per_ms = max(1, round(rate_per_s / 1000))
        i = 0
        next_t = t0
        while i < n_frames:
            for _ in range(min(per_ms, n_frames - i)):
                send(packed[i % len(packed)])
                i += 1
            next_t += 1e-3
            while time.perf_counter() < next_t:
                pass
    send_s = time.perf_counter() - t0
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    bus.shutdown()
    cap = Capture(path)
    times = [f.time_ns for f in cap.frames()]
    recorded = len(times)
    span_s = (times[-1] - times[0]) / 1e9 if recorded > 1 else float("nan")
    if not out.strip():
        raise SystemExit(f"recorder gave no report (exit {proc.returncode}): {err[-2000:]}")
    report = json.loads(out.strip().splitlines()[-1])
    rate = "full speed" if rate_per_s is None else f"{rate_per_s / 1000:.0f}k/s"
    return {"what": f"udp_multicast, sender {rate}, {'decoded' if decode else 'raw'}",
            "frames_per_s": recorded / span_s if span_s > 0 else float("nan"),
            "sender_frames_per_s": n_frames / send_s,
            "bytes_per_frame": path.stat().st_size / max(recorded, 1),
            "drops": report["drops"]["robot_bus"], "lost": n_frames - recorded}


@section("record")
def section_record(args) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_capture_") as d:
        tmp = Path(d)
        n_cycles = 500 if args.quick else 3000
        reps = 1 if args.quick else 3
        rows = bench_write_path(n_cycles, reps, tmp)
        n_udp = 20_000 if args.quick else 200_000
        for rate in (16_000, 50_000, None):
            for decode in (False, True):
                rows.append(bench_udp_recorder(n_udp, decode, tmp, rate))
    print(f"\nrecording ({'quick' if args.quick else 'full'}; write path: CPU time, "
          f"{n_cycles} emulator cycles x 23 frames, median of {reps}; udp: {n_udp} frames from a "
          f"sender in 1 ms bursts, rate = frames / their receive-time span)")
    print(f"{'':46} {'frames/s':>10} {'B/frame':>8} {'drops':>6} {'lost':>6} {'sender/s':>9}")
    for r in rows:
        print(f"{r['what']:46} {r['frames_per_s']:10.0f} {r['bytes_per_frame']:8.1f} "
              f"{r['drops']:>6} {r.get('lost', 0):>6} "
              f"{r.get('sender_frames_per_s', float('nan')):9.0f}")
    print("goal: >= 50,000 frames/s on one core (the full emulator makes ~16,000); "
          "socketcan: run in the QEMU guest (tools/vcan_guest.py)")
    return {"cycles": n_cycles, "repetitions": reps, "udp_frames": n_udp, "rows": rows,
            "goal_frames_per_s": 50_000}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--only", choices=sorted(SECTIONS), action="append",
                    help="run only this section (repeatable); default: all")
    ap.add_argument("--quick", action="store_true",
                    help="CI-speed smoke: replay 1,000 frames once per scheduler and transport")
    ap.add_argument("--frames", type=int, default=5000, help="replay: frames per run (1 kHz)")
    ap.add_argument("--reps", type=int, default=3, help="replay: repetitions (medians printed)")
    ap.add_argument("--port", type=int, help="udp_multicast port (default: a random one)")
    ap.add_argument("--rt-priority", type=int, default=10, metavar="P",
                    help="replay: SCHED_FIFO priority of the RT rows (ours and MessageSync "
                         "alike), where permitted")
    ap.add_argument("--json", metavar="FILE", help="also write every measurement as JSON")
    args = ap.parse_args(argv)
    record = {"meta": {"quick": args.quick, "cpus": os.cpu_count(),
                       "python": sys.version.split()[0]}}
    for name in args.only or list(SECTIONS):
        print(f"## {name}")
        record[name] = SECTIONS[name](args)
        print()
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(record, indent=1, default=str) + "\n")
        except OSError as exc:
            print(f"error: --json {args.json}: cannot write it ({exc.strerror}); the tables "
                  f"above are the whole result", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
