"""Discrete-event simulation of a bus of nodes: real-time pacing, deterministically.

Each node is its own processor (as a joint DSP is): handling a frame or a
timer costs it ``cost_ns(node_name)`` of simulated CPU time, during which
further frames for it queue up.  Each bus carries one frame at a time for its
worst-case bit time (``bus_time_s(data_len, fd)``, e.g. robot_bus.bustime),
as real CAN arbitration does.  So the deadlines, late frames and misses of a
real-time run follow from the costs and bit rates alone, not from how busy
the machine running the test is.  Frames are routed by the nodes'
``subscriptions()`` (what socketcan's kernel filters would pass).

Faults are injected the same way, deterministically: ``kill`` (the process
dies), ``stall`` (SIGSTOP for a while: frames queue, nothing is handled),
``tamper`` (every frame a node sends passes through it: drop, delay,
duplicate, alter), ``inject`` (a frame from a sender that is none of the
nodes).  ``observe`` is called after every event, for measurements.
"""
from __future__ import annotations

import heapq
import itertools
from typing import Callable, Iterable, Sequence

from .node import Node, Outgoing

# tamper(sender name, frame, time sent) -> [(frame, extra delay ns), ...]: [] drops it
Tamper = Callable[[str, Outgoing, int], Iterable[tuple[Outgoing, int]]]
FOREIGN = "foreign sender"
DSP_COST_NS = 20_000          # simulated CPU per frame or timer: a joint DSP that keeps up


class SimulatedBus:
    def __init__(self, nodes: Sequence[Node], *, cost_ns: Callable[[str], int] = lambda n: DSP_COST_NS,
                 bus_time_s: Callable[[int, bool], float] | None = None, start_ns: int = 0,
                 tamper: Tamper | None = None,
                 observe: Callable[["SimulatedBus"], None] | None = None,
                 tap: Callable[[str, Outgoing, int], None] | None = None):
        self.nodes = list(nodes)
        self.tamper = tamper
        self.tap = tap            # (sender, frame, arrival ns) of every frame on a bus
        self.observe = observe
        self.killed: dict[str, int] = {}         # name -> time it died
        self._stalls: dict[str, list[tuple[int, int]]] = {}
        self.cost_ns = cost_ns
        self.bus_time_s = bus_time_s
        self.now_ns = start_ns
        self._events: list = []
        self._seq = itertools.count()
        self._busy_until = {n.name: start_ns for n in self.nodes}
        self._bus_free: dict[tuple, int] = {}
        self.timer_calls = {n.name: 0 for n in self.nodes}
        self.frames_on_bus = {"robot": 0, "plant": 0}
        self._subs = {n.name: {role: (None if ids is None else set(ids))
                               for role, ids in n.subscriptions().items()} for n in self.nodes}

    # --- faults --------------------------------------------------------------------
    def kill(self, name: str, at_ns: int) -> None:
        """The node's process dies at ``at_ns``: it handles and sends nothing more."""
        self.killed[name] = at_ns

    def stall(self, name: str, from_ns: int, duration_ns: int) -> None:
        """The node is stopped (SIGSTOP) for ``duration_ns``: its frames queue up."""
        self._stalls.setdefault(name, []).append((from_ns, from_ns + duration_ns))

    def inject(self, at_ns: int, role: str, arbitration_id: int, data: bytes,
               fd: bool = True) -> None:
        """A frame from a sender that is none of the nodes, put on the bus at ``at_ns``."""
        heapq.heappush(self._events, (at_ns, next(self._seq), FOREIGN, role, arbitration_id,
                                      bytes(data), fd))

    def _alive(self, name: str, t_ns: int) -> bool:
        died = self.killed.get(name)
        return died is None or t_ns < died

    def _free_at(self, name: str, t_ns: int) -> int:
        """When the node can next run, from ``t_ns``: after its work and any stall."""
        t = max(t_ns, self._busy_until[name])
        for start, end in self._stalls.get(name, ()):
            if start <= t < end:
                t = end
        return t

    # --- the bus ---------------------------------------------------------------------
    def _put_on_bus(self, sender_name: str, out: Outgoing, at_ns: int) -> None:
        # the robot bus is one shared medium; the plant "bus" stands for each joint's
        # own wiring: one link per axis, in parallel
        link = (out.role, out.arbitration_id & 0x7F if out.role == "plant" else 0)
        start = max(at_ns, self._bus_free.get(link, at_ns))
        duration = int(self.bus_time_s(len(out.data), out.fd) * 1e9) if self.bus_time_s else 0
        arrive = start + duration
        self._bus_free[link] = arrive
        self.frames_on_bus[out.role] += 1
        if self.tap is not None:
            self.tap(sender_name, out, arrive)
        for node in self.nodes:
            if node.name == sender_name or node.done:
                continue
            subs = self._subs[node.name].get(out.role, ())
            if subs is None or out.arbitration_id in subs:
                heapq.heappush(self._events, (arrive, next(self._seq), node.name, out.role,
                                              out.arbitration_id, out.data))

    def _transmit(self, sender: Node, at_ns: int) -> None:
        for out in sender.outbox:
            if self.tamper is None:
                self._put_on_bus(sender.name, out, at_ns)
                continue
            for frame, delay_ns in self.tamper(sender.name, out, at_ns):
                if delay_ns:
                    heapq.heappush(self._events, (at_ns + delay_ns, next(self._seq), FOREIGN,
                                                  frame.role, frame.arbitration_id, frame.data,
                                                  frame.fd, sender.name))
                else:
                    self._put_on_bus(sender.name, frame, at_ns)
        sender.counters.frames_sent += len(sender.outbox)
        sender.outbox.clear()

    def run(self, max_sim_s: float = 60.0) -> dict[str, int]:
        """Until every node is done or ``max_sim_s`` of simulated time; name -> exit code."""
        by_name = {n.name: n for n in self.nodes}
        end_ns = self.now_ns + int(max_sim_s * 1e9)
        for node in self.nodes:
            node.start(self.now_ns)
            self._transmit(node, self.now_ns)
        while any(not n.done and n.name not in self.killed for n in self.nodes) \
                and self.now_ns < end_ns:
            t_frame = self._events[0][0] if self._events else None
            # a busy or stalled node's timer fires when it is free again
            timer = min(((self._free_at(n.name, d), n) for n in self.nodes
                         if not n.done and self._alive(n.name, self.now_ns)
                         for d in [n.deadline_ns(self.now_ns)] if d is not None),
                        key=lambda x: x[0], default=(None, None))
            if t_frame is None and timer[0] is None:
                break
            if t_frame is not None and (timer[0] is None or t_frame <= timer[0]):
                t, _, name, role, cob, data, *rest = heapq.heappop(self._events)
                if name == FOREIGN:        # a foreign or delayed frame reaches the bus now
                    fd = rest[0] if rest else True
                    self._put_on_bus(rest[1] if len(rest) > 1 else FOREIGN,
                                     Outgoing(role, cob, data, fd), t)
                    continue
                node = by_name[name]
                if node.done or not self._alive(name, t):
                    continue
                free = self._free_at(name, t)
                if free > t:      # still busy or stalled: the frame waits in its queue
                    heapq.heappush(self._events, (free, next(self._seq), name, role, cob, data))
                    continue
                self.now_ns = t
                node.counters.frames_received += 1
                node.handle_frame(role, cob, data, t)
            else:
                t, node = timer
                if not self._alive(node.name, t):
                    self.now_ns = max(self.now_ns, min(t, self.killed[node.name]))
                    continue
                self.now_ns = t
                self.timer_calls[node.name] += 1
                node.handle_timer(t)
            done_at = self.now_ns + self.cost_ns(node.name)
            self._busy_until[node.name] = done_at
            if self._alive(node.name, done_at):
                self._transmit(node, done_at)
            else:
                node.outbox.clear()
            if self.observe is not None:
                self.observe(self)
        return {n.name: n.exit_code for n in self.nodes}
