"""The live nodes a check plays into: in this process over python-can ``virtual``
(deterministic), or on a bus (launched processes, or yours)."""
from __future__ import annotations

import os
import select
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import can

from robot_bus.capture import CapturedFrame
from robot_bus.transport import BusConfig, bus_config, open_bus
from robot_emu.wiring import Built, RunConfig, build_node, open_node_buses

class InProcessLive:
    """Live nodes in this thread over python-can virtual buses (deterministic)."""

    where = "in this process over python-can virtual buses"

    def __init__(self, config: RunConfig, names: Sequence[str]):
        from robot_bus.node import InProcessRunner
        tag = f"regression-{os.getpid()}-{time.monotonic_ns()}"
        self.bus = bus_config("virtual", f"{tag}-robot", f"{tag}-plant")
        config = replace(config, bus=self.bus)
        built = Built(config)
        self.nodes = [build_node(n, built) for n in names]
        self.buses = {n.name: open_node_buses(n, self.bus) for n in self.nodes}
        self.tap = {role: open_bus(self.bus.endpoint(role), fd=self.bus.fd) for role in ("robot", "plant")}
        self._runner = InProcessRunner(self.nodes, self.buses)
        self._runner.start()

    def send(self, role: str, frame: CapturedFrame) -> None:
        self.tap[role].send(frame.to_message())

    def _pump(self) -> bool:
        """Every live node takes its frames and timers once; True if anything moved."""
        progressed = False
        for node in self.nodes:
            if not node.done:
                progressed |= self._runner.pump(node)
        return progressed

    def receive(self, timeout_s: float) -> list[tuple[str, can.Message]]:
        """Run the nodes until they are idle (or ``timeout_s``); what they answered."""
        t_end = time.monotonic() + timeout_s
        out: list[tuple[str, can.Message]] = []
        while True:
            progressed = self._pump()
            for role, bus in self.tap.items():
                while (msg := bus.recv(0.0)) is not None:
                    out.append((role, msg))
            if progressed:
                continue         # a frame makes the next node speak: always run until idle
            if out or time.monotonic() >= t_end:
                return out
            time.sleep(0.0005)   # idle: only a timer can make a node speak now

    def finish(self, nodes_end: bool = True) -> list[str]:
        for buses in self.buses.values():
            for b in set(buses.values()):
                b.shutdown()
        for b in self.tap.values():
            b.shutdown()
        return []


class BusLive:
    """Live nodes on a real bus: started as processes (Launcher) or already there (HIL)."""

    def __init__(self, config: RunConfig, names: Sequence[str], bus: BusConfig, launch: bool):
        self.bus = bus
        config = replace(config, bus=bus)
        self.tap = {"robot": open_bus(bus.robot, fd=bus.fd)}
        self.tap["plant"] = (self.tap["robot"] if bus.plant.same_bus(bus.robot)
                             else open_bus(bus.plant, fd=bus.fd))
        self.launcher = None
        self.where = f"on {bus.describe()}, " + ("started as processes" if launch else
                                                 "your nodes (--no-launch)")
        if launch:
            from robot_emu.launcher import Launcher
            self.run_dir = Path(tempfile.mkdtemp(prefix="robot-emu-check-"))
            self.launcher = Launcher(config, names, run_dir=self.run_dir)
            self.launcher.start()
        self._fds = {}
        for role, b in self.tap.items():
            self._fds.setdefault(b.fileno(), (role, b))

    def send(self, role: str, frame: CapturedFrame) -> None:
        self.tap[role].send(frame.to_message())

    def receive(self, timeout_s: float) -> list[tuple[str, can.Message]]:
        out: list[tuple[str, can.Message]] = []
        t_end = time.monotonic() + timeout_s
        while True:
            remaining = max(0.0, t_end - time.monotonic())
            try:
                ready, _, _ = select.select(list(self._fds), [], [], remaining if not out else 0.0)
            except InterruptedError:
                ready = []
            for fd in ready:
                role, b = self._fds[fd]
                while (msg := b.recv(0.0)) is not None:
                    out.append((role, msg))
            if out and not ready or time.monotonic() >= t_end:
                return out

    def finish(self, nodes_end: bool = True) -> list[str]:
        """Let the launched nodes end (after a replayed NMT STOP), then make sure they have."""
        notes = []
        try:
            if self.launcher is not None and nodes_end:
                result = self.launcher.wait(max_wall_s=10.0)
                if result.failures:
                    notes += [f"live node: {f}" for f in result.failures]
                    notes.append(f"the live nodes' logs: {self.run_dir}")
                else:
                    shutil.rmtree(self.run_dir, ignore_errors=True)
        finally:
            if self.launcher is not None:
                self.launcher.terminate()
            for b in {id(b): b for b in self.tap.values()}.values():
                b.shutdown()
        return notes
