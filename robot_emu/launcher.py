"""The launcher: nine node processes on one bus, watched until they finish.

Each node runs as ``python -m robot_emu node NAME --run-config FILE`` and
writes JSON lines on stdout (``progress`` from the robot controller, one
``report`` from everybody at exit); stderr goes to a log file per node.
Children get PR_SET_PDEATHSIG, so they die with the launcher even if it is
SIGKILLed; on Ctrl-C or SIGTERM they are asked to stop (SIGTERM: safe state,
report), and what is left after ``grace_s`` is killed.  No orphans.

``preflight`` checks the buses before any node starts: another run on the same
udp port or SocketCAN interface, a port held by a foreign socket, or an
interface that is missing, down or not CAN FD is refused with one message
instead of nine nodes failing later for reasons that point elsewhere.
"""
from __future__ import annotations

import errno
import json
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from robot_bus import protocol as p
from robot_bus.frames import node_name, sender_node_id
from robot_bus.realtime import die_with_parent
from robot_bus.transport import (SYSFS_NET, BusConfig, BusEndpoint, TransportError, listen,
                                 socketcan_interface_problem, socketcan_kernel_problem)
from robot_emu.config import ConfigError
from robot_emu.wiring import NODE_NAMES, RunConfig

PREFLIGHT_LISTEN_S = 0.3     # every node sends a heartbeat each 100 ms


def _die_with_parent() -> None:
    die_with_parent(signal.SIGTERM)


def file_tail(path: Path, lines: int) -> str:
    """The last ``lines`` lines of a log file ("" if it cannot be read)."""
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join(text[-lines:])


def json_messages(lines) -> list[dict]:
    """The JSON objects among a child's stdout lines (anything else is skipped)."""
    out = []
    for line in lines:
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if isinstance(msg, dict):
            out.append(msg)
    return out


def frame_kind(cob_id: int) -> str | None:
    """The protocol's name of a COB-ID's frame (SYNC, STATUS, ...), None if it has none."""
    try:
        return p.classify(cob_id).name
    except p.RobotBusError:
        return None


def sender_of(cob_id: int) -> str | None:
    """The node that sends this COB-ID in the emulator (None: not a frame of the protocol)."""
    node_id = sender_node_id(cob_id) if type(cob_id) is int else None
    return None if node_id is None else node_name(node_id)


def node_list(names) -> str:
    """'robot-controller, plant, joint-1..7': the nodes in NODE_NAMES order, joint runs joined."""
    names = list(dict.fromkeys(names))
    order = {n: i for i, n in enumerate(NODE_NAMES)}
    names.sort(key=lambda n: order.get(n, len(order)))
    out, run = [], []

    def close_run():
        if len(run) > 2:
            out.append(f"joint-{run[0]}..{run[-1]}")
        else:
            out.extend(f"joint-{a}" for a in run)
        run.clear()
    for n in names:
        if n.startswith("joint-") and n[6:].isdigit():
            a = int(n[6:])
            if run and a != run[-1] + 1:
                close_run()
            run.append(a)
        else:
            close_run()
            out.append(n)
    close_run()
    return ", ".join(out)


def describe_heard(counts: Counter) -> str:
    """'42 frames: SYNC of robot-controller (10), HEARTBEAT of plant, joint-1..7 (8), ...'."""
    kinds: dict[str, list] = {}
    for cob_id, n in counts.items():
        kind, sender = frame_kind(cob_id), sender_of(cob_id)
        if kind is None:
            kind, sender = f"COB-ID 0x{cob_id:03x} (not of this protocol)", None
        entry = kinds.setdefault(kind, [0, []])
        entry[0] += n
        if sender is not None:
            entry[1].append(sender)
    parts = [f"{kind}{' of ' + node_list(senders) if senders else ''} ({n})"
             for kind, (n, senders) in sorted(kinds.items(), key=lambda kv: -kv[1][0])]
    total = sum(counts.values())
    return f"{total} frame{'s' if total != 1 else ''}: {', '.join(parts)}"


def _where(ep: BusEndpoint, roles: str, bus: BusConfig) -> str:
    if ep.interface == "udp_multicast":
        plus = (" = --port + 1" if roles == "plant bus" and bus.robot.interface == "udp_multicast"
                and ep.port == (bus.robot.port or 0) + 1 else "")
        return f"udp port {ep.port} ({roles}{plus}, group {ep.channel})"
    return f"{ep.channel} ({roles})"


def preflight(bus: BusConfig, names: Sequence[str] = NODE_NAMES, *,
              listen_s: float = PREFLIGHT_LISTEN_S, sysfs: str | Path = SYSFS_NET,
              socketcan_kernel=socketcan_kernel_problem) -> list[str]:
    """Check the buses of a launch before any node starts; returns notes to print.

    Raises ConfigError if a SocketCAN interface is missing, down or not CAN FD,
    if a bus cannot be opened (a udp port held by a foreign socket), or if
    frames are heard on it: another run is there.  When only some nodes are
    launched (--only / --without) the user's own nodes are expected on the
    bus, so what is heard becomes a note.
    """
    roles: dict[BusEndpoint, list[str]] = {}
    for role in ("robot", "plant"):
        roles.setdefault(bus.endpoint(role), []).append(role)
    if any(ep.interface not in ("socketcan", "udp_multicast") for ep in roles):
        return []            # virtual: in one process, nobody else can be on it
    where = {ep: _where(ep, " and ".join(r) + " bus", bus) for ep, r in roles.items()}
    if any(ep.interface == "socketcan" for ep in roles):
        problem = socketcan_kernel()
        if problem:
            raise ConfigError(problem)
        for ep in roles:
            if ep.interface == "socketcan":
                problem = socketcan_interface_problem(ep.channel, fd=bus.fd, sysfs=sysfs)
                if problem:
                    raise ConfigError(f"{' and '.join(roles[ep])} bus: {problem}")
    try:
        heard = listen(list(roles), listen_s, fd=bus.fd)
    except TransportError as exc:
        ep = exc.endpoint
        if ep is None or ep.interface != "udp_multicast":
            raise ConfigError(str(exc)) from exc
        why = exc.os_error if exc.os_error is not None else exc
        held = ""
        if exc.os_error is not None and exc.os_error.errno == errno.EADDRINUSE:
            held = (f"; another program holds the port without SO_REUSEADDR/SO_REUSEPORT "
                    f"(`ss -uanp 'sport = :{ep.port}'` names it)")
        raise ConfigError(f"{where[ep]} cannot be opened: {why}{held}; pick another --port") \
            from exc
    partial = set(names) != set(NODE_NAMES)
    notes = []
    for ep, counts in heard.items():
        if not counts:
            continue
        what = describe_heard(counts)
        if partial:
            notes.append(f"heard on {where[ep]} within {listen_s:g} s: {what} "
                         f"(your own nodes, expected beside a partial launch)")
            continue
        if ep.interface == "udp_multicast":
            todo = "another robot-emu run is using it; pick another --port"
            if roles[ep] == ["plant"]:
                todo += " (the plant bus is on --port + 1)"
        else:
            todo = ("another robot-emu run or another program is sending on it; stop it, or "
                    "choose other interfaces with --channel / --plant-channel")
        raise ConfigError(f"{where[ep]} is in use: within {listen_s:g} s it carried {what}; {todo}")
    if partial and not notes:
        notes.append(f"nothing heard on the buses within {listen_s:g} s: your own nodes are not "
                     f"sending yet")
    return notes


def external_nodes(bus: BusConfig, names: Sequence[str], startup_timeout_s: float) -> list[str]:
    """For each node a partial launch does not start: what it must send, where, and how
    long the robot controller waits (from the frame table)."""
    from robot_bus.frames import FRAMES, NODE_NAME_BY_ID, bus_of, cob_ids_sent_by
    id_of = {n: i for i, n in NODE_NAME_BY_ID.items()}
    lines = []
    for name in NODE_NAMES:
        if name in names:
            continue
        by_bus: dict[str, list[str]] = {}
        for cob in sorted(cob_ids_sent_by(id_of[name], p.JOINT_NODE_IDS)):
            by_bus.setdefault(bus_of(cob), []).append(f"{FRAMES[cob][0].kind} 0x{cob:03X}")
        where = "; ".join(f"on {_where(bus.endpoint(role), f'{role} bus', bus)}: "
                          f"{', '.join(frames)}" for role, frames in by_bus.items())
        wait = (f"the robot controller waits {startup_timeout_s:g} s for its boot-up heartbeat"
                if name != "robot-controller" and "robot-controller" in names else
                "the nodes started here wait for its NMT START and SYNC")
        lines.append(f"waiting for {name} (node 0x{id_of[name]:02X}, not started here): "
                     f"it sends {where}; {wait} (docs/protocol.md)")
    return lines


class StopSignals:
    """SIGINT (Ctrl-C) and SIGTERM for a launch; both ask for the same stop.

    Until ``defer()`` they raise KeyboardInterrupt (no node runs yet).  After it
    they only note the first signal: the launcher then stops every node and
    collects its report, and a second signal cannot cut that short.  The exit
    status is 128 + the signal number (130 for Ctrl-C, 143 for SIGTERM).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._deferred = False
        self._previous: dict = {}

    def __enter__(self) -> "StopSignals":
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def defer(self) -> None:
        self._deferred = True

    def _handle(self, signum, _frame) -> None:
        if self.signum is None:
            self.signum = signum
        if not self._deferred:
            raise KeyboardInterrupt

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else ""

    @property
    def exit_status(self) -> int:
        return 128 + self.signum if self.signum else 0


@dataclass
class NodeProcess:
    name: str
    popen: subprocess.Popen
    stderr_path: Path
    buffer: bytes = b""
    report: dict | None = None
    exit_code: int | None = None
    ended_at_s: float | None = None

    def stderr_tail(self, lines: int = 8) -> str:
        return file_tail(self.stderr_path, lines)


@dataclass
class LaunchResult:
    reports: dict[str, dict]
    exit_codes: dict[str, int | None]
    failures: list[str] = field(default_factory=list)
    interrupted: bool = False
    wall_s: float = 0.0
    run_dir: Path | None = None
    stop_signal: int | None = None      # the signal that interrupted the run, if one did

    @property
    def ok(self) -> bool:
        return not self.failures and not self.interrupted


def select_nodes(only: str | None, without: str | None) -> list[str]:
    """Node names from --only / --without (comma lists; 'joints' means joint-1..7)."""
    def parse(text: str) -> list[str]:
        names: list[str] = []
        for item in (t.strip() for t in text.split(",") if t.strip()):
            item = {"controller": "robot-controller", "rc": "robot-controller"}.get(item, item)
            if item == "joints":
                names += [n for n in NODE_NAMES if n.startswith("joint-")]
            elif item.isdigit():
                names.append(f"joint-{item}")
            elif item in NODE_NAMES:
                names.append(item)
            else:
                raise ConfigError(f"node {item!r} does not exist; nodes are "
                                  f"{', '.join(NODE_NAMES)} (or 'joints')")
        return names
    if only and without:
        raise ConfigError("--only and --without exclude each other")
    if only:
        chosen = set(parse(only))
        return [n for n in NODE_NAMES if n in chosen]
    if without:
        dropped = set(parse(without))
        return [n for n in NODE_NAMES if n not in dropped]
    return list(NODE_NAMES)


class Launcher:
    def __init__(self, config: RunConfig, names: Sequence[str] = NODE_NAMES, *,
                 run_dir: str | Path | None = None, python: str = sys.executable,
                 env: dict | None = None, grace_s: float = 3.0,
                 stop: StopSignals | None = None):
        self.config = config
        self.names = list(names)
        self.run_dir = Path(run_dir) if run_dir else Path(tempfile.mkdtemp(prefix="robot-emu-"))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.python = python
        self.env = env
        self.grace_s = grace_s
        self.stop = stop
        self.procs: dict[str, NodeProcess] = {}

    def start(self) -> None:
        from robot_emu.wiring import prepare
        if self.config.derived is None:
            self.config = prepare(self.config)
        config_path = self.run_dir / "run_config.json"
        config_path.write_text(self.config.to_json())
        # joints and plant first: the controller waits for their heartbeats anyway
        order = [n for n in self.names if n != "robot-controller"] + \
                [n for n in self.names if n == "robot-controller"]
        env = dict(os.environ if self.env is None else self.env)
        # nine processes on a few cores: BLAS thread pools only fight each other
        # (scipy's expm on 8x8 matrices took 400x longer with the default pool)
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        for name in order:
            if self.stop is not None and self.stop.requested:
                break        # wait() stops the ones already started
            err = self.run_dir / f"{name}.stderr.log"
            popen = subprocess.Popen(
                [self.python, "-m", "robot_emu", "node", name, "--run-config", str(config_path),
                 "--json"],
                stdout=subprocess.PIPE, stderr=err.open("wb"), stdin=subprocess.DEVNULL,
                preexec_fn=_die_with_parent, env=env)
            os.set_blocking(popen.stdout.fileno(), False)
            self.procs[name] = NodeProcess(name, popen, err)

    def _read(self, proc: NodeProcess, on_line: Callable[[str, dict], None] | None) -> None:
        try:
            chunk = proc.popen.stdout.read()
        except (BlockingIOError, ValueError):
            return
        if not chunk:
            return
        proc.buffer += chunk
        *lines, proc.buffer = proc.buffer.split(b"\n")
        for msg in json_messages(lines):
            if msg.get("type") == "report":
                proc.report = msg
            if on_line is not None:
                on_line(proc.name, msg)

    def wait(self, on_line: Callable[[str, dict], None] | None = None,
             max_wall_s: float | None = None) -> LaunchResult:
        """Until every node exited; a node that dies early makes the others stop.

        A stop (``self.stop``, or Ctrl-C raising KeyboardInterrupt here) sends
        SIGTERM to every node and keeps reading their reports; what still runs
        after ``grace_s`` is killed.
        """
        t0 = time.monotonic()
        sel = selectors.DefaultSelector()
        for proc in self.procs.values():
            sel.register(proc.popen.stdout, selectors.EVENT_READ, proc)
        failures: list[str] = []
        interrupted = False
        stop_at: float | None = None     # the stragglers get SIGTERM
        kill_at: float | None = None     # what still runs gets SIGKILL
        try:
            while any(p.exit_code is None for p in self.procs.values()):
                try:
                    for key, _ in sel.select(timeout=0.05):
                        self._read(key.data, on_line)
                    now = time.monotonic()
                    for proc in self.procs.values():
                        if proc.exit_code is None and proc.popen.poll() is not None:
                            self._read(proc, on_line)
                            proc.exit_code = proc.popen.returncode
                            proc.ended_at_s = now - t0
                            if proc.exit_code != 0 or proc.report is None:
                                failures.append(self._describe_death(proc))
                            if stop_at is None:
                                # first one out (normally the controller after NMT STOP):
                                # the rest must follow within the timeout + grace
                                stop_at = now + self.config.timeout_s * 4 + self.grace_s
                    if self.stop is not None and self.stop.requested and not interrupted:
                        interrupted = True
                        kill_at = self._ask_to_stop(now, kill_at)
                    if stop_at is not None and now > stop_at:
                        kill_at = self._ask_to_stop(now, kill_at)
                    if max_wall_s is not None and now - t0 > max_wall_s:
                        failures.append(f"run did not finish within {max_wall_s} s")
                        kill_at = self._ask_to_stop(now, kill_at)
                        max_wall_s = None
                    if kill_at is not None and now > kill_at:
                        self._kill_live()
                except KeyboardInterrupt:
                    interrupted = True
                    kill_at = self._ask_to_stop(time.monotonic(), kill_at)
        finally:
            for proc in self.procs.values():
                self._read(proc, on_line)
            sel.close()
        reports = {n: p.report for n, p in self.procs.items() if p.report is not None}
        for name, rep in reports.items():
            if rep.get("failure") and rep.get("exit_code", 0) != 0:
                failures.append(f"{name}: {rep['failure']}")
        return LaunchResult(reports, {n: p.exit_code for n, p in self.procs.items()},
                            list(dict.fromkeys(failures)), interrupted,
                            time.monotonic() - t0, self.run_dir,
                            self.stop.signum if self.stop is not None else None)

    def _live(self) -> list[NodeProcess]:
        return [p for p in self.procs.values() if p.exit_code is None and p.popen.poll() is None]

    def _ask_to_stop(self, now: float, kill_at: float | None) -> float:
        """SIGTERM to every live node (safe state, report); returns when to SIGKILL them."""
        if kill_at is None:
            for proc in self._live():
                try:
                    proc.popen.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        return kill_at if kill_at is not None else now + self.grace_s

    def _kill_live(self) -> None:
        for proc in self._live():
            proc.popen.kill()

    def _describe_death(self, proc: NodeProcess) -> str:
        code = proc.exit_code
        how = (f"was killed by {signal.Signals(-code).name}" if code is not None and code < 0
               else f"exited with status {code}")
        if proc.report is not None and proc.report.get("failure"):
            return f"{proc.name} {how}: {proc.report['failure']}"
        tail = proc.stderr_tail()
        return f"{proc.name} {how}" + (f"; its stderr ends with:\n{tail}" if tail else "")

    def terminate(self) -> None:
        """SIGTERM everybody still running, SIGKILL after grace_s."""
        live = [p for p in self.procs.values() if p.popen.poll() is None]
        for proc in live:
            try:
                proc.popen.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + self.grace_s
        for proc in live:
            try:
                proc.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.popen.kill()
                proc.popen.wait()
            if proc.exit_code is None:
                self._read(proc, None)
                proc.exit_code = proc.popen.returncode

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Fault injection for tests: kill one node."""
        self.procs[name].popen.send_signal(sig)


class RecorderProcess:
    """`robot-emu record` beside the nodes (`launch --record`): its own process, so
    recording never runs in a node's loop.  Started and subscribed before any node
    sends; stopped with SIGINT after the last node, so its file is complete."""

    def __init__(self, config: RunConfig, out: str | Path, run_dir: str | Path, *,
                 python: str = sys.executable, extra_args: Sequence[str] = (),
                 ready_timeout_s: float | None = None, attach_dir: str | Path | None = None,
                 stop: StopSignals | None = None):
        self.out = Path(out)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        config_path = self.run_dir / "run_config.json"
        config_path.write_text(config.to_json())
        ready = self.run_dir / "recorder.ready"
        ready.unlink(missing_ok=True)
        self.stderr_path = self.run_dir / "recorder.stderr.log"
        # the nodes' fault records go into the capture at its end
        attach = ["--attach-dir", str(attach_dir)] if attach_dir is not None else []
        self.popen = subprocess.Popen(
            [python, "-m", "robot_emu", "record", str(self.out), "--run-config", str(config_path),
             "--ready-file", str(ready), "--json", "--quiet", "--force", *attach, *extra_args],
            stdout=subprocess.PIPE, stderr=self.stderr_path.open("wb"), stdin=subprocess.DEVNULL,
            preexec_fn=_die_with_parent)
        # a slow target (the QEMU guest) takes tens of seconds to import Python packages
        ready_timeout_s = ready_timeout_s or max(120.0, config.startup_timeout_s)
        deadline = time.monotonic() + ready_timeout_s
        try:
            while not ready.exists():
                if stop is not None and stop.requested:
                    raise RuntimeError(f"{stop.name} while the recorder started")
                if self.popen.poll() is not None:
                    raise RuntimeError(f"the recorder exited with status {self.popen.returncode} "
                                       f"before it was ready: {self._stderr_tail()}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the recorder was not ready within {ready_timeout_s} s")
                time.sleep(0.02)
        except BaseException:       # not ready, or Ctrl-C / SIGTERM while waiting
            if self.popen.poll() is None:
                self.popen.kill()
            self.popen.wait()
            raise
        self.report: dict | None = None

    def _stderr_tail(self, lines: int = 6) -> str:
        return file_tail(self.stderr_path, lines)

    def stop(self, timeout_s: float = 60.0) -> str:
        """SIGINT, wait, and the recorder's summary line (or what went wrong)."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
        try:
            out, _ = self.popen.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            out, _ = self.popen.communicate()
            return f"the recorder did not stop within {timeout_s} s and was killed"
        for msg in json_messages(out.decode(errors="replace").splitlines()):
            if msg.get("type") == "report":
                self.report = msg
        tail = self._stderr_tail(3)
        if self.popen.returncode not in (0, 1) or self.report is None:
            return f"the recorder exited with status {self.popen.returncode}: {tail}"
        return tail.splitlines()[-1] if tail else "recorded"
