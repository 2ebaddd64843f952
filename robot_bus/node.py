"""What every bus node shares: an outbox, timers, counters, and the runners.

A node is hardware-free (moteus style): it gets frames and the time through
``on_frame`` / ``on_timer`` and puts what it wants to send in its outbox; it
never touches a bus.  Two runners move frames:

- ``run_node``: one node in its own process, ``select`` over its buses'
  file descriptors (socketcan, udp_multicast), with a short spin before
  a deadline so real-time SYNC is on time.
- ``run_direct``: several nodes in one thread, each frame handed from the
  sender's outbox to its subscribers as it is (no python-can, no copies), as
  socketcan's kernel filters would pass it; round-robin, deterministic in
  lockstep.  What the tests and the in-process harness run.
- ``run_in_process``: the same over python-can ``virtual`` buses, where
  something else on those buses (a recorder) must see the frames.
"""
from __future__ import annotations

import collections
import csv
import gc
import os
import select
import sys
import signal
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, NamedTuple, Sequence

import can

from . import protocol as p
from .frames import bus_of
from .realtime import SYNC_SPIN_S

PACINGS = ("lockstep", "realtime")
# every node's heartbeat producer time (CiA 301 object 0x1017)
DEFAULT_HEARTBEAT_PERIOD_S = 0.1
# real time: a peer whose cyclic frames are missing this many cycles in a row has failed
MISSING_CYCLES_TO_FAULT = 3
# real time: that count starts once the peer has kept the cycle IN_STEP_CYCLES times in a
# row (as a CiA 301 heartbeat consumer starts guarding with the first heartbeat), or
# ARMING_CYCLES after the first SYNC for one that never does (a peer dead from the start
# is found at cycle ARMING_CYCLES instead of MISSING_CYCLES_TO_FAULT): nine processes that
# idled through start-up take some cycles to come into step (cold caches, first runs of
# every code path), and a first answer in time can still be followed by a stall
IN_STEP_CYCLES = 10
ARMING_CYCLES = 25
# cycles a node keeps for its fault record (libfranka keeps the last 50 states too)
FAULT_RECORD_CYCLES = 50
# EMCYs wait for their node's slot (protocol.EMCY_SLOTS) while cycles run; with no cycle
# for this long (no master: an idle bus) they go at once
EMCY_IDLE_NS = 5_000_000
# the answer to one node's own SDO request cannot flood the bus, and must come before
# the SDO abort it explains
EMCY_AT_ONCE = frozenset({p.EmcyCode.PARAMETER_REFUSED})
EMCY_QUEUE_LENGTH = 8
EMCY_LOG_LENGTH = 1000        # EMCYs kept for the report
# a node whose deadline cannot be computed polls at this interval instead of dying
_FALLBACK_POLL_NS = 10_000_000


class Outgoing(NamedTuple):
    """A frame a node sends (a tuple: built several times a cycle)."""

    role: str
    arbitration_id: int
    data: bytes
    fd: bool


class Trace(Mapping):
    """A node's per-cycle record: one tuple a cycle appended, read as columns
    (name -> list, like a dict of lists)."""

    def __init__(self, columns: Sequence[str]):
        self.columns = tuple(columns)
        self.rows: list[tuple] = []
        self.append = self.rows.append

    def replace_last(self, column: str, value) -> None:
        """The last row's ``column`` re-written (a cycle integrated again)."""
        row = list(self.rows[-1])
        row[self.columns.index(column)] = value
        self.rows[-1] = tuple(row)

    def __getitem__(self, column: str) -> list:
        i = self.columns.index(column)
        return [row[i] for row in self.rows]

    def __iter__(self):
        return iter(self.columns)

    def __len__(self) -> int:
        return len(self.columns)


class PeerArming:
    """Real time: whether each of ``n`` peers' missing cycles count yet (IN_STEP_CYCLES,
    ARMING_CYCLES).  ``kept(i, in_time)`` once per cycle and peer."""

    def __init__(self, n: int):
        self._run = [0] * n
        self._armed = [False] * n

    def kept(self, i: int, in_time: bool) -> None:
        if not self._armed[i]:
            self._run[i] = self._run[i] + 1 if in_time else 0
            self._armed[i] = self._run[i] >= IN_STEP_CYCLES

    def armed(self, i: int, cycles_run: int) -> bool:
        return self._armed[i] or cycles_run >= ARMING_CYCLES


class CycleWindow:
    """On-time record of the last ``size`` cycles (libfranka-style success rate)."""

    def __init__(self, size: int = 100):
        self._window: collections.deque[bool] = collections.deque(maxlen=size)
        self.consecutive_misses = 0
        self.cpu_at_first_cycle_s: float | None = None

    def record(self, on_time: bool) -> None:
        if self.cpu_at_first_cycle_s is None:
            self.cpu_at_first_cycle_s = time.process_time()
        self._window.append(on_time)
        self.consecutive_misses = 0 if on_time else self.consecutive_misses + 1

    @property
    def success_rate(self) -> float:
        return sum(self._window) / len(self._window) if self._window else 1.0


@dataclass
class NodeCounters:
    """Per-node frame accounting (reported at exit and through SDO 0x2100)."""

    frames_received: int = 0
    frames_sent: int = 0
    cycles: int = 0
    late_frames: int = 0
    missed_cycles: int = 0
    rejected_frames: int = 0
    rejected_by_reason: dict = field(default_factory=dict)
    cycle_relearnt: int = 0      # the cycle count taken afresh from frames that kept coming

    def reject(self, reason: str) -> None:
        self.rejected_frames += 1
        self.rejected_by_reason[reason] = self.rejected_by_reason.get(reason, 0) + 1

    def to_dict(self) -> dict:
        return dict(frames_received=self.frames_received, frames_sent=self.frames_sent,
                    cycles=self.cycles, late_frames=self.late_frames,
                    missed_cycles=self.missed_cycles, rejected_frames=self.rejected_frames,
                    rejected_by_reason=dict(self.rejected_by_reason),
                    cycle_relearnt=self.cycle_relearnt)


class Node:
    """Base of the joint DSP, plant and robot-controller nodes.

    Runners call ``handle_frame`` / ``handle_timer`` / ``deadline_ns``: whatever a
    frame does to a node's code, the node counts it and goes on.  A node keeps
    its last ``FAULT_RECORD_CYCLES`` cycles (``record_cycle``); ``fault()``
    freezes them as the fault record.
    """

    name = "node"
    node_id = 0
    fault_record_columns: tuple[str, ...] = ()   # one name per value of record_cycle()

    def __init__(self, *, heartbeat_period_s: float = DEFAULT_HEARTBEAT_PERIOD_S,
                 emcy_min_interval_s: float = 0.1):
        self.outbox: list[Outgoing] = []
        self.counters = NodeCounters()
        self.window = CycleWindow()
        self.done = False
        self.exit_code = 0
        self.failure: str | None = None
        self.heartbeat_period_ns = int(heartbeat_period_s * 1e9)
        self._next_heartbeat_ns = 0
        self._emcy_min_interval_ns = int(emcy_min_interval_s * 1e9)
        self._last_emcy_ns: dict[int, int] = {}
        self.emcy_sent: collections.deque[tuple[int, int]] = collections.deque(
            maxlen=EMCY_LOG_LENGTH)                      # (code, detail), as reported
        self._emcy_queue: collections.deque[tuple[bytes, int]] = collections.deque(
            maxlen=EMCY_QUEUE_LENGTH)
        self._emcy_cycle_seen: int | None = None
        self._emcy_cycle_changed_ns = 0
        self._emcy_sent_in_cycle: int | None = None
        self.nmt_state = p.NmtState.BOOT_UP
        self.history: collections.deque[tuple] = collections.deque(maxlen=FAULT_RECORD_CYCLES)
        self.fault_record: list[tuple] | None = None   # history when the first fault came
        self.fault_reason: str | None = None
        self.fault_at_ns: int | None = None
        self.fault_record_path: str | None = None
        self.on_fault: Callable[["Node"], None] | None = None   # e.g. write the record at once
        self.internal_errors = 0
        self.internal_error_text: str | None = None
        self.runtime_notes: list[str] = []     # what the OS granted (run_node, real time)

    # --- to override -----------------------------------------------------------------
    def subscriptions(self) -> Mapping[str, Iterable[int] | None]:
        """role -> COB-IDs this node receives (None: every frame)."""
        raise NotImplementedError

    def start(self, now_ns: int) -> None:
        self.send("robot", p.HEARTBEAT_BASE + self.node_id, p.encode_heartbeat(p.NmtState.BOOT_UP))
        self.nmt_state = p.NmtState.PRE_OPERATIONAL
        self._next_heartbeat_ns = now_ns + self.heartbeat_period_ns

    def on_frame(self, role: str, arbitration_id: int, data: bytes, now_ns: int) -> None:
        raise NotImplementedError

    def on_timer(self, now_ns: int) -> None:
        if self.heartbeat_period_ns and now_ns >= self._next_heartbeat_ns:
            self.send("robot", p.HEARTBEAT_BASE + self.node_id, p.encode_heartbeat(self.nmt_state))
            self._next_heartbeat_ns = now_ns + self.heartbeat_period_ns

    def next_deadline_ns(self) -> int | None:
        return self._next_heartbeat_ns if self.heartbeat_period_ns else None

    def frames_wait_for_deadline(self) -> bool:
        """Whether the frames that come before this node's next deadline can wait for it
        (run_node then wakes once, at the deadline, and hands each over with its arrival
        time) instead of waking the node one by one."""
        return False

    def current_cycle(self) -> int | None:
        """The bus cycle this node is in (None: none runs); times its EMCY slot."""
        return None

    def stop(self, reason: str) -> None:
        """Asked to stop from outside (signal): go to the safe state and finish."""
        self.done = True

    def report(self) -> dict:
        start = self.window.cpu_at_first_cycle_s
        cpu = time.process_time() - start if start is not None else None
        return {"node": self.name, "exit_code": self.exit_code, "failure": self.failure,
                "cpu_s": cpu,
                "success_rate": self.window.success_rate, **self.counters.to_dict(),
                "emcy_sent": [f"0x{c:04x}/{d}" for c, d in self.emcy_sent],
                "emcy_unsent": len(self._emcy_queue),
                "fault": self.fault_reason, "fault_record": self.fault_record_path,
                "internal_errors": self.internal_errors,
                "internal_error": self.internal_error_text,
                "runtime": self.runtime_notes}

    # --- what the runners call -----------------------------------------------------
    def handle_frame(self, role: str, arbitration_id: int, data: bytes, now_ns: int) -> None:
        """``on_frame``, with a backstop: no frame may take the node down."""
        try:
            self.on_frame(role, arbitration_id, data, now_ns)
        except Exception as exc:    # a bug; the fuzz tests keep this at zero
            self._internal_error(exc, f"frame 0x{arbitration_id:03x}", now_ns)
        self._send_emcy(now_ns)

    def handle_timer(self, now_ns: int) -> None:
        try:
            self.on_timer(now_ns)
        except Exception as exc:
            self._internal_error(exc, "timer", now_ns)
        self._send_emcy(now_ns)

    def deadline_ns(self, now_ns: int) -> int | None:
        try:
            deadline = self.next_deadline_ns()
        except Exception as exc:
            self._internal_error(exc, "deadline", now_ns)
            return now_ns + _FALLBACK_POLL_NS
        if self._emcy_queue:
            idle_at = self._emcy_cycle_changed_ns + EMCY_IDLE_NS
            deadline = idle_at if deadline is None else min(deadline, idle_at)
        return deadline

    def _internal_error(self, exc: Exception, where: str, now_ns: int) -> None:
        self.internal_errors += 1
        self.counters.reject(f"internal error ({type(exc).__name__})")
        if self.internal_error_text is None:
            self.internal_error_text = f"{where}: {type(exc).__name__}: {exc}"
            traceback.print_exc(file=sys.stderr)
        self.emcy(p.EmcyCode.SOFTWARE_INTERNAL, 0, 0, 0, now_ns)

    # --- fault record ----------------------------------------------------------------
    def record_cycle(self, row: tuple) -> None:
        """One cycle's inputs, outputs, state and flags (``fault_record_columns``)."""
        self.history.append(row)

    def fault(self, message: str, now_ns: int) -> None:
        """The node took a safe state because something failed: keep what led to it."""
        if self.failure is None:
            self.failure = message
        if self.fault_record is not None:
            return
        self.fault_record = list(self.history)
        self.fault_reason = message
        self.fault_at_ns = now_ns
        if self.on_fault is not None:
            self.on_fault(self)

    # --- helpers ---------------------------------------------------------------------
    def nmt_for_me(self, data: bytes) -> p.NmtCommand | None:
        """The NMT command in ``data`` if it is addressed to this node (or to all)."""
        try:
            command, node = p.decode_nmt(data)
        except p.ProtocolError:
            self.counters.reject("NMT")
            return None
        return command if node in (0, self.node_id) else None

    def reject_malformed(self, frame: str, exc: p.ProtocolError) -> None:
        """Count a frame the codec refused, as '<FRAME> length' or '<FRAME> value'."""
        what = "length" if isinstance(exc, p.FrameLengthError) else "value"
        self.counters.reject(f"{frame} {what}")

    def send(self, role: str, arbitration_id: int, data: bytes, fd: bool = False) -> None:
        self.outbox.append(Outgoing(role, arbitration_id, data, fd))

    def emcy(self, code: p.EmcyCode, state: int, cycle: int, detail: int, now_ns: int) -> None:
        """Report an EMCY: at most one per code per ``emcy_min_interval_s``, sent in this
        node's cycle slot (``protocol.emcy_slot``) so that reports never flood the bus."""
        last = self._last_emcy_ns.get(int(code))
        if last is not None and now_ns - last < self._emcy_min_interval_ns:
            return
        self._last_emcy_ns[int(code)] = now_ns
        self.emcy_sent.append((int(code), detail))
        frame = p.encode_emcy(code, state, cycle, detail)
        if code in EMCY_AT_ONCE:
            self.send("robot", p.EMCY_BASE + self.node_id, frame)
        else:
            self._emcy_queue.append(frame)
            self._send_emcy(now_ns)

    def _send_emcy(self, now_ns: int) -> None:
        if not self._emcy_queue:
            return
        cycle = self.current_cycle()
        if cycle != self._emcy_cycle_seen:
            self._emcy_cycle_seen, self._emcy_cycle_changed_ns = cycle, now_ns
        if cycle is None or now_ns - self._emcy_cycle_changed_ns >= EMCY_IDLE_NS:
            while self._emcy_queue:          # no cycle runs: the bus has room
                self.send("robot", p.EMCY_BASE + self.node_id, self._emcy_queue.popleft())
        elif (cycle % p.EMCY_SLOTS == p.emcy_slot(self.node_id)
              and self._emcy_sent_in_cycle != cycle):
            self._emcy_sent_in_cycle = cycle
            self.send("robot", p.EMCY_BASE + self.node_id, self._emcy_queue.popleft())


def write_fault_record(node: Node, directory: str | Path) -> Path | None:
    """``<directory>/<node>.csv``: the node's last cycles before its first fault."""
    if node.fault_record is None:
        return None
    path = Path(directory) / f"{node.name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        f.write(f"# {node.name} fault: {node.fault_reason}\n"
                f"# the last {len(node.fault_record)} cycles before it (monotonic ns in t_ns)\n")
        writer = csv.writer(f)
        writer.writerow(node.fault_record_columns)
        writer.writerows(node.fault_record)
    node.fault_record_path = str(path)
    return path


def _message(out: Outgoing) -> can.Message:
    return can.Message(arbitration_id=out.arbitration_id, data=out.data, is_extended_id=False,
                       is_fd=out.fd, bitrate_switch=out.fd)


class OwnEchoes:
    """The frames a node sent on a bus that loops every frame back to its sender
    (udp_multicast), recognised when they return and kept from the node: on every
    transport a node sees what SocketCAN shows it, the others' frames only.  Only the
    IDs it would receive (``ids``; None: all) are kept, at most ``limit`` of them."""

    def __init__(self, ids: Iterable[int] | None, limit: int = 256):
        self.ids = None if ids is None else frozenset(ids)
        self.limit = limit
        self._pending: dict[tuple[int, bytes], int] = {}
        self._order: collections.deque[tuple[int, bytes]] = collections.deque()

    def sent(self, arbitration_id: int, data: bytes) -> None:
        if self.ids is not None and arbitration_id not in self.ids:
            return
        key = (arbitration_id, bytes(data))
        self._pending[key] = self._pending.get(key, 0) + 1
        self._order.append(key)
        if len(self._order) > self.limit:           # never came back (lost): forgotten
            self._forget(self._order.popleft())

    def returned(self, arbitration_id: int, data: bytes) -> bool:
        """Whether this frame is one of ours coming back (it is forgotten then)."""
        if not self._pending:
            return False
        key = (arbitration_id, data)
        if key not in self._pending:
            return False
        self._forget(key)
        self._order.remove(key)
        return True

    def _forget(self, key) -> None:
        n = self._pending[key] - 1
        if n:
            self._pending[key] = n
        else:
            del self._pending[key]


def _flush(node: Node, buses: Mapping[str, can.BusABC], send_ports: Mapping | None = None,
           echoes: Mapping[str, OwnEchoes] | None = None) -> None:
    """Send the node's outbox: through a role's fast port where it has one, else python-can;
    on a bus that echoes, what was sent is remembered to be recognised on its return."""
    if not node.outbox:
        return
    ports = send_ports or {}
    for out in node.outbox:
        port = ports.get(out.role)
        if port is not None:
            port.send(out.arbitration_id, out.data, out.fd)
        else:
            buses[out.role].send(_message(out))
        if echoes:
            echo = echoes.get(out.role)
            if echo is not None:
                echo.sent(out.arbitration_id, out.data)
    node.counters.frames_sent += len(node.outbox)
    node.outbox.clear()


_FRAME_LOG = os.environ.get("ROBOT_EMU_FRAME_LOG") == "1"
_UNDECODABLE = can.Message()   # marker: something was read, but it was not a frame


def _deliver(node: Node, role: str, msg: can.Message, now_ns: int,
             echo: OwnEchoes | None = None) -> None:
    _hand_over(node, role, msg.arbitration_id, bytes(msg.data),
               not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id), now_ns,
               echo)


def _hand_over(node: Node, role: str, can_id: int, data: bytes, standard: bool,
               now_ns: int, echo: OwnEchoes | None = None) -> None:
    """One received frame to the node; anything but a standard data frame is counted.
    One of the node's own frames coming back (``echo``: a bus that loops them) is not
    the node's to see."""
    if echo is not None and standard and echo.returned(can_id, data):
        return
    if _FRAME_LOG:
        print(f"{now_ns} rx {role} 0x{can_id:03x} {data[:4].hex()}", file=sys.stderr)
    if not standard:
        node.counters.reject("not a standard data frame")
        return
    node.counters.frames_received += 1
    node.handle_frame(role, can_id, data, now_ns)


def _receive(node: Node, bus: can.BusABC) -> can.Message | None:
    """``bus.recv(0)``; a datagram python-can cannot unpack is counted, not raised."""
    try:
        return bus.recv(0.0)
    except can.CanOperationError:
        node.counters.reject("undecodable datagram")
        return _UNDECODABLE


def run_node(node: Node, buses: Mapping[str, can.BusABC], *, spin_s: float = SYNC_SPIN_S,
             handle_signals: bool = True, max_frames_per_wake: int = 256,
             realtime: bool = False) -> int:
    """Run one node until it is done; returns its exit code.

    ``buses``: role -> bus; the same bus object may serve both roles.
    SIGTERM / SIGINT ask the node to stop (safe state, report, exit).
    ``realtime``: ask the OS for the node's SCHED_FIFO priority, locked memory and
    1 ns timer slack, and freeze the garbage collector after start-up
    (``robot_bus.realtime``); what was granted is in ``node.runtime_notes``.
    Deadlines are absolute; the last ``spin_s`` before one is spun, not slept.
    """
    if handle_signals:
        def _stop(signum, _frame):
            node.stop(f"signal {signal.Signals(signum).name}")
        signal.signal(signal.SIGTERM, _stop)
        signal.signal(signal.SIGINT, _stop)
    by_fd: dict[int, tuple[str, can.BusABC]] = {}
    for role, bus in buses.items():
        fd = bus.fileno()
        if fd < 0:
            raise p.RobotBusError(f"bus for role {role!r} has no file descriptor; "
                                  f"use run_in_process for the virtual interface")
        by_fd.setdefault(fd, (role, bus))
    fds = list(by_fd)
    ports = _fast_ports(node, by_fd, buses)
    send_ports = {role: ports[b.fileno()] for role, b in buses.items() if b.fileno() in ports}
    echo_by_fd = _own_echoes(node, by_fd, buses)
    echoes = {role: echo_by_fd[b.fileno()] for role, b in buses.items() if b.fileno() in echo_by_fd}
    clock = time.monotonic_ns
    undo_realtime = None
    from .realtime import freeze_gc, node_priority, realtime_setup
    if realtime:
        node.runtime_notes, undo_realtime = realtime_setup(priority=node_priority(node.name),
                                                           lock_memory=True)
    node.start(clock())
    _flush(node, buses, send_ports, echoes)
    # in every pacing: a cycle makes no cyclic garbage, so a collection inside one only
    # costs (some 3 % of an in-process lockstep run)
    frozen = freeze_gc()
    if realtime:
        node.runtime_notes.append(frozen)
    try:
        _serve(node, buses, by_fd, fds, spin_s, max_frames_per_wake, ports, send_ports,
               echoes, echo_by_fd)
    finally:
        if undo_realtime is not None:
            undo_realtime()
        gc.enable()
    _flush(node, buses, send_ports, echoes)
    return node.exit_code


def subscribed_ids(subscriptions: Mapping[str, Iterable[int] | None]) -> list[int] | None:
    """The COB-IDs of all roles together, for a node whose roles share one bus
    (None: every frame, if any role wants every frame)."""
    if any(ids is None for ids in subscriptions.values()):
        return None
    return [i for ids in subscriptions.values() for i in ids]


def _udp_buses(node: Node, by_fd, buses) -> list:
    """[(fd, bus, the COB-IDs the node takes from it or None: all)] of the node's
    udp_multicast buses."""
    from can.interfaces.udp_multicast import UdpMulticastBus
    subs = node.subscriptions()
    shared = buses.get("robot") is buses.get("plant")
    return [(fd, bus, subscribed_ids(subs) if shared else subs.get(role))
            for fd, (role, bus) in by_fd.items() if isinstance(bus, UdpMulticastBus)]


def _fast_ports(node: Node, by_fd, buses) -> dict:
    """fd -> FastUdpPort for the node's udp_multicast buses (python-can's socket, no
    can.Message per frame); where python-can's datagram is not the known one, none."""
    from .udp_datagram import FastUdpPort, FilterUnavailable
    ports = {}
    for fd, bus, ids in _udp_buses(node, by_fd, buses):
        try:
            ports[fd] = FastUdpPort(bus, fd=bus.protocol == can.CanProtocol.CAN_FD, ids=ids)
        except FilterUnavailable as exc:
            print(f"warning: {node.name}: frames through python-can, not the fast path ({exc})",
                  file=sys.stderr)
            return {}
    return ports


def _own_echoes(node: Node, by_fd, buses) -> dict:
    """fd -> OwnEchoes for the node's buses that loop frames back (udp_multicast)."""
    return {fd: OwnEchoes(ids) for fd, _bus, ids in _udp_buses(node, by_fd, buses)}


def _serve(node: Node, buses, by_fd, fds, spin_s: float, max_frames_per_wake: int,
           ports: Mapping, send_ports: Mapping, echoes: Mapping, echo_by_fd: Mapping) -> None:
    """The loop of run_node: wait for a frame or the node's deadline, hand it over.

    A node whose frames can wait for its deadline (``frames_wait_for_deadline``) sleeps
    until the spin before it and then reads what came, each frame handed over with the
    time it arrived (the kernel's receive stamp): one wake per cycle instead of one per
    frame, and no preempting the peers that are still answering."""
    spin_ns = int(spin_s * 1e9)
    clock = time.monotonic_ns
    shared = buses.get("robot") is buses.get("plant")
    polled_ns = clock()             # when the sockets were last read empty
    while not node.done:
        now = clock()
        deadline = node.deadline_ns(now)
        stamped = node.frames_wait_for_deadline()    # frames wait: read them stamped
        wait_fds = fds
        if deadline is None:
            timeout = 0.1
        else:
            remaining = deadline - now
            timeout = 0.0 if remaining <= spin_ns else (remaining - spin_ns) / 1e9
            if timeout and stamped:
                wait_fds = []
        try:
            ready, _, _ = select.select(wait_fds, [], [], timeout)
        except InterruptedError:
            ready = []
        if wait_fds is not fds:
            continue                 # slept to the spin; now the frames that came
        wall_minus_clock = time.time_ns() - clock() if stamped else 0
        if len(ready) > 1:   # robot bus first: NMT/COMMAND were sent before the SYNC that
            ready.sort(key=lambda f: by_fd[f][0] != "robot")   # made these SENSORS
        for fd in ready:
            role, bus = by_fd[fd]
            port = ports.get(fd)
            echo = echo_by_fd.get(fd)
            if port is not None:
                before = port.undecodable
                for frame in port.receive(stamped):
                    can_id, data, standard = frame[0], frame[1], frame[2]
                    at = clock() if not stamped else _arrival_ns(
                        frame[3], wall_minus_clock, polled_ns, clock())
                    _hand_over(node, _role_by_id(role, can_id, shared), can_id, data,
                               bool(standard), at, echo)
                    _flush(node, buses, send_ports, echoes)
                for _ in range(port.undecodable - before):
                    node.counters.reject("undecodable datagram")
                continue
            for _ in range(max_frames_per_wake):
                msg = _receive(node, bus)
                if msg is None:
                    # python-can's recv(0) also returns None for a frame its software
                    # filter dropped: only an empty socket ends the drain
                    if select.select([fd], [], [], 0.0)[0]:
                        continue
                    break
                if msg is _UNDECODABLE:
                    continue
                at = clock() if not stamped else _arrival_ns(
                    round(msg.timestamp * 1e9), wall_minus_clock, polled_ns, clock())
                _deliver(node, _role_of(role, msg, buses), msg, at, echo)
                _flush(node, buses, send_ports, echoes)
        now = clock()
        polled_ns = now
        if deadline is not None and now >= deadline:
            node.handle_timer(now)
            _flush(node, buses, send_ports, echoes)


def _arrival_ns(stamp_wall_ns: int | None, wall_minus_clock: int, earliest: int,
                now: int) -> int:
    """A frame's receive stamp (CLOCK_REALTIME ns) on the monotonic clock, never before
    the sockets were last read empty nor after now (no stamp: now)."""
    if stamp_wall_ns is None:
        return now
    return min(now, max(earliest, stamp_wall_ns - wall_minus_clock))


def _role_of(role: str, msg: can.Message, buses: Mapping[str, can.BusABC]) -> str:
    return _role_by_id(role, msg.arbitration_id, buses.get("robot") is buses.get("plant"))


def _role_by_id(role: str, arbitration_id: int, shared: bool) -> str:
    """On a shared robot+plant bus, the plant-bus frames still arrive as role 'plant'."""
    return bus_of(arbitration_id) if shared else role


class InProcessRunner:
    """Nodes in this thread, each on its own python-can buses (``virtual``), stepped
    from outside: ``start()`` once, then ``pump(node)`` whenever that node should take
    every frame queued for it and its timer if due.  ``run_in_process`` drives it until
    the nodes are done; a harness (the regression check) drives it frame by frame."""

    def __init__(self, nodes: Sequence[Node], buses_of: Mapping[str, Mapping[str, can.BusABC]]):
        self.nodes = list(nodes)
        self.buses_of = buses_of

    def start(self) -> None:
        for node in self.nodes:
            node.start(time.monotonic_ns())
            _flush(node, self.buses_of[node.name])

    def pump(self, node: Node) -> bool:
        """``node`` takes its queued frames (answering each) and its due timer; True if
        a frame moved."""
        clock = time.monotonic_ns
        buses = self.buses_of[node.name]
        progressed = False
        seen = set()
        for role, bus in buses.items():
            if id(bus) in seen:
                continue
            seen.add(id(bus))
            queue = getattr(bus, "queue", None)   # python-can virtual bus
            while True:
                msg = _receive(node, bus)
                if msg is None:
                    if queue is not None and not queue.empty():
                        continue     # a frame the software filter dropped
                    break
                progressed = True
                if msg is _UNDECODABLE:
                    continue
                _deliver(node, _role_of(role, msg, buses), msg, clock())
                _flush(node, buses)
        now = clock()
        deadline = node.deadline_ns(now)
        if deadline is not None and now >= deadline:
            node.handle_timer(now)
            _flush(node, buses)
        return progressed


def run_in_process(nodes: Sequence[Node], buses_of: Mapping[str, Mapping[str, can.BusABC]], *,
                   timeout_s: float = 600.0, idle: Callable[[], None] | None = None) -> dict[str, int]:
    """Run several nodes in this thread until all are done (or ``timeout_s``).

    ``buses_of``: node name -> {role: bus}.  Returns node name -> exit code.
    """
    t_end = time.monotonic_ns() + int(timeout_s * 1e9)
    runner = InProcessRunner(nodes, buses_of)
    runner.start()
    live = list(nodes)
    while live:
        progressed = False
        for node in live:
            progressed |= runner.pump(node)
        live = [n for n in live if not n.done]
        if not progressed:
            _nothing_moved(live, t_end, timeout_s, idle)
    return {n.name: n.exit_code for n in nodes}


def _nothing_moved(live: Sequence[Node], t_end_ns: int, timeout_s: float,
                   idle: Callable[[], None] | None) -> None:
    """A round of an in-process run where no frame moved: past the time limit the live
    nodes stop and the run fails; else ``idle``."""
    if time.monotonic_ns() > t_end_ns:
        for node in live:
            node.stop("in-process run timed out")
        raise p.RobotBusError(f"in-process run did not finish within {timeout_s} s; "
                              f"still running: {', '.join(n.name for n in live)}")
    if idle is not None:
        idle()


def run_direct(nodes: Sequence[Node], *, shared_bus: bool = False, timeout_s: float = 600.0,
               idle: Callable[[], None] | None = None) -> dict[str, int]:
    """Run several nodes in this thread until all are done (or ``timeout_s``), frames
    routed straight from outbox to inbox by the nodes' ``subscriptions()``.

    ``shared_bus``: robot and plant bus are one bus (every frame reaches every
    subscriber of its ID, on the role its ID range belongs to, ``_role_by_id``).
    A node never receives its own frames.  Returns node name -> exit code.
    """
    clock = time.monotonic_ns
    t_end = clock() + int(timeout_s * 1e9)
    inbox: dict[str, collections.deque] = {n.name: collections.deque() for n in nodes}
    # role -> [(inbox, node, IDs or None)]
    receivers: dict[str, list] = {"robot": [], "plant": []}
    for node in nodes:
        subs = node.subscriptions()
        if shared_bus:
            ids = subscribed_ids(subs)
            for role in receivers:
                receivers[role].append((inbox[node.name], node,
                                        None if ids is None else frozenset(ids)))
        else:
            for role, ids in subs.items():
                receivers[role].append((inbox[node.name], node,
                                        None if ids is None else frozenset(ids)))

    # (sender, role sent on, COB-ID) -> (role received on, the inboxes): the filter runs
    # once per kind of frame, not per frame
    routes: dict[tuple, tuple[str, list]] = {}

    def route_of(sender: Node, sent_role: str, cob: int) -> tuple[str, list]:
        role = _role_by_id(sent_role, cob, shared_bus)
        boxes = [box for box, node, ids in receivers[role]
                 if node is not sender and (ids is None or cob in ids)]
        routes[(sender.name, sent_role, cob)] = role, boxes
        return role, boxes

    def route(sender: Node) -> None:
        out = sender.outbox
        if not out:
            return
        name = sender.name
        for o in out:
            cob = o.arbitration_id
            found = routes.get((name, o.role, cob))
            role, boxes = found if found is not None else route_of(sender, o.role, cob)
            frame = (role, cob, o.data)
            for box in boxes:
                box.append(frame)
        sender.counters.frames_sent += len(out)
        out.clear()

    for node in nodes:
        node.start(clock())
        route(node)
    collecting = gc.isenabled()
    gc.disable()             # the cycles make no cyclic garbage (as in serve)
    try:
        _run_direct_cycles(nodes, inbox, route, clock, t_end, timeout_s, idle)
    finally:
        if collecting:
            gc.enable()
    return {n.name: n.exit_code for n in nodes}


def _run_direct_cycles(nodes, inbox, route, clock, t_end, timeout_s, idle) -> None:
    live = list(nodes)
    while live:
        progressed = False
        for node in live:
            box = inbox[node.name]
            while box:
                role, cob, data = box.popleft()
                progressed = True
                if node.done:
                    continue
                node.counters.frames_received += 1
                node.handle_frame(role, cob, data, clock())
                route(node)
            now = clock()
            deadline = node.deadline_ns(now)
            if deadline is not None and now >= deadline:
                node.handle_timer(now)
                route(node)
        live = [n for n in live if not n.done]
        if not progressed:
            _nothing_moved(live, t_end, timeout_s, idle)
