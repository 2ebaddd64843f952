#!/usr/bin/env python3
"""Benchmark of the nine-node emulator on each CAN transport this host has.

Transports (columns of the table):

- ``direct``: all nine nodes in this process, frames handed from node to node
  (``robot_emu.wiring.run_in_process``, ``robot_bus.node.run_direct``):
  the nodes' own cost with no bus at all; lockstep only;
- ``virtual``: the same over python-can's virtual bus
  (``run_in_process(via_python_can=True)``);
- ``udp_multicast``: nine processes (``robot_emu.launcher.Launcher``) over
  host-local UDP multicast (hop_limit 0, nothing leaves this machine), each
  run on its own random ports;
- ``socketcan``: nine processes over vcan0 / vcan1, only where vcan0 exists.
  This host's kernel may have no SocketCAN; then run the column in the QEMU
  guest of tools/vcan_guest.py::

      python tools/vcan_guest.py -- python tools/bench_bus.py --transport socketcan --quick

What is measured (every run is repeated ``--repeats`` times, default 3, the
transports' i-th runs one after another, so a shared host's drift shifts every
column alike; the table shows medians over the repeats, latencies pooled over
all of them):

1. lockstep (``pacing='lockstep'``: the next SYNC as soon as the cycle is
   complete): cycles per second = 1 / the median cycle wall time the robot
   controller measured, and CPU time per cycle per node = the node's
   ``cpu_s / cycles`` from its report.  In ``direct`` and ``virtual`` all
   nodes share one process, so the report's cpu_s is the whole process; the
   per-node split there comes from one extra run that times each node's
   callbacks (``on_frame`` / ``on_timer`` / ``next_deadline_ns``) with the
   thread CPU clock (marked "(cb)"): the node callback CPU per cycle; what is
   left (the bus, the round-robin runner) is shown as "bus and runner".
   The single-process loop (``ClosedLoop``, the fixed kernel: all joints in one
   C call, no frames) is timed as well, as cycles/s and x real time.
2. real time (``pacing='realtime'``: SYNC every 1 ms of wall clock, the
   launch command's 20 ms node timeout): a passive listener records every
   frame - for udp_multicast and socketcan a separate process on both buses
   with kernel receive timestamps (on udp_multicast it reads python-can's
   sockets raw and decodes after the run, a few microseconds per frame, so it
   does not compete with the nodes for the CPU); for virtual two more virtual
   buses in the same process, stamped when each frame was sent.

   - latency of a frame = its timestamp - the timestamp of the SYNC of its
     cycle, per frame type (COMMAND, SENSORS, MOTOR_TORQUE, STATUS, and
     "cycle done" = the last of the seven STATUS), p50 / p99 / p99.9 / max
     over every frame of every repeat;
   - deadline misses at 1 kHz = the 1 ms slots of wall clock from the first
     to the last SYNC, less the cycles whose seven STATUS were all seen
     within 1 ms of their SYNC (a controller that falls behind skips slots:
     it sends no SYNC for them, the cycle number does not jump), as a
     fraction of the slots; "SYNCs seen / on time" gives the two counts;
   - SYNC period: time between consecutive SYNCs;
   - cyclic frames seen / 23 per SYNC: COMMAND, 7 STATUS, 7 SENSORS and 7
     MOTOR_TORQUE expected per SYNC seen; frames a node never sent (it
     braked, stopped, or the run ended while it was behind) count as
     missing too;
   - UDP drops: datagrams the kernel dropped because a receive buffer was
     full, on the nodes' sockets / on the listener's.  The listener's are its
     sockets' own counters (/proc/net/udp); a node's socket counts there too
     every frame its socket filter drops on purpose, so the nodes' figure is
     the host's RcvbufErrors over the run (/proc/net/snmp) less the
     listener's;
   - host probe (nine-process runs): one process per CPU, pinned to it, at a
     SCHED_FIFO priority above every node, wakes on a 1 ms grid and records how
     late it woke (cyclictest's idea).  A wake-up a whole period late is a
     stall of that CPU that no node could have escaped (the kernel or the
     hypervisor held it); "deadline misses in a stall" counts the robot's
     misses whose 1 ms after SYNC overlaps one.  Misses outside stalls are the
     nodes' own: the CPU was there, but not soon enough for them;
   - the nodes' own counters per repeat (late / missed / rejected frames)
     and the failure that ended a run.  A run that faults ends early (the
     controller holds for 0.1 s, then NMT STOP): its numbers cover what ran.

``--png FILE`` draws the "cycle done" latency of every real-time run as a
histogram (one panel per transport, the 1 ms deadline marked).

Ratios against the first transport measured (normally direct) are printed
in parentheses where a ratio means something (cycles/s, CPU per cycle).  The
script never fails on a timing: a run that faults is reported with its
failure and its numbers as far as it got.

    python tools/bench_bus.py [--quick] [--repeats N] [--transport direct,udp_multicast]
                              [--json FILE] [--png FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import select
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

TRANSPORTS = ("direct", "virtual", "udp_multicast", "socketcan")
IN_PROCESS = ("direct", "virtual")
LATENCY_ROWS = ("COMMAND", "SENSORS", "MOTOR_TORQUE", "STATUS", "cycle done")
from robot_bus.frames import CYCLE_PERIOD_S as PERIOD_S  # noqa: E402
from robot_bus.frames import NODE_NAMES as NODE_ORDER  # noqa: E402 - controller, plant, joints
from robot_bus.realtime import NODE_PRIORITIES  # noqa: E402

LISTENER_LINGER_S = 0.3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bench_bus.py", description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--transport", default="all", metavar="LIST",
                   help="comma list of virtual, udp_multicast, socketcan, or 'all' (default: "
                        "all; socketcan is reported 'not available' where vcan0 is missing)")
    p.add_argument("--repeats", type=int, default=3, metavar="N",
                   help="repeats of every run, interleaved across the transports; medians "
                        "are shown (default 3)")
    p.add_argument("--quick", action="store_true",
                   help="short runs: 300 lockstep cycles, 1 s of real time (default: 2000 "
                        "cycles, 60 s)")
    p.add_argument("--lockstep-cycles", type=int, metavar="N",
                   help="cycles of each lockstep run (overrides --quick)")
    p.add_argument("--realtime-s", type=float, metavar="S",
                   help="emulated (= wall) seconds of each real-time run (overrides --quick)")
    p.add_argument("--no-lockstep", action="store_true", help="skip the lockstep runs")
    p.add_argument("--no-realtime", action="store_true", help="skip the real-time runs")
    p.add_argument("--blas-threads", type=int, default=1, metavar="N",
                   help="OPENBLAS_NUM_THREADS / OMP_NUM_THREADS for every node (default 1: "
                        "nine processes with a BLAS thread pool each spend their start-up "
                        "fighting over a small machine's cores; 0: leave the environment "
                        "alone). Start-up is not part of any number in the table")
    p.add_argument("--json", metavar="FILE", help="also write every measurement as JSON")
    p.add_argument("--png", metavar="FILE",
                   help="histogram of the real-time runs' cycle-done latency")
    p.add_argument("--keep", metavar="DIR", help="keep the node logs and listener records here")
    p.add_argument("--listen", metavar="SPEC.json", help=argparse.SUPPRESS)  # internal
    p.add_argument("--probe", metavar="OUT.npz:CPU", help=argparse.SUPPRESS)  # internal
    return p


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# --- the passive listener ---------------------------------------------------------------

def listen(spec_path: str) -> int:
    """Listener process: record (time, bus, COB-ID, length, first 4 bytes) of every frame.

    Never sends.  The buses are opened with ``open_bus`` like a node's; on
    udp_multicast the datagrams are then read straight from python-can's socket
    (kernel timestamp, raw bytes) and decoded only after the run, so the
    listener costs a few microseconds per frame instead of competing with the
    nodes for the CPU.  Ends on SIGTERM (the bench sends it LISTENER_LINGER_S
    after the last node exited) or after spec['max_s']; writes spec['out'] (npz)."""
    from robot_bus import compat
    from robot_bus.transport import BusConfig, enlarge_receive_buffer, open_bus
    from robot_bus.udp_datagram import STAMP_SPACE, stamp_ns
    spec = json.loads(Path(spec_path).read_text())
    cfg = BusConfig.from_dict(spec["bus"])
    buses = [(0, open_bus(cfg.robot, fd=cfg.fd))]
    if not cfg.plant.same_bus(cfg.robot):
        buses.append((1, open_bus(cfg.plant, fd=cfg.fd)))
    for _, b in buses:
        enlarge_receive_buffer(b)
    stop = {"now": False}

    def on_term(_signum, _frame):
        stop["now"] = True
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    records: list = []          # (t, role, frame or raw datagram)
    raw_udp = cfg.robot.interface == "udp_multicast"
    sockets = {}
    for r, b in buses:
        sockets[b.fileno()] = (r, b, compat.udp_multicast_socket(b) if raw_udp else None)
    print("ready", flush=True)
    end = time.monotonic() + spec["max_s"]
    ports = {e.port for e in (cfg.robot, cfg.plant) if e.port}
    own_inodes = {os.fstat(fd).st_ino for fd in sockets}
    rcvbuf_errors_before = udp_rcvbuf_errors()
    while not stop["now"] and time.monotonic() < end:
        try:
            ready = select.select(list(sockets), [], [], 0.1)[0]
        except InterruptedError:
            continue
        for fd in ready:
            r, bus, sock = sockets[fd]
            while True:
                if sock is not None:
                    try:
                        data, anc, _flags, _addr = sock.recvmsg(4096, STAMP_SPACE,
                                                                socket.MSG_DONTWAIT)
                    except (BlockingIOError, InterruptedError):
                        break
                    stamp = stamp_ns(anc)
                    records.append((time.time() if stamp is None else stamp * 1e-9, r, data))
                    continue
                try:
                    msg = bus.recv(0.0)
                except Exception:   # noqa: BLE001 - a datagram python-can cannot decode
                    continue
                if msg is None:
                    break
                records.append((msg.timestamp, r, msg))
    if raw_udp:
        drops = udp_socket_drops(ports)
        rcvbuf_errors = udp_rcvbuf_errors() - rcvbuf_errors_before
    for _, b in buses:
        b.shutdown()
    _save_records(records, spec["out"])
    if raw_udp:
        listener = sum(d for i, (_, d) in drops.items() if i in own_inodes)
        Path(spec["out"] + ".drops.json").write_text(json.dumps({
            "listener": listener, "nodes": max(0, rcvbuf_errors - listener)}))
    return 0


# --- the host probe ---------------------------------------------------------------------

# above every node of the robot, so only the kernel or the hypervisor can hold it up
PROBE_PRIORITY = max(NODE_PRIORITIES.values()) + 1
HOST_STALL_S = PERIOD_S             # a probe wake-up this late: the host lost a whole cycle


def probe(out: str, cpu: int) -> int:
    """Host probe process (cyclictest's idea), pinned to ``cpu``: wake on a 1 ms grid at
    SCHED_FIFO PROBE_PRIORITY and record how late each wake-up was, with its wall-clock
    time, until SIGTERM; writes ``out`` (npz: wall_s, late_s).  A wake-up a whole period
    late means nothing of ours could have run on that CPU either: the host (the kernel
    or the hypervisor) held it."""
    import array

    import numpy as np
    from robot_bus.realtime import freeze_gc, realtime_setup
    notes, _undo = realtime_setup(priority=PROBE_PRIORITY, cpu=cpu, lock_memory=True)
    freeze_gc()
    stop = {"now": False}

    def on_term(_signum, _frame):
        stop["now"] = True
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    period_ns = int(PERIOD_S * 1e9)
    wall_ns, late_ns = array.array("q"), array.array("q")
    print("ready " + "; ".join(notes), flush=True)
    deadline = time.monotonic_ns() + period_ns
    while not stop["now"]:
        wait = deadline - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait * 1e-9)
        now = time.monotonic_ns()
        wall_ns.append(time.time_ns())
        late_ns.append(now - deadline)
        deadline += period_ns * (1 + max(0, now - deadline) // period_ns)   # skip lost slots
    np.savez(out, wall_s=np.array(wall_ns, dtype=np.float64) * 1e-9,
             late_s=np.array(late_ns, dtype=np.float64) * 1e-9)
    return 0


def start_helper(what: str, args: list[str], env: dict) -> tuple[subprocess.Popen, str]:
    """This script again as a helper process (``--listen`` / ``--probe``): the process and
    what it said after "ready" once it is."""
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), *args],
                            stdout=subprocess.PIPE, text=True, env=env, cwd=str(REPO))
    line = proc.stdout.readline()
    if not line.startswith("ready"):
        proc.kill()
        raise RuntimeError(f"the {what} did not start (said {line!r})")
    return proc, line[len("ready"):].strip()


def stop_helper(proc: subprocess.Popen, out: Path, timeout_s: float) -> dict:
    """SIGTERM (kill after ``timeout_s``), then the npz it wrote."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    import numpy as np
    with np.load(out) as f:
        return {k: f[k] for k in f.files}


class ProbeProcess:
    def __init__(self, out: Path, cpu: int, env: dict):
        self.out = out
        self.proc, self.notes = start_helper("host probe", ["--probe", f"{out}:{cpu}"], env)

    def finish(self, timeout_s: float = 30.0) -> dict:
        return stop_helper(self.proc, self.out, timeout_s)


def host_stalls(probe_rec: dict, min_s: float = HOST_STALL_S) -> list[tuple[float, float]]:
    """(start, end) wall times of the probe's wake-ups at least ``min_s`` late."""
    return [(w - late, w) for w, late in zip(probe_rec["wall_s"].tolist(),
                                             probe_rec["late_s"].tolist()) if late >= min_s]


def misses_in_stalls(analysis: dict, stalls, period_s: float = PERIOD_S) -> int:
    """How many of a run's deadline misses fall in a host stall: missed cycles whose
    1 ms after SYNC overlaps a stall, and skipped slots in a SYNC gap that does."""
    def overlaps(a, b):
        return any(s < b and a < e for s, e in stalls)
    n = sum(1 for t in analysis.get("missed_sync_t", []) if overlaps(t, t + period_s))
    for a, b in analysis.get("sync_gaps", []):
        if overlaps(a, b):
            n += int((b - a) / period_s + 0.5) - 1
    return n


def udp_rcvbuf_errors() -> int:
    """The host's UDP datagrams dropped for a full receive buffer so far (/proc/net/snmp
    RcvbufErrors; 0 where unreadable).  Unlike a socket's own drop counter it leaves out
    what a socket filter drops."""
    try:
        rows = [line.split() for line in Path("/proc/net/snmp").read_text().splitlines()
                if line.startswith("Udp:")]
        return int(dict(zip(rows[0][1:], rows[1][1:]))["RcvbufErrors"])
    except (OSError, IndexError, KeyError, ValueError):
        return 0


def _save_records(records, out) -> None:
    import numpy as np
    from can.interfaces.udp_multicast.utils import unpack_message
    rows = []
    for ts, r, item in records:
        if isinstance(item, (bytes, bytearray)):
            try:
                item = unpack_message(item)
            except Exception:   # noqa: BLE001 - not a frame
                continue
        d = bytes(item.data)
        rows.append((ts, r, item.arbitration_id & 0x7FF, min(len(d), 255),
                     int.from_bytes(d[:4].ljust(4, b"\0"), "little")))
    cols = list(zip(*rows)) if rows else [[]] * 5
    np.savez(out, t=np.array(cols[0], dtype=np.float64), bus=np.array(cols[1], dtype=np.int8),
             id=np.array(cols[2], dtype=np.uint16), length=np.array(cols[3], dtype=np.uint8),
             head=np.array(cols[4], dtype=np.uint32))


def udp_socket_drops(ports) -> dict[int, tuple[int, int]]:
    """inode -> (local port, datagrams the kernel dropped) of the UDP sockets on ``ports``
    (/proc/net/udp's last column: a full receive buffer, or the socket's filter)."""
    out = {}
    for path in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(path).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            try:
                port = int(f[1].rsplit(":", 1)[1], 16)
                if port in ports:
                    out[int(f[9])] = (port, int(f[-1]))
            except (IndexError, ValueError):
                continue
    return out


class ListenerProcess:
    def __init__(self, bus, out: Path, max_s: float, env: dict):
        self.out = out
        spec = out.with_suffix(".spec.json")
        spec.write_text(json.dumps({"bus": bus.to_dict(), "out": str(out), "max_s": max_s}))
        self.proc, _ = start_helper("listener", ["--listen", str(spec)], env)

    def finish(self, timeout_s: float = 60.0):
        time.sleep(LISTENER_LINGER_S)       # the last frames in flight
        rec = stop_helper(self.proc, self.out, timeout_s)
        try:
            rec["drops"] = json.loads(Path(str(self.out) + ".drops.json").read_text())
        except (OSError, ValueError):
            pass
        return rec


def drain_virtual(buses) -> dict:
    import numpy as np
    rows = []
    for r, bus in buses:
        while True:
            msg = bus.recv(0.0)
            if msg is None:
                break
            d = bytes(msg.data)
            rows.append((msg.timestamp, r, msg.arbitration_id & 0x7FF, len(d),
                         int.from_bytes(d[:4].ljust(4, b"\0"), "little")))
    rows.sort()
    cols = list(zip(*rows)) if rows else [[]] * 5
    return {"t": np.array(cols[0], dtype=np.float64), "bus": np.array(cols[1], dtype=np.int8),
            "id": np.array(cols[2], dtype=np.uint16), "length": np.array(cols[3], dtype=np.uint8),
            "head": np.array(cols[4], dtype=np.uint32)}


# --- analysis of a listener record -------------------------------------------------------

def analyze(rec: dict, period_s: float = PERIOD_S) -> dict:
    """Latencies from SYNC per frame type, cycle completion, deadline misses."""
    import numpy as np
    from robot_bus import protocol as p
    order = np.argsort(rec["t"], kind="stable")
    t = rec["t"][order]
    ids = rec["id"][order].astype(int)
    head = rec["head"][order].astype(np.int64)
    sync_t: dict[int, float] = {}
    latest_sync = None
    lat = {name: [] for name in LATENCY_ROWS}
    status_t: dict[int, dict[int, float]] = {}
    seen_keys: set = set()
    seen = {"SYNC": 0, "COMMAND": 0, "STATUS": 0, "SENSORS": 0, "MOTOR_TORQUE": 0}
    for ti, i, h in zip(t.tolist(), ids.tolist(), head.tolist()):
        if i == p.SYNC_ID:
            if h not in sync_t:
                sync_t[h] = ti
                seen["SYNC"] += 1
            latest_sync = h
            continue
        base, node = i & 0x780, i & 0x7F
        if i == p.COMMAND_ID:
            name = "COMMAND"
        elif node in p.JOINT_NODE_IDS and base == p.STATUS_BASE:
            name = "STATUS"
        elif node in p.JOINT_NODE_IDS and base == p.SENSORS_BASE:
            name = "SENSORS"
        elif node in p.JOINT_NODE_IDS and base == p.MOTOR_TORQUE_BASE:
            name = "MOTOR_TORQUE"
        else:
            continue
        if latest_sync is None:
            continue
        k = p.unwrap_cycle16(h & 0xFFFF, latest_sync)
        if k not in sync_t:
            continue
        if (name, node, k) in seen_keys:    # a repeat (e.g. the brake frame after STOP)
            continue
        seen_keys.add((name, node, k))
        seen[name] += 1
        lat[name].append(ti - sync_t[k])
        if name == "STATUS":
            status_t.setdefault(k, {}).setdefault(node, ti)
    if not sync_t:
        return {"cycles": 0}
    first, last = min(sync_t), max(sync_t)
    # the 1 kHz slots of wall clock from the first to the last SYNC: a controller
    # that falls behind skips slots (it sends no SYNC for them; the cycle number
    # does not jump), so slots without a SYNC are misses too
    t_first, t_last = sync_t[first], sync_t[last]
    slots = max(last - first + 1, int((t_last - t_first) / period_s + 0.5) + 1)
    done = []
    on_time = 0
    missed_sync_t = []
    for k in range(first, last + 1):
        if k not in sync_t:
            continue
        st = status_t.get(k, {})
        d = max(st.values()) - sync_t[k] if len(st) == p.N_AXES else None
        if d is not None:
            done.append(d)
        if d is not None and d <= period_s:
            on_time += 1
        else:
            missed_sync_t.append(sync_t[k])
    late = slots - on_time
    lat["cycle done"] = done
    syncs = sorted(sync_t)
    periods = [sync_t[b] - sync_t[a] for a, b in zip(syncs, syncs[1:]) if b == a + 1]
    sync_gaps = [(sync_t[a], sync_t[b]) for a, b in zip(syncs, syncs[1:])
                 if sync_t[b] - sync_t[a] > 1.5 * period_s]
    expected = {"SYNC": slots, "COMMAND": len(sync_t), "STATUS": p.N_AXES * len(sync_t),
                "SENSORS": p.N_AXES * len(sync_t), "MOTOR_TORQUE": p.N_AXES * len(sync_t)}
    return {"cycles": len(sync_t), "slots": slots, "missed_deadlines": late,
            "skipped_syncs": slots - len(sync_t), "on_time": on_time,
            "latency_s": {k: v for k, v in lat.items()}, "sync_period_s": periods,
            "seen": seen, "expected": expected, "missed_sync_t": missed_sync_t,
            "sync_gaps": sync_gaps}


def percentiles(values) -> dict | None:
    import numpy as np
    if len(values) == 0:
        return None
    a = np.asarray(values, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "p99.9": float(np.percentile(a, 99.9)), "max": float(a.max()), "n": int(a.size)}


# --- runs --------------------------------------------------------------------------------

def run_config(transport: str, pacing: str, n_cycles: int, port: int | None):
    from robot_bus.transport import bus_config
    from robot_bus.frames import N_AXES
    from robot_emu.config import default_scenario
    from robot_emu.wiring import RunConfig
    from dataclasses import replace
    scenario = replace(default_scenario(N_AXES), duration_s=n_cycles * PERIOD_S)
    bus = bus_config(transport, robot_port=port) if transport == "udp_multicast" else \
        bus_config(transport)
    # the launch command's defaults: 20 ms node timeout in real time, 1 s in lockstep
    return RunConfig(scenario=scenario, bus=bus, pacing=pacing,
                     period_s=PERIOD_S, timeout_s=0.02 if pacing == "realtime" else 1.0,
                     startup_timeout_s=180.0, progress_interval_s=3600.0)


def node_summary(reports: dict) -> dict:
    keys = ("exit_code", "failure", "cycles", "cpu_s", "late_frames", "missed_cycles",
            "rejected_frames", "rejected_by_reason", "success_rate", "frames_received",
            "frames_sent")
    return {n: {k: r.get(k) for k in keys} for n, r in reports.items()}


class CallbackTimer:
    """Thread-CPU time spent in each node's callbacks (virtual: one process for all),
    from the node's first cycle on (as the reports' cpu_s), so start-up (SDO gain
    validation) is not counted."""

    def __init__(self):
        self.cpu_ns: dict[str, int] = {}

    def instrument(self, node):
        clock = time.thread_time_ns
        self.cpu_ns[node.name] = 0
        window = node.window
        for attr in ("on_frame", "on_timer", "next_deadline_ns"):
            inner = getattr(node, attr)

            def wrapped(*a, _inner=inner, _name=node.name):
                t0 = clock()
                try:
                    return _inner(*a)
                finally:
                    if window.cpu_at_first_cycle_s is not None:
                        self.cpu_ns[_name] += clock() - t0
            setattr(node, attr, wrapped)
        return node


def run_virtual(pacing: str, n_cycles: int, work: Path, *, timer: CallbackTimer | None = None,
                listen_frames: bool = False, transport: str = "virtual") -> dict:
    import robot_emu.wiring as wiring
    from robot_bus.transport import open_bus
    config = run_config("virtual", pacing, n_cycles, None)
    listeners = []
    if listen_frames:
        bus = config.bus
        listeners = [(0, open_bus(bus.robot)), (1, open_bus(bus.plant))]
    original = wiring.build_node
    if timer is not None:
        wiring.build_node = lambda *a, **kw: timer.instrument(original(*a, **kw))
    t0, c0 = time.perf_counter(), time.process_time()
    failure = None
    try:
        reports, _nodes = wiring.run_in_process(config, timeout_s=600.0,
                                                via_python_can=transport == "virtual")
    except Exception as exc:   # noqa: BLE001 - a bench reports, it does not stop
        reports, failure = {}, f"{type(exc).__name__}: {exc}"
    finally:
        wiring.build_node = original
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {"transport": transport, "pacing": pacing, "wall_s": wall, "process_cpu_s": cpu,
           "nodes": node_summary(reports), "failures": [failure] if failure else []}
    for name, r in reports.items():
        if r.get("failure") and r.get("exit_code"):
            out["failures"].append(f"{name}: {r['failure']}")
    ctrl = reports.get("robot-controller", {})
    out["cycle_wall_us_median"] = ctrl.get("cycle_wall_us_median")
    # process CPU during the cycles: the controller's cpu_s runs from its first cycle
    out["cycles"] = ctrl.get("cycles", 0)
    out["cpu_s_all"] = ctrl.get("cpu_s")
    if timer is not None:
        out["callback_cpu_s"] = {n: v / 1e9 for n, v in timer.cpu_ns.items()}
    if listeners:
        out["analysis"] = analyze(drain_virtual(listeners))
        for _, b in listeners:
            b.shutdown()
    return out


def run_launcher(transport: str, pacing: str, n_cycles: int, work: Path, env: dict,
                 listen_frames: bool) -> dict:
    from robot_emu.launcher import Launcher
    port = random.randint(40000, 59998) if transport == "udp_multicast" else None
    config = run_config(transport, pacing, n_cycles, port)
    run_dir = Path(tempfile.mkdtemp(prefix=f"{transport}-{pacing}-", dir=work))
    listener = None
    probes = []                     # one per CPU: a stall of one CPU shows too
    if listen_frames:
        listener = ListenerProcess(config.bus, run_dir / "frames.npz",
                                   max_s=600.0, env=env)
    if pacing == "realtime":
        probes = [ProbeProcess(run_dir / f"probe-cpu{cpu}.npz", cpu, env=env)
                  for cpu in sorted(os.sched_getaffinity(0))]
    launcher = Launcher(config, run_dir=run_dir / "logs", env=env)
    t0 = time.perf_counter()
    try:
        launcher.start()
        result = launcher.wait(max_wall_s=900.0)
    except BaseException:
        launcher.terminate()
        for helper in [listener, *probes]:
            if helper is not None:
                helper.proc.kill()
        raise
    wall = time.perf_counter() - t0
    out = {"transport": transport, "pacing": pacing, "wall_s": wall, "port": port,
           "nodes": node_summary(result.reports), "failures": list(result.failures),
           "run_dir": str(run_dir)}
    ctrl = result.reports.get("robot-controller", {})
    out["cycle_wall_us_median"] = ctrl.get("cycle_wall_us_median")
    out["cycles"] = ctrl.get("cycles", 0)
    if listener is not None:
        try:
            rec = listener.finish()
            out["analysis"] = analyze(rec)
            out["udp_drops"] = rec.get("drops")
        except (OSError, RuntimeError, ValueError) as exc:
            out["failures"].append(f"listener: {exc}")
    if probes:
        try:
            recs = [pr.finish() for pr in probes]
            stalls = sorted(st for rec in recs for st in host_stalls(rec))
            out["host_probe"] = {
                "cpus": len(recs), "late_s": [x for rec in recs for x in rec["late_s"].tolist()],
                "notes": probes[0].notes, "stalls_s": [e - s for s, e in stalls],
                "misses_in_stalls": misses_in_stalls(out.get("analysis") or {}, stalls)}
        except (OSError, RuntimeError, ValueError) as exc:
            out["failures"].append(f"host probe: {exc}")
    return out


def single_process_loop(n_cycles: int, repeats: int, variant: str = "fixed") -> dict:
    """The nine nodes' work without frames: ClosedLoop, all joints in one C call."""
    from dataclasses import replace
    from robot_emu.closed_loop import ClosedLoop
    from robot_emu.wiring import Built
    config = run_config("virtual", "lockstep", n_cycles, None)
    config = replace(config, scenario=replace(config.scenario, variant=variant))
    built = Built(config)
    rates = []
    for _ in range(repeats):
        loop = ClosedLoop(built.model, built.plant(), built.gains, built.trajectory,
                          variant=variant,
                          friction_compensation=built.scenario.friction_compensation)
        t0 = time.perf_counter()
        loop.run(n_cycles * PERIOD_S)
        rates.append(n_cycles / (time.perf_counter() - t0))
    return {"variant": variant, "cycles": n_cycles, "repeats": repeats,
            "cycles_per_s": statistics.median(rates)}


def latency_histogram(raw: dict, path: str) -> None:
    """One panel per transport: the cycle-done latency of its real-time runs, pooled."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    panels = []
    for t, runs in raw.items():
        pooled = [x for r in runs["realtime"]
                  for x in (r.get("analysis") or {}).get("latency_s", {}).get("cycle done", [])]
        if pooled:
            panels.append((t, pooled))
    fig, axes = plt.subplots(max(1, len(panels)), 1, figsize=(8, 2.6 * max(1, len(panels))),
                             squeeze=False)
    for ax, (t, lat) in zip(axes[:, 0], panels):
        us = [x * 1e6 for x in lat]
        ax.hist(us, bins=100, color="tab:blue")
        ax.axvline(PERIOD_S * 1e6, color="tab:red", lw=1.2, label="1 ms deadline")
        ax.set_yscale("log")
        ax.set_title(f"{t}: last STATUS after SYNC ({len(us)} cycles)")
        ax.set_xlabel("latency, us")
        ax.set_ylabel("cycles")
        ax.legend()
    if not panels:
        axes[0, 0].text(0.5, 0.5, "no real-time run completed a cycle", ha="center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def socketcan_status() -> tuple[bool, str]:
    from robot_bus.transport import socketcan_available
    if socketcan_available("vcan0") and socketcan_available("vcan1"):
        return True, ""
    guest = REPO / "tools" / "vcan_guest.py"
    how = ("run this column in the QEMU guest: python tools/vcan_guest.py -- python "
           "tools/bench_bus.py --transport socketcan --quick"
           if guest.exists() else "it needs a kernel with SocketCAN and vcan0/vcan1")
    return False, f"no SocketCAN vcan0/vcan1 on this host; {how}"


# --- the table ---------------------------------------------------------------------------

def _median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def _range(values):
    values = [v for v in values if v is not None]
    return (min(values), max(values)) if values else None


def summarize(runs: list[dict]) -> dict:
    """Medians over the repeats of one (transport, pacing)."""
    s: dict = {"repeats": len(runs), "failures": [f for r in runs for f in r["failures"]]}
    cps = [1e6 / r["cycle_wall_us_median"] if r.get("cycle_wall_us_median") else None
           for r in runs]
    s["cycles_per_s"] = _median(cps)
    s["cycles_per_s_range"] = _range(cps)
    s["cycles"] = _median([r.get("cycles") for r in runs])
    cpu = {}
    for name in NODE_ORDER:
        vals = []
        for r in runs:
            n = r["nodes"].get(name)
            if n and n.get("cpu_s") is not None and n.get("cycles"):
                vals.append(n["cpu_s"] / n["cycles"])
        cpu[name] = _median(vals)
    s["cpu_s_per_cycle"] = cpu
    if runs and runs[0]["transport"] in IN_PROCESS:
        s["cpu_all_s_per_cycle"] = _median([r["cpu_s_all"] / r["cycles"] if r.get("cycles")
                                            and r.get("cpu_s_all") else None for r in runs])
    else:
        joints = [v for k, v in cpu.items() if v is not None]
        s["cpu_all_s_per_cycle"] = sum(joints) if len(joints) == len(NODE_ORDER) else None
    counters = {}
    for name in NODE_ORDER:
        agg = {"late_frames": [], "missed_cycles": [], "rejected_frames": [], "exit_code": []}
        reasons: dict = {}
        for r in runs:
            n = r["nodes"].get(name)
            if not n:
                continue
            for k in agg:
                agg[k].append(n.get(k))
            for reason, c in (n.get("rejected_by_reason") or {}).items():
                reasons[reason] = reasons.get(reason, 0) + c
        counters[name] = {k: v for k, v in agg.items()}
        counters[name]["rejected_by_reason"] = reasons
    s["counters"] = counters
    analyses = [r["analysis"] for r in runs if r.get("analysis", {}).get("cycles")]
    if analyses:
        pooled = {k: [] for k in LATENCY_ROWS}
        for a in analyses:
            for k in LATENCY_ROWS:
                pooled[k] += a["latency_s"][k]
        s["latency"] = {k: percentiles(v) for k, v in pooled.items()}
        rates = [a["missed_deadlines"] / a["slots"] for a in analyses]
        s["miss_rate"] = _median(rates)
        s["miss_rate_range"] = _range(rates)
        s["skipped_syncs"] = [a["skipped_syncs"] for a in analyses]
        s["sync_period"] = percentiles([x for a in analyses for x in a["sync_period_s"]])
        seen = sum(sum(a["seen"].values()) for a in analyses)
        expected = sum(sum(a["expected"].values()) for a in analyses)
        s["listener_seen_fraction"] = seen / expected if expected else None
        s["slots"] = [a["slots"] for a in analyses]
        s["on_time"] = [a["on_time"] for a in analyses]
        s["sync_cycles"] = [a["cycles"] for a in analyses]
    drops = [r.get("udp_drops") for r in runs if r.get("udp_drops")]
    if drops:
        s["udp_drops"] = drops
    probes = [r["host_probe"] for r in runs if r.get("host_probe")]
    if probes:
        s["host_probe"] = {
            "late": percentiles([x for h in probes for x in h["late_s"]]),
            "stalls": [len(h["stalls_s"]) for h in probes],
            "longest_stall_s": [max(h["stalls_s"], default=0.0) for h in probes],
            "misses_in_stalls": [h["misses_in_stalls"] for h in probes],
            "cpus": probes[0]["cpus"], "notes": probes[0]["notes"]}
    return s


def _fmt_rate(v, ref=None) -> str:
    if v is None:
        return "-"
    text = f"{v:,.0f}" if v >= 100 else f"{v:.1f}"
    if ref:
        text += f" ({v / ref:.2f}x)"
    return text


def _fmt_us(v, ref=None) -> str:
    if v is None:
        return "-"
    text = f"{v * 1e6:,.0f}"
    if ref:
        text += f" ({v / ref:.2f}x)"
    return text


def _fmt_pct(p) -> str:
    if p is None:
        return "-"
    return f"{p['p50'] * 1e6:,.0f} / {p['p99'] * 1e6:,.0f} / {p['p99.9'] * 1e6:,.0f} / " \
           f"{p['max'] * 1e6:,.0f}"


def table(results: dict, transports: list[str], unavailable: dict, args, meta: dict) -> str:
    cols = transports + [t for t in unavailable if t not in transports]
    lines: list = [f"bench_bus: {meta['host']}", f"  {meta['mode']}"]

    def row(label, cells):     # laid out at the end, when every cell's width is known
        return (label, [str(c) for c in cells])

    def cell(t, fn):
        if t in unavailable:
            return "not available"
        return fn(t)
    lines.append(row("", cols))
    lines.append(("-",))
    ref_t = next((t for t in transports if t not in unavailable), None)
    lock = {t: results.get(t, {}).get("lockstep") for t in cols}
    rt = {t: results.get(t, {}).get("realtime") for t in cols}
    if not args.no_lockstep:
        ref = lock.get(ref_t) or {}
        lines.append(f"lockstep ({args.lockstep_cycles} cycles, medians of {args.repeats})")
        lines.append(row("  cycles/s", [cell(t, lambda t: _fmt_rate(
            (lock[t] or {}).get("cycles_per_s"),
            ref.get("cycles_per_s") if t != ref_t else None)) for t in cols]))
        lines.append(row("  CPU us/cycle, all nine", [cell(t, lambda t: _fmt_us(
            (lock[t] or {}).get("cpu_all_s_per_cycle"),
            ref.get("cpu_all_s_per_cycle") if t != ref_t else None)) for t in cols]))
        for name in NODE_ORDER:
            def per_node(t, name=name):
                s = lock[t] or {}
                if t in IN_PROCESS:
                    split = s.get("callback_cpu_s_per_cycle", {}).get(name)
                    return _fmt_us(split) + " (cb)" if split is not None else "-"
                return _fmt_us(s.get("cpu_s_per_cycle", {}).get(name))
            lines.append(row(f"    {name}", [cell(t, per_node) for t in cols]))
        if any((lock.get(t) or {}).get("bus_runner_s_per_cycle") for t in IN_PROCESS):
            lines.append(row("    bus and runner (in process)", [
                _fmt_us(lock[t]["bus_runner_s_per_cycle"]) + " (rest)"
                if t in IN_PROCESS and (lock.get(t) or {}).get("bus_runner_s_per_cycle")
                else "" for t in cols]))
        loop = results.get("_single_process_loop")
        if loop:
            lines.append(f"single-process loop (ClosedLoop, {loop['variant']} kernel, "
                         f"{loop['cycles']} cycles): {_fmt_rate(loop['cycles_per_s'])} cycles/s = "
                         f"{loop['cycles_per_s'] * PERIOD_S:.1f}x real time (median of "
                         f"{loop['repeats']})")
    if not args.no_realtime:
        lines.append(f"real time at 1 kHz ({args.realtime_cycles} cycles, {args.repeats} "
                     f"repeats; latencies from SYNC in us: p50 / p99 / p99.9 / max, pooled)")

        def miss(t):
            s = rt[t] or {}
            if s.get("miss_rate") is None:
                return "-"
            lo, hi = s["miss_rate_range"]
            return f"{100 * s['miss_rate']:.1f} % ({100 * lo:.1f}-{100 * hi:.1f})"
        lines.append(row("  deadline misses (1 ms slots)", [cell(t, miss) for t in cols]))
        lines.append(row("  SYNCs seen / on time, per run", [cell(t, lambda t: " ".join(
            f"{a}/{b}" for a, b in zip((rt[t] or {}).get("sync_cycles", []),
                                       (rt[t] or {}).get("on_time", []))) or "-")
            for t in cols]))
        for name in LATENCY_ROWS:
            lines.append(row(f"  {name}", [cell(t, lambda t, name=name: _fmt_pct(
                ((rt[t] or {}).get("latency") or {}).get(name))) for t in cols]))
        lines.append(row("  SYNC period", [cell(t, lambda t: _fmt_pct((rt[t] or {}).get(
            "sync_period"))) for t in cols]))
        lines.append(row("  1 ms slots without SYNC/run", [cell(t, lambda t: ", ".join(
            str(x) for x in (rt[t] or {}).get("skipped_syncs", [])) or "-") for t in cols]))
        lines.append(row("  cyclic frames seen / 23 per SYNC", [cell(t, lambda t: (
            f"{100 * (rt[t] or {})['listener_seen_fraction']:.1f} %"
            if (rt[t] or {}).get("listener_seen_fraction") is not None else "-")) for t in cols]))
        lines.append(row("  UDP drops: nodes/listener", [cell(t, lambda t: " ".join(
            f"{d['nodes']}/{d['listener']}" for d in (rt[t] or {}).get("udp_drops", [])) or "-")
            for t in cols]))
        lines.append(row("  CPU us/cycle, all nine", [cell(t, lambda t: _fmt_us(
            (rt[t] or {}).get("cpu_all_s_per_cycle"))) for t in cols]))
        lines.append(f"  host probe (one per CPU, pinned, SCHED_FIFO {PROBE_PRIORITY}: above "
                     f"every node; wake-up lateness on a 1 ms grid)")
        lines.append(row("    wake-up late, us", [cell(t, lambda t: _fmt_pct(
            ((rt[t] or {}).get("host_probe") or {}).get("late"))) for t in cols]))

        def stall_cell(t):
            h = (rt[t] or {}).get("host_probe")
            if not h:
                return "-"
            return " ".join(f"{n}/{1e3 * m:.1f}" for n, m in zip(h["stalls"],
                                                                  h["longest_stall_s"]))
        lines.append(row("    CPU stalls >= 1 ms / longest ms, per run",
                         [cell(t, stall_cell) for t in cols]))
        lines.append(row("    deadline misses in a stall, per run", [cell(t, lambda t: " ".join(
            f"{a}/{m}" for a, m in zip(((rt[t] or {}).get("host_probe") or {}).get(
                "misses_in_stalls", []), [sl - ot for sl, ot in zip(
                    (rt[t] or {}).get("slots", []), (rt[t] or {}).get("on_time", []))]))
            or "-") for t in cols]))

        def counter(t, node, key):
            s = (rt[t] or {}).get("counters", {}).get(node, {})
            vals = s.get(key, [])
            return "/".join(str(v) for v in vals) if vals else "-"
        lines.append("  node counters per repeat (late / missed / rejected)")
        for name in NODE_ORDER:
            lines.append(row(f"    {name}", [cell(t, lambda t, name=name: " ".join(
                f"{a}/{b}/{c}" for a, b, c in zip(
                    (rt[t] or {}).get("counters", {}).get(name, {}).get("late_frames", []),
                    (rt[t] or {}).get("counters", {}).get(name, {}).get("missed_cycles", []),
                    (rt[t] or {}).get("counters", {}).get(name, {}).get("rejected_frames", [])))
                or "-") for t in cols]))
    notes = []
    for t in cols:
        if t in unavailable:
            notes.append(f"{t}: not available: {unavailable[t]}")
        for pacing in ("lockstep", "realtime"):
            s = results.get(t, {}).get(pacing) or {}
            fails = list(dict.fromkeys(s.get("failures", [])))
            # the launcher names a failure twice ("X exited with status 3: why" and
            # "X: why"): keep the longer
            fails = [f for f in fails if not any(g != f and g.endswith(f.split(": ", 1)[-1])
                                                 and len(g) > len(f) for g in fails)]
            for f in fails[:4]:
                notes.append(f"{t} {pacing}: {f.splitlines()[0]}")
            if len(fails) > 4:
                notes.append(f"{t} {pacing}: ... {len(fails) - 4} more")
            reasons = {}
            for node, c in (s.get("counters") or {}).items():
                for reason, n in c.get("rejected_by_reason", {}).items():
                    reasons[f"{node}: {reason}"] = n
            if reasons:
                notes.append(f"{t} {pacing} rejected frames: " +
                             ", ".join(f"{k} x{v}" for k, v in sorted(reasons.items())))
    rows = [x for x in lines if isinstance(x, tuple) and len(x) == 2]
    label_w = max(len(r[0]) for r in rows) + 2
    widths = [max(len(r[1][i]) for r in rows if i < len(r[1])) + 3 for i in range(len(cols))]
    text = []
    for x in lines:
        if isinstance(x, str):
            text.append(x)
        elif len(x) == 1:
            text.append("-" * (label_w + sum(widths)))
        else:
            text.append(f"{x[0]:<{label_w}}" + "".join(f"{c:>{w}}" for c, w in zip(x[1], widths)))
    if notes:
        text.append("")
        text += notes
    return "\n".join(text)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.listen:
        return listen(args.listen)
    if args.probe:
        out, cpu = args.probe.rsplit(":", 1)
        return probe(out, int(cpu))
    if args.blas_threads:
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(args.blas_threads)
    if args.repeats < 1:
        print("error: --repeats must be >= 1", file=sys.stderr)
        return 2
    args.lockstep_cycles = args.lockstep_cycles or (300 if args.quick else 2000)
    realtime_s = args.realtime_s or (1.0 if args.quick else 60.0)
    args.realtime_cycles = int(round(realtime_s / PERIOD_S))
    wanted = list(TRANSPORTS) if args.transport == "all" else \
        [t.strip() for t in args.transport.split(",") if t.strip()]
    bad = [t for t in wanted if t not in TRANSPORTS]
    if bad:
        print(f"error: unknown transport {', '.join(bad)}; use {', '.join(TRANSPORTS)}",
              file=sys.stderr)
        return 2
    unavailable = {}
    if "socketcan" in wanted:
        ok, why = socketcan_status()
        if not ok:
            unavailable["socketcan"] = why
    transports = [t for t in wanted if t not in unavailable]
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-bus-"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                     else "")
    # repeat-major: every transport's i-th run next to the others' i-th, so a host whose
    # speed drifts over minutes (a shared one) shifts every column alike and the ratios hold
    plan = []
    if not args.no_lockstep:
        plan += [(t, "lockstep", args.lockstep_cycles, i)
                 for i in range(args.repeats) for t in transports]
        plan += [(t, "lockstep-split", args.lockstep_cycles, 0)
                 for t in transports if t in IN_PROCESS]
    if not args.no_realtime:                        # direct: nothing to listen on
        plan += [(t, "realtime", args.realtime_cycles, i)
                 for i in range(args.repeats) for t in transports if t != "direct"]
    raw: dict = {t: {"lockstep": [], "realtime": [], "split": None} for t in transports}
    t_start = time.perf_counter()
    for step, (t, pacing, n, i) in enumerate(plan, 1):
        what = {"lockstep-split": "lockstep, per-node CPU split (instrumented)"}.get(pacing, pacing)
        log(f"[{step}/{len(plan)}] {t}: {what}, {n} cycles, repeat {i + 1}/"
            f"{1 if pacing == 'lockstep-split' else args.repeats} "
            f"({time.perf_counter() - t_start:.0f} s so far)")
        if t in IN_PROCESS:
            timer = CallbackTimer() if pacing == "lockstep-split" else None
            r = run_virtual("lockstep" if timer else pacing, n, work, timer=timer,
                            listen_frames=pacing == "realtime", transport=t)
        else:
            r = run_launcher(t, pacing, n, work, env, listen_frames=pacing == "realtime")
        cps = 1e6 / r["cycle_wall_us_median"] if r.get("cycle_wall_us_median") else None
        extra = ""
        if r.get("analysis", {}).get("cycles"):
            a = r["analysis"]
            extra = f", deadline misses {a['missed_deadlines']}/{a['slots']}"
        log(f"    {r.get('cycles', 0)} cycles, {_fmt_rate(cps)} cycles/s (median cycle), "
            f"{r['wall_s']:.1f} s wall incl. start-up{extra}"
            + (f"; FAILED: {r['failures'][0].splitlines()[0]}" if r["failures"] else ""))
        if pacing == "lockstep-split":
            raw[t]["split"] = r
        else:
            raw[t][pacing].append(r)
    results: dict = {}
    for t in transports:
        results[t] = {}
        for pacing in ("lockstep", "realtime"):
            if raw[t][pacing]:
                results[t][pacing] = summarize(raw[t][pacing])
        split = raw[t]["split"]
        if split and split.get("cycles") and "lockstep" in results[t]:
            n = split["cycles"]
            per = {k: v / n for k, v in split["callback_cpu_s"].items()}
            results[t]["lockstep"]["callback_cpu_s_per_cycle"] = per
            total = split["cpu_s_all"] / n if split.get("cpu_s_all") else None
            if total is not None:
                results[t]["lockstep"]["bus_runner_s_per_cycle"] = total - sum(per.values())
    if not args.no_lockstep:
        log(f"single-process loop: {args.lockstep_cycles} cycles x {args.repeats}")
        results["_single_process_loop"] = single_process_loop(args.lockstep_cycles, args.repeats)
    if args.png:
        try:
            latency_histogram(raw, args.png)
            log(f"latency histogram: {args.png}")
        except OSError as exc:
            print(f"error: --png {args.png}: cannot write it ({exc.strerror})", file=sys.stderr)
    load = os.getloadavg()
    meta = {"host": f"{os.cpu_count()} CPUs, load average {load[0]:.1f} / {load[1]:.1f} / "
                    f"{load[2]:.1f} at the end, python {sys.version.split()[0]}, "
                    f"{time.perf_counter() - t_start:.0f} s total",
            "mode": f"{'quick' if args.quick else 'full'} mode; BLAS threads per process: "
                    f"{args.blas_threads or 'as the environment says'}; "
                    + ("in the QEMU guest (TCG: every number is emulated-CPU time); "
                       if os.environ.get("ROBOT_EMU_IN_GUEST") else "")
                    + "ratios vs the first column in ()"}
    print(table(results, wanted, unavailable, args, meta))
    if args.json:
        def slim(run):   # the per-frame latency lists stay out of the JSON
            if not run or "analysis" not in run:
                return run
            a = {k: v for k, v in run["analysis"].items()
                 if k not in ("latency_s", "sync_period_s", "missed_sync_t")}
            out = {**run, "analysis": a}
            if "host_probe" in run:
                out["host_probe"] = {k: v for k, v in run["host_probe"].items() if k != "late_s"}
            return out
        runs = {t: {"lockstep": [slim(r) for r in v["lockstep"]],
                    "realtime": [slim(r) for r in v["realtime"]], "split": slim(v["split"])}
                for t, v in raw.items()}
        try:
            Path(args.json).write_text(json.dumps({"meta": meta, "results": results,
                                                   "unavailable": unavailable, "runs": runs},
                                                  indent=1, default=str))
        except OSError as exc:
            print(f"error: --json {args.json}: cannot write it ({exc.strerror}); the table "
                  f"above is the whole result", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
