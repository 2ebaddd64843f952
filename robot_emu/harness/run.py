"""Run a test scenario on the nine nodes in this process and judge it.

Lockstep runs hand frames straight from node to node (``run_in_process``),
bit for bit the single-process loop; real-time runs and every run with
faults use the simulated CAN FD buses (``robot_bus.simulation``): every node
its own processor, every frame its worst-case bit time, so a fault's
reaction is the same on every machine.  Faults are injected there, in the
bus layer, never in the nodes.
"""
from __future__ import annotations

import os
import random
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from robot_bus import protocol as p
from robot_bus.frames import NODE_NAMES, cycle16_of, node_name
from robot_bus.node import Outgoing
from robot_bus.simulation import SimulatedBus
from robot_emu.closed_loop import summarize
from robot_emu.errors import ConfigError
from robot_bus.transport import BusConfig, bus_config
from robot_emu.config import Scenario
from robot_emu.wiring import (Built, RunConfig, build_simulation, prepare, run_in_process,
                              trace_from_nodes)

from .criteria import NEEDS_REFERENCE, Measurement, Outcome, evaluate
from .spec import Fault, TestSpec

# the launch command's node timeouts: 20 ms in real time, 1 s in lockstep
DEFAULT_TIMEOUT_S = {"realtime": 0.02, "lockstep": 1.0}
DUPLICATE_AFTER_NS = 50_000      # a duplicated frame's second copy, 50 us later


@dataclass
class RunResult:
    spec: TestSpec
    config: RunConfig
    measurements: list[Measurement]
    outcome: Outcome | None
    wall_s: float
    error: str | None = None          # the run could not be made (bad gains, ...)
    artifacts: dict = field(default_factory=dict)   # kind -> path (json, png, mcap)

    @property
    def passed(self) -> bool:
        return self.error is None and all(m.passed for m in self.measurements)

    @property
    def failures(self) -> list[Measurement]:
        return [m for m in self.measurements if not m.passed]


def run_config(spec: TestSpec) -> RunConfig:
    timeout_s = spec.timeout_s if spec.timeout_s is not None else DEFAULT_TIMEOUT_S[spec.pacing]
    config = RunConfig(scenario=spec.scenario, pacing=spec.pacing, gains=spec.gains,
                       timeout_s=timeout_s, progress_interval_s=3600.0)
    if spec.startup_timeout_s is not None:
        config = replace(config, startup_timeout_s=spec.startup_timeout_s)
    if spec.bus is None:
        return config
    b = spec.bus
    port = b.get("port")
    if b["interface"] == "udp_multicast" and port is None:
        port = random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000, 2)
    return replace(config, bus=bus_config(b["interface"], b.get("channel"), b.get("plant_channel"),
                                          robot_port=port))


_DERIVED: dict[str, object] = {}     # what prepare() computes, by what it depends on


def prepared(config: RunConfig) -> RunConfig:
    """``config`` with what ``prepare`` computes once (the joints' validated configuration,
    the plant's sub-steps), shared by every scenario with the same model, gains, kernel and
    pacing: the gains are validated once, not once a run."""
    s = config.scenario
    neutral = replace(config, scenario=Scenario(initial_q2_rad=(0.0,) * p.N_AXES, moves=(),
                                                variant=s.variant,
                                                friction_compensation=s.friction_compensation))
    key = neutral.to_json()
    if key not in _DERIVED:
        _DERIVED[key] = prepare(neutral).derived
    return replace(config, derived=_DERIVED[key])


def cache_snapshot() -> tuple:
    """What this process computed once (validated configurations, model extrema), for a
    worker process to start from (``seed_caches``)."""
    from robot_model import model
    return dict(_DERIVED), dict(model._EXTREMA_BY_TEXTS)


def seed_caches(snapshot: tuple) -> None:
    from robot_model import model
    derived, extrema = snapshot
    _DERIVED.update(derived)
    for key, values in extrema.items():
        model._EXTREMA_BY_TEXTS.setdefault(key, {}).update(values)


PREPARED_VERSION = 1


def write_prepared(path: str | Path) -> None:
    """``cache_snapshot`` into a file (pickle, with the package version it is for)."""
    import pickle
    from importlib.metadata import version
    try:
        Path(path).write_bytes(pickle.dumps({"format": PREPARED_VERSION,
                                             "robot-emu": version("robot-emu"),
                                             "caches": cache_snapshot()}))
    except OSError as exc:
        raise ConfigError(f"--write-prepared {path}: cannot write it ({exc.strerror})") from None


def load_prepared(path: str | Path) -> None:
    """``seed_caches`` from a file ``write_prepared`` wrote; ConfigError for another
    version's file or one that is not such a file."""
    import pickle
    from importlib.metadata import version
    try:
        doc = pickle.loads(Path(path).read_bytes())
    except OSError as exc:
        raise ConfigError(f"--prepared {path}: cannot read it ({exc.strerror})") from None
    except Exception:          # noqa: BLE001 - anything unpickling can raise
        raise ConfigError(f"--prepared {path}: not a file `robot-emu test --write-prepared` "
                          f"wrote") from None
    if not isinstance(doc, dict) or doc.get("format") != PREPARED_VERSION:
        raise ConfigError(f"--prepared {path}: not a file `robot-emu test --write-prepared` "
                          f"wrote")
    if doc.get("robot-emu") != version("robot-emu"):
        raise ConfigError(f"--prepared {path}: written by robot-emu {doc.get('robot-emu')}, "
                          f"this is {version('robot-emu')}; write it again with this one")
    seed_caches(doc["caches"])


def check_spec(spec: TestSpec) -> None:
    """What a run would refuse (set-points too fast for the drives, gains the stability
    conditions refuse), as a ConfigError naming the file, before anything runs."""
    try:
        Built(prepared(run_config(spec))).trajectory
    except ConfigError as exc:
        raise ConfigError(f"{spec.path or spec.name}: {exc}") from exc


# --- faults in the bus layer ----------------------------------------------------------------

def _cycles(fault: Fault) -> tuple[int, int | None]:
    """The fault's first cycle and how many it lasts (None: to the end)."""
    first = int(round(fault.at_s / p.CYCLE_PERIOD_S))
    if fault.duration_s is None:
        return first, None
    return first, max(1, int(round(fault.duration_s / p.CYCLE_PERIOD_S)))


class FaultTimeline:
    """The faults of a scenario on the simulated buses.  A fault at cycle k begins when
    the robot controller starts cycle k: a kill or stall then, and a frame fault acts on
    the frames of cycles k .. k + n - 1 (by the cycle number they carry; frames without
    one while the controller is in those cycles).  ``tamper`` passes every frame a node
    sends through the faults; ``observe`` starts kills and stalls and follows each
    joint's state until the run's end."""

    def __init__(self, faults: Sequence[Fault], nodes: dict):
        self.faults = list(faults)
        self.nodes = nodes
        self.controller = nodes[node_name(p.CONTROLLER_NODE_ID)]
        self.started: set[int] = set()          # kills and stalls begun
        self.states: dict[str, str] = {}        # joint -> its last state before NMT STOPPED

    def observe(self, sim: SimulatedBus) -> None:
        cycle = self.controller.cycle
        for i, fault in enumerate(self.faults):
            if fault.kind not in ("kill", "stall") or i in self.started \
                    or cycle < _cycles(fault)[0]:
                continue
            self.started.add(i)
            if fault.kind == "kill":
                sim.kill(fault.target, sim.now_ns)
            else:
                sim.stall(fault.target, sim.now_ns, int(round(fault.duration_s * 1e9)))
        for name, node in self.nodes.items():
            state = getattr(node, "state", None)
            if state is not None and state != p.JointState.STOPPED:
                self.states[name] = state.name

    def _hits(self, fault: Fault, out: Outgoing) -> bool:
        first, n = _cycles(fault)
        now = self.controller.cycle
        if now < first or (n is not None and now > first + n):
            return False
        if fault.kind == "silence":             # while the controller is in those cycles
            return out.role == fault.target and (n is None or now < first + n)
        if out.arbitration_id not in fault.target:
            return False
        c16 = cycle16_of(out.arbitration_id, out.data)
        if c16 is None:
            return n is None or now < first + n
        delta = p.cycle_delta(c16, first)      # the frame's cycle, from the fault's first
        return delta >= 0 and (n is None or delta < n)

    def tamper(self, sender: str, out: Outgoing, t_ns: int) -> list[tuple[Outgoing, int]]:
        frames = [(out, 0)]
        for fault in self.faults:
            if fault.kind in ("kill", "stall"):
                continue
            frames = [f for frame, delay in frames
                      for f in (_apply(fault, frame, delay) if self._hits(fault, frame)
                                else [(frame, delay)])]
        return frames


def _apply(fault: Fault, out: Outgoing, delay_ns: int) -> list[tuple[Outgoing, int]]:
    if fault.kind in ("silence", "drop"):
        return []
    if fault.kind == "delay":
        return [(out, delay_ns + int(round(fault.by_ms * 1e6)))]
    if fault.kind == "duplicate":
        return [(out, delay_ns), (out, delay_ns + DUPLICATE_AFTER_NS)]
    data = bytearray(out.data)                       # corrupt
    if fault.byte < len(data):
        data[fault.byte] ^= fault.xor
    return [(Outgoing(out.role, out.arbitration_id, bytes(data), out.fd), delay_ns)]


# --- one run ----------------------------------------------------------------------------------

def simulate(config: RunConfig, faults: Sequence[Fault] = (),
             tap: Callable[[str, Outgoing, int], None] | None = None) -> tuple[dict, dict]:
    """The nine nodes on the simulated buses, with ``faults``: (name -> node, joint ->
    its last state before the run's end)."""
    _built, nodes, sim = build_simulation(config, tap=tap)
    timeline = FaultTimeline(faults, nodes)
    sim.observe = timeline.observe
    sim.tamper = timeline.tamper if faults else None
    # after a lost master nobody ends the run: long enough for every timeout to act
    sim.run(max_sim_s=config.scenario.duration_s + max(0.5, 20 * config.timeout_s))
    return nodes, timeline.states


def link_positions(plant_trace) -> tuple[np.ndarray, np.ndarray]:
    """(cycles, q2 rad) of a plant's record (its node's trace, or the .npz it saved)."""
    return np.asarray(plant_trace["cycle"]), np.asarray(plant_trace["q2_rad"])


def deviation_rad(run: tuple, reference: tuple) -> np.ndarray:
    """Per axis, the largest |q2 - q2 of the reference run| over the cycles both have
    (each a ``link_positions``)."""
    (c_ref, q_ref), (c_run, q_run) = reference, run
    common, i_ref, i_run = np.intersect1d(c_ref, c_run, return_indices=True)
    if common.size == 0:
        return np.full(p.N_AXES, np.inf)
    return np.max(np.abs(q_run[i_run] - q_ref[i_ref]), axis=0)


_REFERENCES: dict[str, dict] = {}      # run configuration -> nodes of its run without faults
_MAX_REFERENCES = 8


def _reference(config: RunConfig) -> dict:
    """The nodes of ``config``'s run without faults (runs are deterministic: scenarios that
    differ only in their faults share one)."""
    key = config.to_json()
    if key not in _REFERENCES:
        while len(_REFERENCES) >= _MAX_REFERENCES:
            del _REFERENCES[next(iter(_REFERENCES))]
        _REFERENCES[key] = (run_in_process(config)[1] if config.pacing == "lockstep"
                            else simulate(config)[0])
    return _REFERENCES[key]


def outcome_of(config: RunConfig, nodes: dict, states: dict | None = None,
               reference: dict | None = None) -> Outcome:
    trace = trace_from_nodes(nodes, config.period_s)
    summary = summarize(trace, Built(config).trajectory)
    if states is None:
        # lockstep: the joints run every cycle to the end, then NMT STOP stops them
        states = {name: p.JointState(node.trace["state"][-1]).name
                  if len(node.trace["state"]) else node.state.name
                  for name, node in nodes.items() if hasattr(node, "state")}
    reports = {n: node.report() for n, node in nodes.items()}
    link = link_positions(nodes["plant"].trace)
    return Outcome(trace, summary, reports, states, emcys_of(reports), config.n_cycles, link,
                   None if reference is None else
                   deviation_rad(link, link_positions(reference["plant"].trace)))


def emcys_of(reports: dict) -> list[tuple[str, str, int]]:
    """(node, EmcyCode name, detail) of every EMCY in the nodes' reports ("0x8130/16")."""
    out = []
    for name, report in reports.items():
        for text in report.get("emcy_sent", []):
            code, detail = (int(x, 16 if i == 0 else 10) for i, x in enumerate(text.split("/")))
            try:
                out.append((name, p.EmcyCode(code).name, detail))
            except ValueError:
                out.append((name, f"0x{code:04X}", detail))
    return out


BUS_CAPTURE = "capture.mcap"     # a bus run's recording, in its run folder
# what an error_frames fault sends: a controller-problem error frame (linux/can/error.h:
# CAN_ERR_CRTL in the ID, data[1] CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING)
ERROR_FRAME_ID = 0x004
ERROR_FRAME_DATA = bytes([0x00, 0x0C, 0, 0, 0, 0, 0, 0])


class ErrorFrameInjector:
    """The error_frames faults of a SocketCAN run, sent by the harness onto their bus at
    their cycle: the cycle is the one of the robot controller's SYNCs seen on vcan0, so
    it holds whatever the pacing and however slow the host."""

    def __init__(self, bus: BusConfig, faults: Sequence[Fault]):
        import threading
        from robot_bus.transport import open_bus
        self.pending = sorted(faults, key=lambda f: f.at_s)
        self.sent: list[tuple[int, str, int]] = []          # (cycle, bus, frames)
        self.error: str | None = None
        self._stop = threading.Event()
        self._buses = {"robot": open_bus(bus.robot, filters=[p.SYNC_ID])}
        for f in self.pending:
            if f.target not in self._buses:
                self._buses[f.target] = open_bus(bus.endpoint(f.target), filters=[p.SYNC_ID])
        self._thread = threading.Thread(target=self._run, name="error frames", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import can
        robot = self._buses["robot"]
        try:
            while self.pending and not self._stop.is_set():
                msg = robot.recv(0.1)
                if msg is None or msg.is_error_frame or msg.arbitration_id != p.SYNC_ID:
                    continue
                k = p.decode_sync(bytes(msg.data))
                while self.pending and k >= round(self.pending[0].at_s / p.CYCLE_PERIOD_S):
                    f = self.pending.pop(0)
                    frame = can.Message(arbitration_id=ERROR_FRAME_ID, is_error_frame=True,
                                        is_extended_id=False, data=ERROR_FRAME_DATA)
                    for _ in range(f.count):
                        self._buses[f.target].send(frame)
                    self.sent.append((k, f.target, f.count))
        except (can.CanError, OSError, ValueError) as exc:
            self.error = f"error frames could not be sent: {exc}"

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        for bus in self._buses.values():
            bus.shutdown()


def run_on_bus(spec: TestSpec, config: RunConfig, run_dir: Path,
               record: bool = True) -> tuple[RunConfig, Outcome]:
    """The nodes as processes on the spec's bus (robot_emu.launcher), but for the external
    ones, which must be there (a board, your own node): what they saw and reported.
    With ``record``, a recorder process captures both buses into ``run_dir/capture.mcap``
    from before the first node starts (such a run cannot be made again afterwards)."""
    from robot_emu.launcher import Launcher, RecorderProcess, external_nodes
    from robot_emu.wiring import load_node_traces, merge_traces
    shutil.rmtree(run_dir / "nodes", ignore_errors=True)     # no record of an earlier run
    (run_dir / BUS_CAPTURE).unlink(missing_ok=True)
    # validated once (prepared: shared, or seeded by --prepared); the folders change nothing
    config = replace(prepared(config), trace_dir=str(run_dir / "nodes"),
                     fault_dir=str(run_dir / "faults"))
    names = [n for n in NODE_NAMES if n not in spec.external]
    recorder = None
    if record:
        try:
            recorder = RecorderProcess(config, run_dir / BUS_CAPTURE, run_dir / "logs",
                                       attach_dir=run_dir / "faults")
        except RuntimeError as exc:
            raise RuntimeError(f"cannot record the run's buses ({exc}); --no-capture runs it "
                               f"without") from None
    for line in external_nodes(config.bus, names, config.startup_timeout_s):
        print(f"{spec.name}: {line}", file=sys.stderr, flush=True)
    injector = ErrorFrameInjector(config.bus, spec.faults) if spec.faults else None
    launcher = Launcher(config, names, run_dir=run_dir / "logs")
    try:
        launcher.start()
        result = launcher.wait(max_wall_s=config.startup_timeout_s
                               + 50 * config.scenario.duration_s + 120.0)
    except BaseException:
        launcher.terminate()                 # none of its nodes outlives a failed start
        raise
    finally:
        if injector is not None:
            injector.stop()
        if recorder is not None:
            said = recorder.stop()
            if recorder.report is None:
                print(f"{spec.name}: {said}", file=sys.stderr, flush=True)
    if injector is not None:
        if injector.error is not None:
            raise RuntimeError(injector.error)
        if injector.pending:
            raise RuntimeError(f"{injector.pending[0].describe()} was never sent: the run "
                               f"ended before cycle {round(injector.pending[0].at_s / p.CYCLE_PERIOD_S)}")
        for k, role, count in injector.sent:
            print(f"{spec.name}: cycle {k}: {count} error frames sent on the {role} bus",
                  file=sys.stderr, flush=True)
    if not (run_dir / "nodes" / "robot-controller.npz").exists():
        why = "; ".join(result.failures) or ", ".join(
            f"{n} exit {c}" for n, c in result.exit_codes.items())
        raise RuntimeError(f"the robot controller left no trace ({why}); the node logs are in "
                           f"{run_dir / 'logs'}")
    controller, plant, joints = load_node_traces(run_dir / "nodes")
    trace = merge_traces(controller, plant, joints, config.period_s)
    states = {node_name(a): p.JointState(int(j["state"][-1])).name
              for a, j in joints.items() if len(j["state"])}
    seen = np.asarray(controller["status_state"])        # what the master saw of each joint
    for a in p.JOINT_NODE_IDS:
        if node_name(a) not in states and len(seen):
            try:
                states[node_name(a)] = p.JointState(int(seen[-1, a - 1])).name
            except ValueError:
                states[node_name(a)] = f"state {int(seen[-1, a - 1])}"
    reports = dict(result.reports)
    emcys = emcys_of(reports)
    for name, code in result.exit_codes.items():
        reports.setdefault(name, {"node": name, "exit_code": code,
                                  "failure": "no report (the process died)"})
    outcome = Outcome(trace, summarize(trace, Built(config).trajectory), reports, states, emcys,
                      config.n_cycles, link_positions(plant))
    return config, outcome


def run_spec(spec: TestSpec, run_dir: Path | None = None, capture: bool = True) -> RunResult:
    """Run one test scenario and evaluate every criterion (never raises for a bad run:
    what went wrong is the result's error).  A run on a real bus keeps its node logs
    and traces in ``run_dir`` (default: a temporary folder), and with ``capture`` the
    MCAP capture of both buses where it failed."""
    started = time.perf_counter()
    config = None
    try:
        config = run_config(spec)
        if spec.bus is not None:
            here = Path(run_dir) if run_dir is not None else \
                Path(tempfile.mkdtemp(prefix="robot-emu-test-"))
            config, outcome = run_on_bus(spec, config, here, record=capture)
            result = _judged(spec, config, outcome, started)
            if result.passed:
                (here / BUS_CAPTURE).unlink(missing_ok=True)
                if run_dir is None:
                    shutil.rmtree(here, ignore_errors=True)     # a failed run keeps its logs
            elif (here / BUS_CAPTURE).exists():
                result.artifacts["mcap"] = here / BUS_CAPTURE
            return result
        config = prepared(config)
        if spec.pacing == "lockstep" and not spec.faults:
            nodes, states = run_in_process(config)[1], None
        else:
            nodes, states = simulate(config, spec.faults)
        reference = None
        if any(c.name in NEEDS_REFERENCE for c in spec.criteria):
            reference = _reference(config)
        outcome = outcome_of(config, nodes, states, reference)
    except ConfigError as exc:
        return RunResult(spec, config, [], None, time.perf_counter() - started, str(exc))
    except Exception as exc:            # a run that could not be judged: said, not raised
        return RunResult(spec, config, [], None, time.perf_counter() - started,
                         f"the run could not be judged: {type(exc).__name__}: {exc}")
    return _judged(spec, config, outcome, started)


def _judged(spec: TestSpec, config: RunConfig, outcome: Outcome, started: float) -> RunResult:
    measurements = [m for c in spec.criteria for m in evaluate(c, outcome)]
    internal = [(n, r["internal_errors"]) for n, r in outcome.reports.items()
                if r.get("internal_errors")]
    for name, count in internal:         # always a failure: a node's own bug
        measurements.append(Measurement("no_internal_errors", name, count, "0", False, "",
                                        outcome.reports[name].get("internal_error") or ""))
    return RunResult(spec, config, measurements, outcome, time.perf_counter() - started)


def capture_run(result: RunResult, path: Path) -> Path | None:
    """The run again, both buses captured into an MCAP file (the runs are deterministic,
    so this is the run that was judged)."""
    from robot_bus.capture import CapturedFrame, capture_channel_name
    from robot_bus.capture.recorder import capture_attachments
    from robot_bus.capture.writer import CaptureWriter
    from robot_emu.capture_run import record_in_process, setup_attachments
    config = result.config
    if result.spec.bus is not None:
        # nodes of its own: the run cannot be made again; what was recorded while it ran
        return result.artifacts.get("mcap")
    if config.pacing == "lockstep" and not result.spec.faults:
        return record_in_process(config, path)[0]
    bus = config.bus
    channel = {role: capture_channel_name(bus.endpoint(role).interface,
                                          bus.endpoint(role).channel, role)
               for role in ("robot", "plant")}
    epoch_ns = time.time_ns()
    writer = CaptureWriter(path, attachments=capture_attachments(config.to_json())
                           + setup_attachments(config))
    try:
        def tap(_sender: str, out: Outgoing, arrive_ns: int) -> None:
            writer.write_frame(CapturedFrame(epoch_ns + arrive_ns, channel[out.role],
                                             out.arbitration_id, bytes(out.data), out.fd,
                                             bitrate_switch=out.fd))
        simulate(config, result.spec.faults, tap=tap)
    finally:
        writer.close()
    return Path(path)
