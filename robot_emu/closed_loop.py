"""Single-process closed loop: plant sensors -> n joint kernels -> plant.

This is the wiring code (like the launcher): the only place, besides tests,
where the plant and the controllers meet.  Cycle k of period T (the bus
cycle of docs/protocol.md, without the bus):

1. robot controller: q2d(t_k) from the trajectory, g(q2d) from its own model
   (with ``feedforward``: the planned velocity and the inverse dynamics in place of
   g), scheduled gains from m_ii(q2d) when a schedule is set;
2. plant: SENSORS(k), the sampled q1, q2, tau at t_k;
3. joint laws (the C kernel, one call for all joints): tau_m(k);
4. plant: integrates [t_k, t_k + T] with tau_m(k) held.

With ``through_wire=True`` every value crosses the bus codec on the way, as
in the distributed emulator (COMMAND's q2d and g, SENSORS, MOTOR_TORQUE, and
the gains through the float32 parameter service), so a lockstep run over the
bus must give a bit-identical trace.

Every signal of every cycle goes into a ``Trace``.
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from joint_dsp.gains import DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains
from joint_dsp.kernel import FrictionCompensation, JointLawBank, LawConfig
from plant import FlexibleJointPlant
from robot_controller import CentralTerms, GainSchedule, Trajectory
from robot_controller.central import ScheduledGains
from robot_model import RobotModel

# name -> unit of every per-axis signal of the trace
TRACE_SIGNALS: dict[str, str] = {
    "q2d_rad": "rad", "gravity_nm": "N m", "q2d_dot_rad_per_s": "rad/s",
    "q1_meas_rad": "rad", "q2_meas_rad": "rad", "tau_meas_nm": "N m",
    "tau_m_nm": "N m", "q1d_rad": "rad", "q1_dot_est_rad_per_s": "rad/s",
    "tau_dot_est_nm_per_s": "N m/s", "flags": "-", "gain_index": "-",
    "q1_rad": "rad", "q2_rad": "rad", "q1_dot_rad_per_s": "rad/s", "q2_dot_rad_per_s": "rad/s",
}


@dataclass
class Trace:
    """Every signal, every cycle: arrays of shape (cycles, axes); time in ``t_s``.

    Sensor values (``*_meas``) are what the joints saw at t_k; the true plant
    state (``q1_rad`` ...) is at t_k too, before the cycle's integration.
    """

    t_s: np.ndarray
    signals: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)

    @classmethod
    def allocate(cls, n_cycles: int, n_axes: int, period_s: float) -> "Trace":
        signals = {name: np.zeros((n_cycles, n_axes),
                                  dtype=np.uint32 if name == "flags" else
                                  np.int32 if name == "gain_index" else np.float64)
                   for name in TRACE_SIGNALS}
        return cls(np.arange(n_cycles) * period_s, signals)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]

    @property
    def n_cycles(self) -> int:
        return self.t_s.size

    def save(self, path: str | Path) -> Path:
        """Write .npz (compact, default) or .csv (one column per signal and axis)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".csv":
            n_axes = next(iter(self.signals.values())).shape[1]
            header = ["t_s"] + [f"{name}[{a + 1}]" for name in self.signals for a in range(n_axes)]
            with path.open("w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(header)
                columns = np.column_stack([self.t_s] + [self.signals[n] for n in self.signals])
                writer.writerows(columns.tolist())
        else:
            if path.suffix != ".npz":
                path = path.with_suffix(".npz")
            np.savez_compressed(path, t_s=self.t_s, **self.signals,
                                meta=np.array(repr(self.meta)))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Trace":
        with np.load(path) as data:
            signals = {name: data[name] for name in TRACE_SIGNALS if name in data}
            return cls(data["t_s"], signals, {"source": str(path)})


class ClosedLoop:
    """The emulated robot in one process (no bus)."""

    def __init__(self, model: RobotModel, plant: FlexibleJointPlant,
                 gains: Sequence[JointGains], trajectory: Trajectory, *,
                 variant: str = "fixed", period_s: float = DEFAULT_PERIOD_S,
                 derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                 friction_compensation: bool = False,
                 schedules: Mapping[int, GainSchedule] | None = None,
                 controller_model: RobotModel | None = None, through_wire: bool = False,
                 feedforward: bool = False):
        n = model.n_joints
        self.feedforward = feedforward
        self.through_wire = through_wire
        gains = [self._wire(g) for g in gains]
        if len(gains) != n:
            raise ValueError(f"need gains for {n} axes, got {len(gains)}")
        self.model = model
        self.plant = plant
        self.trajectory = trajectory
        self.period_s = period_s
        self.central = CentralTerms(controller_model or model)
        self.schedules = dict(schedules or {})
        self._fixed_gains = tuple(gains)
        self._friction = [
            FrictionCompensation(coulomb_nm=d.coulomb_friction_nm,
                                 torque_dependent=d.torque_dependent_friction,
                                 viscous_nms_per_rad=d.viscous_friction_nms_per_rad)
            if friction_compensation else FrictionCompensation()
            for d in model.drives]
        self._derivative_filter_s = derivative_filter_s
        self._gain_index = np.full(n, -1, dtype=np.int32)
        # scheduled gains switch on the cycles the bus master's uploads land on
        from robot_controller.node import SCHEDULED_UPLOAD_CYCLES
        self._uploads = ScheduledGains(self.schedules, trajectory.sample,
                                       self.central.link_inertia_kgm2, period_s,
                                       SCHEDULED_UPLOAD_CYCLES)
        self._pending_uploads: dict[int, list] = {}
        for axis in self.schedules:
            first = self._uploads.initial(axis)
            gains[axis] = self._wire(first.gains)
            self._gain_index[axis] = first.index
        self.laws = JointLawBank([self._law_config(a, g) for a, g in enumerate(gains)], variant)

    def _wire(self, gains: JointGains) -> JointGains:
        if not self.through_wire:
            return gains
        from robot_controller.node import wire_gains
        return wire_gains(gains)

    def _law_config(self, axis: int, gains: JointGains) -> LawConfig:
        drive = self.model.drives[axis]
        return LawConfig(gains=gains, stiffness_nm_per_rad=drive.stiffness_nm_per_rad,
                         motor_torque_limit_nm=drive.motor_torque_limit_nm,
                         friction_compensation=self._friction[axis],
                         derivative_filter_s=self._derivative_filter_s, period_s=self.period_s)

    def _schedule_gains(self, k: int) -> None:
        for up in self._uploads.due(k):
            self._pending_uploads.setdefault(up.apply_cycle, []).append(up)
        for up in self._pending_uploads.pop(k, ()):
            self.laws.set_config(up.axis, self._law_config(up.axis, self._wire(up.gains)))
            self._gain_index[up.axis] = up.index

    def run(self, duration_s: float, progress: Callable[[int, int], None] | None = None) -> Trace:
        n_cycles = int(round(duration_s / self.period_s))
        if n_cycles < 1:
            raise ValueError(f"duration_s = {duration_s}: must cover at least one "
                             f"{self.period_s} s period")
        trace = Trace.allocate(n_cycles, self.model.n_joints, self.period_s)
        s = trace.signals
        plant, laws, period = self.plant, self.laws, self.period_s
        t0 = plant.time_s
        wall0 = time.perf_counter()
        report_every = max(1, n_cycles // 20)
        for k in range(n_cycles):
            t = t0 + k * period
            q2d, g, q2d_dot = self.central.setpoint(self.trajectory, t, self.feedforward)
            if self.schedules:
                self._schedule_gains(k)
            sensors = plant.read_sensors()
            state = plant.state
            if self.through_wire:
                q2d, g, q2d_dot, sensors = _wire_inputs(k, q2d, g, q2d_dot, sensors)
            out = laws.step(sensors.q1_rad, sensors.q2_rad, sensors.tau_nm, q2d, g, q2d_dot)
            if self.through_wire:
                out["tau_m"] = _wire_torque(k, out["tau_m"], out["flags"])
            plant.step(out["tau_m"], period)
            s["q2d_rad"][k] = q2d
            s["gravity_nm"][k] = g
            s["q2d_dot_rad_per_s"][k] = q2d_dot
            s["q1_meas_rad"][k] = sensors.q1_rad
            s["q2_meas_rad"][k] = sensors.q2_rad
            s["tau_meas_nm"][k] = sensors.tau_nm
            s["tau_m_nm"][k] = out["tau_m"]
            s["q1d_rad"][k] = out["q1d"]
            s["q1_dot_est_rad_per_s"][k] = out["q1_dot"]
            s["tau_dot_est_nm_per_s"][k] = out["tau_dot"]
            s["flags"][k] = out["flags"]
            s["gain_index"][k] = self._gain_index
            s["q1_rad"][k] = state.q1_rad
            s["q2_rad"][k] = state.q2_rad
            s["q1_dot_rad_per_s"][k] = state.q1_dot_rad_per_s
            s["q2_dot_rad_per_s"][k] = state.q2_dot_rad_per_s
            if progress is not None and (k + 1) % report_every == 0:
                progress(k + 1, n_cycles)
        wall = time.perf_counter() - wall0
        trace.meta.update(period_s=period, variant=laws.variant, wall_time_s=wall,
                          real_time_factor=n_cycles * period / wall if wall > 0 else math.inf)
        return trace


def _wire_inputs(k, q2d, g, q2d_dot, sensors):
    """COMMAND(k) and SENSORS(k) through the codec: what the joints receive."""
    from plant.sensors import Sensors
    from robot_bus import protocol as p
    cmd = p.decode_command(p.encode_command(k, p.CommandMode.TRACK, (1 << p.N_AXES) - 1,
                                            q2d.tolist(), g.tolist(), q2d_dot.tolist()))
    wire = [p.decode_sensors(p.encode_sensors(k, 0, float(a), float(b), float(c)))
            for a, b, c in zip(sensors.q1_rad, sensors.q2_rad, sensors.tau_nm)]
    return (np.array(cmd.q2d_rad), np.array(cmd.gravity_nm), np.array(cmd.q2d_dot_rad_per_s),
            Sensors(np.array([w.q1_rad for w in wire]), np.array([w.q2_rad for w in wire]),
                    np.array([w.tau_nm for w in wire])))


def _wire_torque(k, tau_m, flags):
    """MOTOR_TORQUE(k) through the codec: what the plant applies."""
    from robot_bus import protocol as p
    return np.array([p.decode_motor_torque(p.encode_motor_torque(k, int(f), 0, float(t))).tau_m_nm
                     for t, f in zip(tau_m, flags)])


@dataclass(frozen=True)
class AxisSummary:
    """Step/move quality of one axis, from the trace (link position q2)."""

    axis: int                 # 1-based, as in the paper
    move_rad: float           # size of the last move (0: regulation only)
    overshoot_percent: float  # beyond the target, in % of the move
    settling_time_s: float    # from the move's start until |q2 - target| stays in 2 % of the move
    steady_state_error_rad: float  # mean q2d - q2 over the last 10 % of the run
    max_abs_error_rad: float


def summarize(trace: Trace, trajectory: Trajectory, settle_band: float = 0.02) -> list[AxisSummary]:
    t = trace.t_s
    q2 = trace["q2_rad"]
    q2d = trace["q2d_rad"]
    if t.size == 0:                      # no cycle recorded: nothing settled, nothing known
        return [AxisSummary(a + 1, 0.0, 0.0, math.inf, math.nan, math.inf)
                for a in range(q2.shape[1])]
    tail = max(1, t.size // 10)
    rows = []
    for axis in range(q2.shape[1]):
        moves = [m for m in trajectory.moves if axis in m.axes]
        err = q2d[:, axis] - q2[:, axis]
        sse = float(np.mean(err[-tail:]))
        if not moves:
            rows.append(AxisSummary(axis + 1, 0.0, 0.0, 0.0, sse, float(np.max(np.abs(err)))))
            continue
        last = moves[-1]
        target = last.target_rad[last.axes.index(axis)]
        start = trajectory.start_of(last)[last.axes.index(axis)]
        move = target - start
        after = t >= last.start_s
        if abs(move) < 1e-12 or not np.any(after):
            rows.append(AxisSummary(axis + 1, 0.0, 0.0, 0.0, sse, float(np.max(np.abs(err)))))
            continue
        signed = (q2[after, axis] - target) * math.copysign(1.0, move)
        overshoot = max(0.0, float(np.max(signed))) / abs(move) * 100.0
        outside = np.nonzero(np.abs(q2[after, axis] - target) > settle_band * abs(move))[0]
        t_after = t[after]
        if outside.size == 0:
            settling = 0.0
        elif outside[-1] + 1 < t_after.size:
            settling = float(t_after[outside[-1] + 1] - last.start_s)
        else:
            settling = math.inf
        rows.append(AxisSummary(axis + 1, float(move), overshoot, settling, sse,
                                float(np.max(np.abs(err)))))
    return rows


def format_summary(rows: Sequence[AxisSummary]) -> str:
    lines = [f"{'axis':>4} {'move_rad':>9} {'overshoot_%':>11} {'settling_s':>10} "
             f"{'ss_error_urad':>13} {'max_error_mrad':>14}"]
    for r in rows:
        settling = "never" if math.isinf(r.settling_time_s) else f"{r.settling_time_s:.3f}"
        lines.append(f"{r.axis:>4} {r.move_rad:>9.4f} {r.overshoot_percent:>11.2f} {settling:>10} "
                     f"{r.steady_state_error_rad * 1e6:>13.1f} {r.max_abs_error_rad * 1e3:>14.3f}")
    return "\n".join(lines)
