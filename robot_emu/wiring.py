"""Wiring: from one run configuration to the nine nodes (the only place they meet).

``RunConfig`` is frozen, typed data with an exact JSON form, so the launcher can
hand the same configuration to nine processes.  ``build_node`` makes one node of it;
``run_in_process`` runs all nine in this process (frames handed from node to
node, or over python-can's ``virtual`` interface); ``merge_traces`` turns the
nodes' records into one ``Trace`` with the single-process loop's signals, so
the two can be compared.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from joint_dsp.kernel import FrictionCompensation
from joint_dsp.node import JointDspNode, JointNodeConfig
from plant import SENSOR_NOISE, FlexibleJointPlant, SensorModel
from plant.node import PlantNode, PlantNodeConfig
from robot_bus.frames import NODE_NAMES
from robot_bus import protocol as p
from robot_bus.node import subscribed_ids, write_fault_record
from robot_bus.protocol import RobotBusError
from robot_bus.transport import INTERFACES, BusConfig, bus_config, open_bus
from robot_controller import CentralTerms
from robot_controller.central import joint_plant_linear
from robot_controller.node import ControllerConfig, ControllerNode, JointSetup
from robot_emu.closed_loop import Trace
from robot_emu.config import (DERIVATIVE_FILTER_S, MAX_DURATION_S, PERIOD_S, ConfigError, Scenario,
                              check_feedforward_torque, default_scenario, load_gains,
                              load_model, parse_scenario, scenario_schedules)
from robot_model.drives import finite_number
from robot_model.errors import value_text


# field -> (lowest, highest, lowest allowed) in seconds; a day bounds every wait (sleep and
# select refuse timeouts beyond the platform's range)
_RUN_TIMES = {
    "period_s": (1e-4, 0.1, True),
    "timeout_s": (0.0, 86400.0, False),
    "startup_timeout_s": (0.0, 86400.0, False),
    "hold_after_fault_s": (0.0, 86400.0, True),
    "derivative_filter_s": (0.0, 1.0, True),
    "progress_interval_s": (0.0, 86400.0, False),
}
_RUN_PATHS = ("urdf", "drives", "gains", "trace_dir", "fault_dir")
# a run's nodes record every cycle: as many cycles as the longest run at 1 ms
MAX_RUN_CYCLES = int(round(MAX_DURATION_S / PERIOD_S))


def _json_type(value) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "true/false",
             type(None): "null", int: "a number", float: "a number"}
    return names.get(type(value), type(value).__name__)


def _check_bus_doc(bus, where: str) -> None:
    """``bus`` is what BusConfig.to_dict writes: interfaces, channels, ports, fd."""
    reference = bus_config("virtual").to_dict()
    if not isinstance(bus, dict):
        raise ConfigError(f"{where} is {_json_type(bus)}; expected an object with the keys "
                          f"{sorted(reference)} (as a launch writes it)")
    unknown = sorted(set(bus) - set(reference), key=str)
    missing = [k for k in ("interface", "robot", "plant") if k not in bus]
    if unknown or missing:
        raise ConfigError(f"{where}: unknown keys {unknown}, missing keys {missing}; expected "
                          f"the keys {sorted(reference)}")
    if not isinstance(bus["interface"], str) or bus["interface"] not in INTERFACES:
        raise ConfigError(f"{where}: interface = {value_text(bus['interface'])}; expected one of "
                          f"{list(INTERFACES)}")
    for role in ("robot", "plant"):
        end = bus[role]
        if not isinstance(end, dict) or set(end) - set(reference[role]) or "channel" not in end:
            raise ConfigError(f"{where}: {role} = {value_text(end)}; expected an object with the "
                              f"keys {sorted(reference[role])} ('channel' required)")
        if "interface" in end and (not isinstance(end["interface"], str)
                                   or end["interface"] not in INTERFACES):
            raise ConfigError(f"{where}: {role}.interface = {value_text(end['interface'])}; "
                              f"expected one of {list(INTERFACES)}")
        if not isinstance(end["channel"], str) or not end["channel"] or "\0" in end["channel"]:
            raise ConfigError(f"{where}: {role}.channel = {value_text(end['channel'])}; expected "
                              "a channel name (vcan0; udp_multicast: a multicast group)")
        port = end.get("port")
        if port is not None and (isinstance(port, bool) or not isinstance(port, int)
                                 or not 1 <= port <= 65535):
            raise ConfigError(f"{where}: {role}.port = {value_text(port)}; expected null or a UDP "
                              "port 1..65535")
    for key, ref in reference.items():
        if key not in ("interface", "robot", "plant") and key in bus \
                and not isinstance(bus[key], type(ref)):
            raise ConfigError(f"{where}: {key} = {value_text(bus[key])}; expected "
                              f"{_json_type(ref)}")
    try:
        BusConfig.from_dict(bus)
    except (KeyError, TypeError, ValueError, RobotBusError) as exc:
        raise ConfigError(f"{where}: not a bus configuration ({exc})") from exc


def _check_typed(obj, where: str) -> None:
    """Every field of a (nested) dataclass has the type its annotation names."""
    for f in fields(obj):
        value, kind = getattr(obj, f.name), str(f.type)
        ok = {"float": lambda v: finite_number(v) is not None,
              "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "bool": lambda v: isinstance(v, bool),
              "str": lambda v: isinstance(v, str),
              "tuple[float, float]": lambda v: isinstance(v, tuple) and len(v) == 2
              and all(finite_number(x) is not None for x in v)}.get(kind)
        if ok is not None and not ok(value):
            raise ConfigError(f"{where}.{f.name} = {value_text(value)}; expected {kind}")
        if is_dataclass(value):
            _check_typed(value, f"{where}.{f.name}")


def _check_derived(derived, values: dict, where: str) -> None:
    """``derived`` is None or what prepare() computes for this configuration."""
    if derived is None:
        return
    if not isinstance(derived, dict) or set(derived) != {"joints", "plant_substeps"}:
        raise ConfigError(f"{where} = {value_text(derived)}; expected null or the object with "
                          "'joints' and 'plant_substeps' that a launch writes")
    joints = derived["joints"]
    if not isinstance(joints, list) or len(joints) != p.N_AXES:
        raise ConfigError(f"{where}: joints is {_json_type(joints)}; expected {p.N_AXES} joint "
                          "configurations")
    for i, doc in enumerate(joints):
        here = f"{where}: joints[{i}]"
        if not isinstance(doc, dict):
            raise ConfigError(f"{here} is {_json_type(doc)}; expected a joint configuration")
        try:
            joint = JointNodeConfig.from_dict(doc)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ConfigError(f"{here}: not a joint configuration ({exc})") from exc
        _check_typed(joint, here)
        if joint.axis != i + 1:
            raise ConfigError(f"{here}.axis = {joint.axis}; expected {i + 1}")
        # the joints run at the period the rest of the run uses (each may have its own
        # derivative filter: a joint DSP's own setting)
        if "period_s" in values and joint.period_s != values["period_s"]:
            raise ConfigError(f"{here}.period_s = {joint.period_s!r} but the run's period_s "
                              f"is {values['period_s']!r}; expected them equal")
    substeps = derived["plant_substeps"]
    if isinstance(substeps, bool) or not isinstance(substeps, int) or not 1 <= substeps <= 10_000:
        raise ConfigError(f"{where}: plant_substeps = {value_text(substeps)}; expected an integer "
                          "1..10000")


def check_run_config(values: dict, source: str) -> Scenario | None:
    """Raise ConfigError naming ``source`` and the field unless ``values`` (RunConfig fields,
    any subset) make a valid run configuration; returns the parsed scenario, if given."""
    def where(name):
        return f"{source}: field '{name}'"
    for name, (lo, hi, lo_in) in _RUN_TIMES.items():
        if name not in values:
            continue
        x = finite_number(values[name])
        if x is None or not (lo <= x if lo_in else lo < x) or x > hi:
            raise ConfigError(f"{where(name)} = {value_text(values[name])}; expected a number of "
                              f"seconds in {'[' if lo_in else '('}{lo:g}, {hi:g}]")
    if "pacing" in values and (not isinstance(values["pacing"], str)
                               or values["pacing"] not in ("lockstep", "realtime")):
        raise ConfigError(f"{where('pacing')} = {value_text(values['pacing'])}; expected "
                          "'lockstep' or 'realtime'")
    for name in _RUN_PATHS:
        v = values.get(name)
        if v is not None and (not isinstance(v, str) or not v or "\0" in v):
            raise ConfigError(f"{where(name)} = {value_text(v)}; expected null or a path")
    if "hold_forever" in values and not isinstance(values["hold_forever"], bool):
        raise ConfigError(f"{where('hold_forever')} = {value_text(values['hold_forever'])}; "
                          "expected true or false")
    if "bus" in values:
        _check_bus_doc(values["bus"], where("bus"))
    scenario = None
    if "scenario" in values:
        doc = values["scenario"]
        if not isinstance(doc, dict):
            raise ConfigError(f"{where('scenario')} is {_json_type(doc)}; expected an object "
                              "with the keys of a scenario file (duration_s, moves, ...)")
        scenario = parse_scenario(doc, p.N_AXES, where("scenario"))
        period = float(values.get("period_s", RunConfig.period_s))
        if round(scenario.duration_s / period) > MAX_RUN_CYCLES:
            raise ConfigError(f"{where('scenario')}: duration_s = {scenario.duration_s:g} s is "
                              f"{round(scenario.duration_s / period)} cycles of {period:g} s; "
                              f"expected at most {MAX_RUN_CYCLES} (every node records each "
                              "cycle); to run longer, `robot-emu launch --hold` records nothing")
    if "derived" in values:
        _check_derived(values["derived"], values, where("derived"))
    return scenario


@dataclass(frozen=True)
class PreparedNodes:
    """What ``prepare`` computes once so that no node process recomputes it: each joint
    DSP's configuration (drive, limits, validated gains' plant model) and the plant's
    integration sub-steps per period."""

    joints: tuple[JointNodeConfig, ...]
    plant_substeps: int

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))

    def to_doc(self) -> dict:
        return {"joints": [j.to_dict() for j in self.joints], "plant_substeps": self.plant_substeps}

    @classmethod
    def from_doc(cls, doc: dict) -> "PreparedNodes":
        """From what to_doc wrote (check_run_config has checked it)."""
        return cls(tuple(JointNodeConfig.from_dict(d) for d in doc["joints"]), doc["plant_substeps"])


# the members that are objects of their own, with the type each must have
_TYPED_MEMBERS = {"scenario": (Scenario, "a Scenario (parse_scenario reads a mapping)"),
                  "bus": (BusConfig, "a BusConfig (bus_config builds one)"),
                  "derived": ((PreparedNodes, type(None)), "None or PreparedNodes (prepare "
                              "fills it)")}


@dataclass(frozen=True)
class RunConfig:
    """One run of the nine nodes.  ``to_json`` and ``from_json`` carry it, exactly, to the
    node processes; the scenario it holds is the one they read back (``__post_init__``
    validates every member and stores the scenario as the JSON round trip makes it)."""

    scenario: Scenario = field(default_factory=lambda: default_scenario(p.N_AXES))
    bus: BusConfig = field(default_factory=lambda: bus_config("virtual"))
    pacing: str = "lockstep"
    period_s: float = PERIOD_S
    timeout_s: float = 1.0
    startup_timeout_s: float = 30.0
    hold_after_fault_s: float = 0.1
    urdf: str | None = None
    drives: str | None = None
    gains: str | None = None
    derivative_filter_s: float = DERIVATIVE_FILTER_S
    trace_dir: str | None = None
    fault_dir: str | None = None        # each node writes its fault record here (CSV)
    progress_interval_s: float = 0.25
    hold_forever: bool = False          # no trajectory end: run until stopped
    derived: PreparedNodes | None = None   # filled by prepare(): per-node data computed once

    def __post_init__(self):
        for name, (kind, expected) in _TYPED_MEMBERS.items():
            value = getattr(self, name)
            if not isinstance(value, kind):
                raise ConfigError(f"run configuration: {name} is {type(value).__name__}; "
                                  f"expected {expected}")
        scenario = check_run_config(self.to_doc(), "run configuration")
        object.__setattr__(self, "scenario", scenario)

    def to_doc(self) -> dict:
        """The JSON mapping ``from_doc`` reads."""
        doc = {f.name: getattr(self, f.name) for f in fields(self)}
        doc["scenario"] = self.scenario.to_doc()
        doc["bus"] = self.bus.to_dict()
        doc["derived"] = None if self.derived is None else self.derived.to_doc()
        return doc

    def to_json(self) -> str:
        return json.dumps(self.to_doc(), indent=1)

    @classmethod
    def from_json(cls, text: str | bytes, source: str = "run configuration") -> "RunConfig":
        """A configuration that to_json wrote; ConfigError naming ``source`` and the field."""
        expected = "expected a run configuration (a launch's logs/run_config.json)"
        if isinstance(text, (bytes, bytearray)):
            try:
                text = bytes(text).decode("utf-8")
            except UnicodeDecodeError as exc:
                raise ConfigError(f"{source}: not UTF-8 text (byte {text[exc.start]:#04x} at "
                                  f"offset {exc.start}); {expected}") from exc
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{source}: not valid JSON: line {exc.lineno}, column {exc.colno}: "
                              f"{exc.msg}; {expected}") from exc
        except (ValueError, RecursionError) as exc:  # a huge int, or nesting too deep
            raise ConfigError(f"{source}: not valid JSON: {exc}; {expected}") from exc
        return cls.from_doc(doc, source)

    @classmethod
    def from_doc(cls, doc, source: str = "run configuration") -> "RunConfig":
        """A configuration from the mapping to_doc wrote (any subset of its fields);
        ConfigError naming ``source`` and the field."""
        names = [f.name for f in fields(cls)]
        if not isinstance(doc, dict):
            raise ConfigError(f"{source}: is {_json_type(doc)}; expected a run configuration "
                              f"(a launch's logs/run_config.json): an object with the fields "
                              f"{names}")
        unknown = sorted(set(doc) - set(names), key=str)
        if unknown:
            raise ConfigError(f"{source}: unknown fields {', '.join(map(value_text, unknown))}; "
                              f"a run configuration has the fields {names}")
        values = dict(doc)
        scenario = check_run_config(values, source)
        if scenario is not None:
            values["scenario"] = scenario
        if "bus" in values:
            values["bus"] = BusConfig.from_dict(values["bus"])
        if values.get("derived") is not None:
            values["derived"] = PreparedNodes.from_doc(values["derived"])
        return cls(**values)

    @property
    def n_cycles(self) -> int:
        return int(round(self.scenario.duration_s / self.period_s))


class Built:
    """The parsed model, scenario and gains of a RunConfig, built lazily.

    With ``config.derived`` (filled once by ``prepare`` in the launcher) a node
    process takes its joint configuration and the plant's sub-steps from it
    instead of recomputing the model's extrema and validating every gain: on a
    slow target (the QEMU guest is ~100x slower) that is minutes per process.
    """

    def __init__(self, config: RunConfig):
        self.config = config
        self.scenario = config.scenario
        self._model = self._trajectory = self._gains = self._schedules = None

    @property
    def model(self):
        if self._model is None:
            self._model = load_model(self.config.urdf, self.config.drives)
            if self._model.n_joints != p.N_AXES:
                raise ConfigError(f"the bus protocol carries {p.N_AXES} axes; "
                                  f"{self._model.name} has {self._model.n_joints}")
        return self._model

    @property
    def trajectory(self):
        if self._trajectory is None:
            trajectory = self.scenario.trajectory(self.model)
            check_setpoint_speed(trajectory, self.model, self.config.period_s)
            if self.scenario.feedforward and self.config.derived is None:
                check_feedforward_torque(trajectory, self.model, self.config.period_s)
            self._trajectory = trajectory
        return self._trajectory

    @property
    def gains(self):
        if self._gains is None:
            validate = self.config.derived is None   # prepare() validated them already
            self._gains = list(load_gains(self.config.gains, self.model, validate=validate,
                                          period_s=self.config.period_s,
                                          derivative_filter_s=self.config.derivative_filter_s).gains)
        return self._gains

    @property
    def schedules(self) -> dict:
        """The scenario's gain schedules by 0-based axis (``GainSchedule``), every gain set
        checked over its inertia interval (unless ``prepare`` did so already)."""
        if self._schedules is None:
            self._schedules = scenario_schedules(
                self.model, self.scenario, validate=self.config.derived is None,
                period_s=self.config.period_s, derivative_filter_s=self.config.derivative_filter_s)
        return self._schedules

    def reference_loop(self, variant: str | None = None):
        """The single-process loop of this run over the codec: what a lockstep run over
        the bus must reproduce bit for bit (``ClosedLoop(through_wire=True)``)."""
        from robot_emu.closed_loop import ClosedLoop
        return ClosedLoop(self.model, self.plant(), self.gains, self.trajectory,
                          variant=variant or self.scenario.variant,
                          friction_compensation=self.scenario.friction_compensation,
                          schedules=self.schedules, through_wire=True,
                          feedforward=self.scenario.feedforward,
                          period_s=self.config.period_s,
                          derivative_filter_s=self.config.derivative_filter_s)

    def friction_compensation(self, axis0: int) -> FrictionCompensation:
        if not self.scenario.friction_compensation:
            return FrictionCompensation()
        d = self.model.drives[axis0]
        return FrictionCompensation(coulomb_nm=d.coulomb_friction_nm,
                                    torque_dependent=d.torque_dependent_friction,
                                    viscous_nms_per_rad=d.viscous_friction_nms_per_rad)

    def joint_config(self, axis: int) -> JointNodeConfig:
        if self.config.derived is not None:
            return self.config.derived.joints[axis - 1]
        a = axis - 1
        d = self.model.drives[a]
        c = self.config
        return JointNodeConfig(
            axis=axis, stiffness_nm_per_rad=d.stiffness_nm_per_rad,
            motor_torque_rating_nm=d.motor_torque_limit_nm,
            position_limits_rad=tuple(float(v) for v in d.position_limits_rad),
            max_velocity_rad_per_s=d.max_velocity_rad_per_s,
            plant_linear=joint_plant_linear(self.model, a), variant=self.scenario.variant,
            period_s=c.period_s, derivative_filter_s=c.derivative_filter_s,
            friction_compensation=self.friction_compensation(a), pacing=c.pacing,
            timeout_s=c.timeout_s)

    def plant(self) -> FlexibleJointPlant:
        s = self.scenario
        noise = SENSOR_NOISE if s.sensor_noise else {}
        substeps = self.config.derived.plant_substeps if self.config.derived else None
        plant = FlexibleJointPlant(self.model, friction=s.friction, substeps_per_period=substeps,
                                   sensor_model=SensorModel(self.model, seed=s.seed, **noise))
        plant.reset(self.trajectory.sample(0.0))
        return plant

    def setups(self) -> list[JointSetup]:
        out = []
        for a, g in enumerate(self.gains):
            d = self.model.drives[a]
            lo, hi = d.position_limits_rad
            out.append(JointSetup(g, d.motor_torque_limit_nm, (float(lo), float(hi))))
        return out


def check_setpoint_speed(trajectory, model, period_s: float) -> None:
    """Over the bus a joint refuses a set-point further from the last one than its peak
    velocity allows in one cycle: refuse such a trajectory before anything starts."""
    v_max = np.array([d.max_velocity_rad_per_s for d in model.drives])
    limit = v_max * period_s
    for i, (move, steps) in enumerate(trajectory.peak_steps_rad(period_s)):
        over = np.nonzero(steps > limit)[0]
        if over.size:
            a = int(over[0])
            delta = abs(move.target_rad[move.axes.index(a)] - trajectory.start_of(move)[
                move.axes.index(a)]) if a in move.axes else steps[a]
            raise ConfigError(
                f"moves[{i}] ({move.kind}, axis {a + 1}): the set-point moves "
                f"{steps[a] * 1e3:.3g} mrad in one {period_s * 1e3:g} ms cycle, "
                f"{steps[a] / period_s:.3g} rad/s; axis {a + 1} allows at most "
                f"{v_max[a]:.3g} rad/s ({math.degrees(v_max[a]):.0f} deg/s, its drive's "
                f"max_velocity_rad_per_s), so its joint DSP would refuse it; over the bus "
                f"move it by a quintic of at least {15 / 8 * delta / v_max[a]:.3g} s")


def prepare(config: RunConfig) -> RunConfig:
    """Validate everything once and store what every node would recompute.

    Raises ConfigError (or a package's own error) for a bad model, scenario or
    gains file before any process starts.
    """
    config = replace(RunConfig.from_json(config.to_json()), derived=None)
    built = Built(config)
    built.gains, built.trajectory, built.schedules   # validates them
    plant = FlexibleJointPlant(built.model)          # computes the fastest mode once
    return replace(config, derived=PreparedNodes(
        tuple(built.joint_config(a) for a in p.JOINT_NODE_IDS), plant.substeps_for(config.period_s)))


def bus_time_function():
    """(data_len, fd) -> seconds on the default CAN FD robot bus, from robot_bus.bustime.

    Any frame a node receives is timed, however odd: a frame longer than 8 bytes is a
    CAN FD frame, and a length no DLC encodes counts as the next one that does (the
    kernel pads such frames the same way), at most 64 bytes."""
    from robot_bus.bustime import FD_DATA_LENGTHS, BusTiming, frame_time_s
    timing = BusTiming()
    cache: dict = {}

    def bus_time(length: int, is_fd: bool) -> float:
        key = (length, is_fd)
        if key not in cache:
            fd = bool(is_fd) or length > 8
            padded = next((n for n in FD_DATA_LENGTHS if n >= length), FD_DATA_LENGTHS[-1])
            cache[key] = frame_time_s(padded, timing, fd=fd)
        return cache[key]
    return bus_time


def build_node(name: str, built: Built, record: bool = False, progress=None):
    node = _build_node(name, built, record, progress)
    if built.config.fault_dir is not None:     # the record is on disk the moment it exists
        fault_dir = built.config.fault_dir
        node.on_fault = lambda n: write_fault_record(n, fault_dir)
    return node


def _build_node(name: str, built: Built, record: bool, progress):
    c = built.config
    if name == "robot-controller":
        cfg = ControllerConfig(period_s=c.period_s, pacing=c.pacing,
                               n_cycles=None if c.hold_forever else c.n_cycles,
                               timeout_s=c.timeout_s, startup_timeout_s=c.startup_timeout_s,
                               hold_after_fault_s=c.hold_after_fault_s,
                               progress_interval_s=c.progress_interval_s,
                               feedforward=built.scenario.feedforward)
        changes = [(ch.at_s, ch.axis, ch.gains) for ch in built.scenario.gain_changes]
        return ControllerNode(CentralTerms(built.model), built.trajectory, built.setups(), cfg,
                              progress=progress, record=record, bus_time_of=bus_time_function(),
                              gain_changes=changes, commands=built.scenario.commands,
                              schedules=built.schedules)
    if name == "plant":
        return PlantNode(built.plant(), PlantNodeConfig(period_s=c.period_s, pacing=c.pacing,
                                                        timeout_s=c.timeout_s), record=record)
    if name.startswith("joint-"):
        return JointDspNode(built.joint_config(int(name.split("-")[1])), record=record)
    raise ConfigError(f"node {name!r} does not exist; nodes: {', '.join(NODE_NAMES)}")


def open_node_buses(node, bus: BusConfig) -> dict:
    """{role: can.Bus} with the node's filters; one bus object when both roles share a bus."""
    subs = node.subscriptions()
    if bus.robot.same_bus(bus.plant):
        b = open_bus(bus.robot, fd=bus.fd, filters=subscribed_ids(subs))
        return {"robot": b, "plant": b}
    out = {}
    for role in subs:
        out[role] = open_bus(bus.endpoint(role), fd=bus.fd, filters=subs[role])
    return out


def run_in_process(config: RunConfig, names: Sequence[str] = NODE_NAMES, *,
                   timeout_s: float = 600.0, via_python_can: bool = False) -> tuple[dict, dict]:
    """All nodes in this thread: (reports, nodes).

    Frames go straight from node to node (``robot_bus.node.run_direct``), or with
    ``via_python_can`` over python-can ``virtual`` buses, where a listener opened
    on the same channels (a recorder) sees them too.
    """
    from robot_bus.node import run_direct
    from robot_bus.node import run_in_process as run_nodes
    built = Built(config)
    bus = config.bus
    if bus.robot.interface != "virtual":
        raise ConfigError("run_in_process needs the virtual interface")
    nodes = {n: build_node(n, built, record=True) for n in names}
    if not via_python_can:
        run_direct(list(nodes.values()), shared_bus=bus.robot.same_bus(bus.plant),
                   timeout_s=timeout_s)
        return {n: node.report() for n, node in nodes.items()}, nodes
    buses = {n: open_node_buses(node, bus) for n, node in nodes.items()}
    try:
        run_nodes(list(nodes.values()), buses, timeout_s=timeout_s)
    finally:
        for b in buses.values():
            for bb in set(b.values()):
                bb.shutdown()
    return {n: node.report() for n, node in nodes.items()}, nodes


def build_simulation(config: RunConfig, names: Sequence[str] = NODE_NAMES, **options):
    """(built, name -> node, SimulatedBus): the nodes, recording, on simulated CAN FD buses
    with the default bus timing; ``options`` go to SimulatedBus (cost_ns, tamper, observe,
    tap), and the caller runs it."""
    from robot_bus.simulation import SimulatedBus
    built = Built(config)
    nodes = {n: build_node(n, built, record=True) for n in names}
    return built, nodes, SimulatedBus(list(nodes.values()), bus_time_s=bus_time_function(),
                                      **options)


def simulate_realtime(config: RunConfig, names: Sequence[str] = NODE_NAMES, *,
                      max_sim_s: float = 60.0, **options) -> tuple[dict, dict]:
    """All nodes on simulated CAN FD buses in simulated time (robot_bus.simulation)."""
    _built, nodes, sim = build_simulation(config, names, **options)
    sim.run(max_sim_s)
    return {n: node.report() for n, node in nodes.items()}, nodes


def node_trace_arrays(node) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in node.trace.items()}


def merge_traces(controller: dict, plant: dict, joints: dict[int, dict], period_s: float) -> Trace:
    """One Trace (closed_loop signals) from the nodes' records, aligned by cycle.

    Only cycles that every record has are kept.  An axis whose joint left no record
    keeps what the controller and the plant saw of it (set-point, motion, torques);
    its joint's own signals (q1d, the derivative estimates) are NaN, its flags 0.
    """
    cycles = set(np.asarray(controller["cycle"]).tolist()) & set(np.asarray(plant["cycle"]).tolist())
    for j in joints.values():
        cycles &= set(np.asarray(j["cycle"]).tolist())
    cycles = np.array(sorted(cycles), dtype=np.int64)
    n, n_ax = cycles.size, p.N_AXES
    trace = Trace.allocate(n, n_ax, period_s)
    trace.t_s = cycles * period_s
    if n == 0:
        return trace                     # a run that stopped before its first cycle
    s = trace.signals

    def rows(rec, key):
        idx = {c: i for i, c in enumerate(np.asarray(rec["cycle"]).tolist())}
        return np.asarray(rec[key])[[idx[c] for c in cycles.tolist()]]

    s["q2d_rad"][:] = rows(controller, "q2d_rad")
    s["gravity_nm"][:] = rows(controller, "gravity_nm")
    if "q2d_dot_rad_per_s" in controller:
        s["q2d_dot_rad_per_s"][:] = rows(controller, "q2d_dot_rad_per_s")
    for key in ("q1_meas_rad", "q2_meas_rad", "tau_meas_nm", "tau_m_nm", "q1_rad", "q2_rad",
                "q1_dot_rad_per_s", "q2_dot_rad_per_s"):
        s[key][:] = rows(plant, key)
    for axis, rec in joints.items():
        a = axis - 1
        for key in ("q1d_rad", "q1_dot_est_rad_per_s", "tau_dot_est_nm_per_s"):
            s[key][:, a] = rows(rec, key)
        s["flags"][:, a] = rows(rec, "flags")
    for axis in p.JOINT_NODE_IDS:
        if axis not in joints:
            for key in ("q1d_rad", "q1_dot_est_rad_per_s", "tau_dot_est_nm_per_s"):
                s[key][:, axis - 1] = np.nan
    s["gain_index"][:] = -1
    return trace


def trace_from_nodes(nodes: dict, period_s: float) -> Trace:
    joints = {int(n.split("-")[1]): node_trace_arrays(node) for n, node in nodes.items()
              if n.startswith("joint-")}
    return merge_traces(node_trace_arrays(nodes["robot-controller"]),
                        node_trace_arrays(nodes["plant"]), joints, period_s)


def save_node_trace(node, trace_dir: str | Path) -> Path:
    path = Path(trace_dir) / f"{node.name}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **node_trace_arrays(node))
    return path


def load_node_traces(trace_dir: str | Path) -> tuple[dict, dict, dict]:
    """(controller, plant, {axis: joint}) records saved by the node processes; a joint
    that saved none (a node of your own, not started by the launch) is left out."""
    d = Path(trace_dir)

    def load(name):
        with np.load(d / f"{name}.npz") as f:
            return {k: f[k] for k in f.files}
    return (load("robot-controller"), load("plant"),
            {a: load(f"joint-{a}") for a in p.JOINT_NODE_IDS
             if (d / f"joint-{a}.npz").exists()})
