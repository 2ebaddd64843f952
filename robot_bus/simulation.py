"""Discrete-event simulation of a bus of nodes: real-time pacing, deterministically.

Each node is its own processor (as a joint DSP is): handling a frame or a
timer costs it ``cost_ns(node_name)`` of simulated CPU time, during which
further frames for it queue up.  Each bus carries one frame at a time for its
worst-case bit time (``bus_time_s(data_len, fd)``, e.g. robot_bus.bustime),
as real CAN arbitration does.  So the deadlines, late frames and misses of a
real-time run follow from the costs and bit rates alone, not from how busy
the machine running the test is.  Frames are routed by the nodes'
``subscriptions()`` (what socketcan's kernel filters would pass).
"""
from __future__ import annotations

import heapq
import itertools
from typing import Callable, Sequence

from .node import Node


class SimulatedBus:
    def __init__(self, nodes: Sequence[Node], *, cost_ns: Callable[[str], int] = lambda n: 20_000,
                 bus_time_s: Callable[[int, bool], float] | None = None, start_ns: int = 0):
        self.nodes = list(nodes)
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

    def _transmit(self, sender: Node, at_ns: int) -> None:
        for out in sender.outbox:
            # the robot bus is one shared medium; the plant "bus" stands for each joint's
            # own wiring (DESIGN.md section 4): one link per axis, in parallel
            link = (out.role, out.arbitration_id & 0x7F if out.role == "plant" else 0)
            start = max(at_ns, self._bus_free.get(link, at_ns))
            duration = int(self.bus_time_s(len(out.data), out.fd) * 1e9) if self.bus_time_s else 0
            arrive = start + duration
            self._bus_free[link] = arrive
            self.frames_on_bus[out.role] += 1
            for node in self.nodes:
                if node is sender or node.done:
                    continue
                subs = self._subs[node.name].get(out.role, ())
                if subs is None or out.arbitration_id in subs:
                    heapq.heappush(self._events, (arrive, next(self._seq), node.name, out.role,
                                                  out.arbitration_id, out.data))
        sender.counters.frames_sent += len(sender.outbox)
        sender.outbox.clear()

    def run(self, max_sim_s: float = 60.0) -> dict[str, int]:
        """Until every node is done or ``max_sim_s`` of simulated time; name -> exit code."""
        by_name = {n.name: n for n in self.nodes}
        end_ns = self.now_ns + int(max_sim_s * 1e9)
        for node in self.nodes:
            node.start(self.now_ns)
            self._transmit(node, self.now_ns)
        while any(not n.done for n in self.nodes) and self.now_ns < end_ns:
            t_frame = self._events[0][0] if self._events else None
            # a busy node's timer fires when it is free again
            timer = min(((max(d, self._busy_until[n.name]), n) for n in self.nodes if not n.done
                         for d in [n.next_deadline_ns()] if d is not None),
                        key=lambda x: x[0], default=(None, None))
            if t_frame is None and timer[0] is None:
                break
            if t_frame is not None and (timer[0] is None or t_frame <= timer[0]):
                t, _, name, role, cob, data = heapq.heappop(self._events)
                node = by_name[name]
                if node.done:
                    continue
                if self._busy_until[name] > t:      # still busy: the frame waits in its queue
                    heapq.heappush(self._events, (self._busy_until[name], next(self._seq), name,
                                                  role, cob, data))
                    continue
                self.now_ns = t
                node.counters.frames_received += 1
                node.on_frame(role, cob, data, t)
            else:
                t, node = timer
                t = max(t, self._busy_until[node.name])
                self.now_ns = t
                self.timer_calls[node.name] += 1
                node.on_timer(t)
            done_at = self.now_ns + self.cost_ns(node.name)
            self._busy_until[node.name] = done_at
            self._transmit(node, done_at)
        return {n.name: n.exit_code for n in self.nodes}
