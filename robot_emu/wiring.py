"""Wiring: from one run configuration to the nine nodes (the only place they meet).

``RunConfig`` is plain data (JSON-serializable) so the launcher can hand the
same configuration to nine processes.  ``build_node`` makes one node of it;
``run_in_process`` runs all nine over python-can's ``virtual`` interface in
this process; ``merge_traces`` turns the nodes' records into one ``Trace``
with the single-process loop's signals, so the two can be compared.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from joint_dsp.gains import JointGains
from joint_dsp.kernel import FrictionCompensation
from joint_dsp.node import JointDspNode, JointNodeConfig
from plant import FlexibleJointPlant, SensorModel
from plant.node import PlantNode, PlantNodeConfig
from robot_bus import protocol as p
from robot_bus.transport import BusConfig, BusEndpoint, bus_config, open_bus
from robot_controller import CentralTerms, Move
from robot_controller.central import joint_plant_linear
from robot_controller.node import ControllerConfig, ControllerNode, JointSetup
from robot_emu.closed_loop import Trace
from robot_emu.config import (ConfigError, Scenario, default_scenario, load_gains, load_model,
                              parse_scenario)

NODE_NAMES = ("robot-controller", "plant") + tuple(f"joint-{a}" for a in p.JOINT_NODE_IDS)
SENSOR_NOISE = dict(q1_noise_std_rad=2e-6, q2_noise_std_rad=1e-5, tau_noise_std_nm=0.05)


def scenario_to_doc(s: Scenario) -> dict:
    """A Scenario as the YAML/JSON mapping parse_scenario reads."""
    return {"initial_q2_deg": [math.degrees(v) for v in s.initial_q2_rad],
            "moves": [{"kind": m.kind, "axes": [a + 1 for a in m.axes],
                       "target_deg": [math.degrees(t) for t in m.target_rad],
                       "start_s": m.start_s, "duration_s": m.duration_s} for m in s.moves],
            "duration_s": s.duration_s, "variant": s.variant, "friction": s.friction,
            "friction_compensation": s.friction_compensation, "sensor_noise": s.sensor_noise,
            "seed": s.seed, "gain_changes": list(s.extra.get("gain_changes", []))}


@dataclass
class RunConfig:
    scenario: dict = field(default_factory=lambda: scenario_to_doc(default_scenario(p.N_AXES)))
    bus: dict = field(default_factory=lambda: bus_config("virtual").to_dict())
    pacing: str = "lockstep"
    period_s: float = 1e-3
    timeout_s: float = 1.0
    startup_timeout_s: float = 30.0
    hold_after_fault_s: float = 0.1
    urdf: str | None = None
    drives: str | None = None
    gains: str | None = None
    derivative_filter_s: float = 5e-4
    trace_dir: str | None = None
    fault_dir: str | None = None        # each node writes its fault record here (CSV)
    progress_interval_s: float = 0.25
    hold_forever: bool = False          # no trajectory end: run until stopped
    derived: dict | None = None         # filled by prepare(): per-node data computed once

    def __post_init__(self):
        if self.pacing not in ("lockstep", "realtime"):
            raise ConfigError(f"pacing {self.pacing!r}: must be 'lockstep' or 'realtime'")
        for name in ("period_s", "timeout_s", "startup_timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} = {v!r}: must be a number > 0 (seconds)")

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> "RunConfig":
        return cls(**json.loads(text))

    @property
    def bus_config(self) -> BusConfig:
        return BusConfig.from_dict(self.bus)

    @property
    def n_cycles(self) -> int:
        return int(round(self.scenario["duration_s"] / self.period_s))


class Built:
    """The parsed model, scenario and gains of a RunConfig, built lazily.

    With ``config.derived`` (filled once by ``prepare`` in the launcher) a node
    process takes its joint configuration and the plant's sub-steps from it
    instead of recomputing the model's extrema and validating every gain: on a
    slow target (the QEMU guest is ~100x slower) that is minutes per process.
    """

    def __init__(self, config: RunConfig):
        self.config = config
        self.scenario = parse_scenario(config.scenario, p.N_AXES, "run configuration")
        self._model = self._trajectory = self._gains = None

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
            self._trajectory = self.scenario.trajectory(self.model)
        return self._trajectory

    @property
    def gains(self):
        if self._gains is None:
            validate = self.config.derived is None   # prepare() validated them already
            self._gains = list(load_gains(self.config.gains, self.model, validate=validate).gains)
        return self._gains

    def friction_compensation(self, axis0: int) -> FrictionCompensation:
        if not self.scenario.friction_compensation:
            return FrictionCompensation()
        d = self.model.drives[axis0]
        return FrictionCompensation(coulomb_nm=d.coulomb_friction_nm,
                                    torque_dependent=d.torque_dependent_friction,
                                    viscous_nms_per_rad=d.viscous_friction_nms_per_rad)

    def joint_config(self, axis: int) -> JointNodeConfig:
        if self.config.derived is not None:
            return JointNodeConfig.from_dict(self.config.derived["joints"][axis - 1])
        a = axis - 1
        d = self.model.drives[a]
        c = self.config
        return JointNodeConfig(
            axis=axis, stiffness_nm_per_rad=d.stiffness_nm_per_rad,
            motor_torque_rating_nm=d.motor_torque_limit_nm,
            position_limits_rad=tuple(float(v) for v in d.position_limits_rad),
            plant_linear=joint_plant_linear(self.model, a), variant=self.scenario.variant,
            period_s=c.period_s, derivative_filter_s=c.derivative_filter_s,
            friction_compensation=self.friction_compensation(a), pacing=c.pacing,
            timeout_s=c.timeout_s)

    def plant(self) -> FlexibleJointPlant:
        s = self.scenario
        noise = SENSOR_NOISE if s.sensor_noise else {}
        substeps = self.config.derived["plant_substeps"] if self.config.derived else None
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


def prepare(config: RunConfig) -> RunConfig:
    """Validate everything once and store what every node would recompute.

    Raises ConfigError (or a package's own error) for a bad model, scenario or
    gains file before any process starts.
    """
    config = RunConfig.from_json(config.to_json())
    config.derived = None
    built = Built(config)
    built.gains, built.trajectory                    # validates both
    plant = FlexibleJointPlant(built.model)          # computes the fastest mode once
    config.derived = {"joints": [built.joint_config(a).to_dict() for a in p.JOINT_NODE_IDS],
                      "plant_substeps": plant.substeps_for(config.period_s)}
    return config


def bus_time_function():
    """(data_len, fd) -> seconds on the default CAN FD robot bus, from robot_bus.bustime."""
    from robot_bus.bustime import BusTiming, frame_time_s
    timing = BusTiming()
    cache: dict = {}

    def bus_time(length: int, is_fd: bool) -> float:
        key = (length, is_fd)
        if key not in cache:
            cache[key] = frame_time_s(length, timing, fd=is_fd)
        return cache[key]
    return bus_time


def build_node(name: str, built: Built, record: bool = False, progress=None):
    c = built.config
    if name == "robot-controller":
        cfg = ControllerConfig(period_s=c.period_s, pacing=c.pacing,
                               n_cycles=None if c.hold_forever else c.n_cycles,
                               timeout_s=c.timeout_s, startup_timeout_s=c.startup_timeout_s,
                               hold_after_fault_s=c.hold_after_fault_s,
                               progress_interval_s=c.progress_interval_s)
        changes = [(ch["at_s"], ch["axis"],
                    JointGains(ch["kp_nm_per_rad"], ch["kd_nms_per_rad"], ch["kt_nm_per_rad"],
                               ch["ks_nms_per_rad"]))
                   for ch in built.scenario.extra.get("gain_changes", [])]
        node = ControllerNode(CentralTerms(built.model), built.trajectory, built.setups(), cfg,
                              progress=progress, record=record, bus_time_of=bus_time_function(),
                              gain_changes=changes)
        node.own_frames_echo = c.bus_config.robot.interface == "udp_multicast"
        return node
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
        ids = None
        if all(v is not None for v in subs.values()):
            ids = [i for v in subs.values() for i in v]
        b = open_bus(bus.robot, fd=bus.fd, filters=ids)
        return {"robot": b, "plant": b}
    out = {}
    for role in subs:
        out[role] = open_bus(bus.endpoint(role), fd=bus.fd, filters=subs[role])
    return out


def run_in_process(config: RunConfig, names: Sequence[str] = NODE_NAMES, *,
                   timeout_s: float = 600.0) -> tuple[dict, dict]:
    """All nodes in this thread over ``virtual`` buses: (reports, nodes)."""
    from robot_bus.node import run_in_process as run_nodes
    built = Built(config)
    bus = config.bus_config
    if bus.robot.interface != "virtual":
        raise ConfigError("run_in_process needs the virtual interface")
    nodes = {n: build_node(n, built, record=True) for n in names}
    buses = {n: open_node_buses(node, bus) for n, node in nodes.items()}
    try:
        run_nodes(list(nodes.values()), buses, timeout_s=timeout_s)
    finally:
        for b in buses.values():
            for bb in set(b.values()):
                bb.shutdown()
    return {n: node.report() for n, node in nodes.items()}, nodes


def simulate_realtime(config: RunConfig, names: Sequence[str] = NODE_NAMES, *,
                      cost_ns=lambda name: 20_000, max_sim_s: float = 60.0) -> tuple[dict, dict]:
    """All nodes on simulated CAN FD buses in simulated time (robot_bus.simulation)."""
    from robot_bus.simulation import SimulatedBus
    built = Built(config)
    nodes = {n: build_node(n, built, record=True) for n in names}
    sim = SimulatedBus(list(nodes.values()), cost_ns=cost_ns, bus_time_s=bus_time_function())
    sim.run(max_sim_s)
    return {n: node.report() for n, node in nodes.items()}, nodes


def node_trace_arrays(node) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in node.trace.items()}


def merge_traces(controller: dict, plant: dict, joints: dict[int, dict], period_s: float) -> Trace:
    """One Trace (closed_loop signals) from the nodes' records, aligned by cycle.

    Only cycles that every record has are kept.
    """
    cycles = set(np.asarray(controller["cycle"]).tolist()) & set(np.asarray(plant["cycle"]).tolist())
    for j in joints.values():
        cycles &= set(np.asarray(j["cycle"]).tolist())
    cycles = np.array(sorted(cycles), dtype=np.int64)
    n, n_ax = cycles.size, p.N_AXES
    trace = Trace.allocate(n, n_ax, period_s)
    trace.t_s = cycles * period_s
    s = trace.signals

    def rows(rec, key):
        idx = {c: i for i, c in enumerate(np.asarray(rec["cycle"]).tolist())}
        return np.asarray(rec[key])[[idx[c] for c in cycles.tolist()]]

    s["q2d_rad"][:] = rows(controller, "q2d_rad")
    s["gravity_nm"][:] = rows(controller, "gravity_nm")
    for key in ("q1_meas_rad", "q2_meas_rad", "tau_meas_nm", "tau_m_nm", "q1_rad", "q2_rad",
                "q1_dot_rad_per_s", "q2_dot_rad_per_s"):
        s[key][:] = rows(plant, key)
    for axis, rec in joints.items():
        a = axis - 1
        for key in ("q1d_rad", "q1_dot_est_rad_per_s", "tau_dot_est_nm_per_s"):
            s[key][:, a] = rows(rec, key)
        s["flags"][:, a] = rows(rec, "flags")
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
    """(controller, plant, {axis: joint}) records saved by the node processes."""
    d = Path(trace_dir)

    def load(name):
        with np.load(d / f"{name}.npz") as f:
            return {k: f[k] for k in f.files}
    return (load("robot-controller"), load("plant"),
            {a: load(f"joint-{a}") for a in p.JOINT_NODE_IDS})
