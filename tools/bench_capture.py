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

A section is a function ``(args) -> None`` registered with ``@section("name")``;
add one without touching the others.
"""
from __future__ import annotations

import argparse
import array
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SECTIONS: dict[str, Callable[[argparse.Namespace], None]] = {}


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
    from robot_bus.capture.replay import realtime_setup
    undo_slack = None
    if not slack_1ns:   # realtime_setup always sets the slack: keep the default here
        import ctypes
        prctl = ctypes.CDLL(None).prctl
        old = prctl(30, 0, 0, 0, 0)
        undo_slack = lambda: prctl(29, old, 0, 0, 0)   # noqa: E731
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
def bench_replay(args) -> None:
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
    for name in transports:
        med = {}
        for label, _, _ in REPLAY_ROWS:
            rows = results[(name, label)]
            med[label] = [statistics.median(r[c] for r in rows) for c in range(5)]
            received = min(r[5] for r in rows)
            print(f"{name:<14} {label:<26} {med[label][0] / 1e3:8.1f} {med[label][1] / 1e3:8.1f} "
                  f"{med[label][2] / 1e3:9.1f} {med[label][3] / 1e3:8.1f} "
                  f"{med[label][4] / 1e6:8.0f} {received:>5}/{n}")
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
    dense_replay(args, rp, transports["udp_multicast"], open_bus)


def dense_replay(args, rp, cfg, open_bus) -> None:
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
    finally:
        bus.shutdown()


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
    args = ap.parse_args(argv)
    for name in args.only or list(SECTIONS):
        print(f"## {name}")
        SECTIONS[name](args)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
