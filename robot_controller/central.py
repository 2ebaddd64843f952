"""The robot controller's whole-arm terms: gravity g(q2d) and gain scheduling.

- ``CentralTerms.gravity_nm(q2d)``: g(q2d) of eq. (6), sent to every joint with
  its set-point; the joint kernel forms (K + K_T) K^-1 g(q2d) and q1d (17).
  ``CentralTerms.setpoint``: what COMMAND carries, with or without feed-forward
  (the planned velocity and the inverse dynamics in place of g).
- ``joint_plant_linear(model, axis)``: the per-joint linear model (eq. 5) the
  gain design needs, with the axis's inertia range m_ii(q) and alpha (12).
- ``GainSchedule``: variable gains on m_ii (Fig. 7).  Gains are designed at a
  grid of inertias and used piecewise constant: each design is validated over
  the inertia interval in which it is used, so a switch never selects gains
  unproven for the current inertia.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from joint_dsp.gains import (DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains,
                             JointPlantLinear, design_robust_state_feedback, validate_gains)
from robot_model import RobotModel

from .errors import RobotControllerError


class CentralTerms:
    """Model terms that need the whole arm, from the controller's own model."""

    def __init__(self, model: RobotModel):
        self.model = model

    def gravity_nm(self, q2d_rad: np.ndarray) -> np.ndarray:
        return self.model.gravity(q2d_rad)

    def setpoint(self, trajectory, t_s: float, feedforward: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What COMMAND carries for ``t_s``: (q2d, feed-forward link torque, q2d_dot).
        Without feed-forward the paper's law: g(q2d) and no velocity.  With it, the
        torque the planned motion needs (inverse dynamics of the controller's model)
        and the planned velocity."""
        if not feedforward:
            q2d = trajectory.sample(t_s)
            return q2d, self.model.gravity(q2d), np.zeros(q2d.size)
        q2d, v, a = trajectory.sample_derivatives(t_s)
        return q2d, self.model.inverse_dynamics(q2d, v, a), v

    def link_inertia_kgm2(self, q2_rad: np.ndarray) -> np.ndarray:
        """Diagonal m_ii(q) of the mass matrix, what the gain schedule follows."""
        return np.diag(self.model.mass_matrix(q2_rad)).copy()


def joint_plant_linear(model: RobotModel, axis: int,
                       inertia_range_kgm2: tuple[float, float] | None = None) -> JointPlantLinear:
    """Per-joint linear model of axis ``axis`` (0-based) of ``model``."""
    drive = model.drives[axis]
    m_min, m_max = inertia_range_kgm2 or model.inertia_range(axis)
    return JointPlantLinear(
        motor_inertia_kgm2=drive.motor_inertia_kgm2,
        stiffness_nm_per_rad=drive.stiffness_nm_per_rad,
        damping_nms_per_rad=drive.damping_nms_per_rad,
        viscous_friction_nms_per_rad=drive.viscous_friction_nms_per_rad,
        link_inertia_min_kgm2=m_min,
        link_inertia_max_kgm2=m_max,
        gravity_gradient_bound_nm_per_rad=model.gravity_gradient_bound(),
    )


@dataclass(frozen=True)
class GainSchedule:
    """Piecewise-constant gains over link inertia; entry i is used on [edges[i], edges[i+1]]."""

    edges_kgm2: tuple[float, ...]
    gains: tuple[JointGains, ...]

    def __post_init__(self):
        if len(self.edges_kgm2) != len(self.gains) + 1 or not self.gains:
            raise RobotControllerError("GainSchedule needs len(edges) == len(gains) + 1 >= 2")
        if any(b <= a for a, b in zip(self.edges_kgm2, self.edges_kgm2[1:])):
            raise RobotControllerError(f"GainSchedule edges must increase: {self.edges_kgm2}")

    def index_at(self, link_inertia_kgm2: float) -> int:
        i = int(np.searchsorted(self.edges_kgm2, link_inertia_kgm2, side="right")) - 1
        return min(max(i, 0), len(self.gains) - 1)

    def gains_at(self, link_inertia_kgm2: float) -> JointGains:
        return self.gains[self.index_at(link_inertia_kgm2)]

    @classmethod
    def design(cls, plant: JointPlantLinear, bandwidth_hz_at: Callable[[float], float],
               n_intervals: int = 6, *, keep_passivity: bool = False,
               strict_passivity: bool = False, period_s: float = DEFAULT_PERIOD_S,
               derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S) -> "GainSchedule":
        """Gains for each of ``n_intervals`` geometric inertia intervals.

        Each interval gets the robust design over its own inertia span (max-min
        damping, bandwidth ``bandwidth_hz_at(m)`` at the interval's largest
        inertia) and is validated (linear stability, (24), (27) and, with
        strict_passivity, (36)) over that whole interval.
        """
        lo, hi = plant.link_inertia_min_kgm2, plant.link_inertia_max_kgm2
        if not hi > lo:
            raise RobotControllerError(f"a schedule needs an inertia range, got [{lo}, {hi}] kg m^2")
        edges = np.geomspace(lo, hi, n_intervals + 1)
        gains = []
        for a, b in zip(edges, edges[1:]):
            interval = replace(plant, link_inertia_min_kgm2=float(a), link_inertia_max_kgm2=float(b))
            bw = float(bandwidth_hz_at(float(b)))
            if not math.isfinite(bw) or bw <= 0:
                raise RobotControllerError(f"bandwidth_hz_at({b:.4g}) = {bw}: must be > 0")
            g = design_robust_state_feedback(interval, bw, keep_passivity=keep_passivity,
                                             period_s=period_s,
                                             derivative_filter_s=derivative_filter_s).gains
            validate_gains(interval, g, strict_passivity=strict_passivity, period_s=period_s,
                           derivative_filter_s=derivative_filter_s)
            gains.append(g)
        return cls(tuple(float(e) for e in edges), tuple(gains))


@dataclass(frozen=True)
class GainUpload:
    """One scheduled gain change: uploaded from cycle ``request_cycle``, run from
    ``apply_cycle`` (the COMMAND the joint switches on)."""

    request_cycle: int
    apply_cycle: int
    axis: int                      # 0-based
    index: int                     # into the axis's GainSchedule.gains
    gains: JointGains
    inertia_interval_kgm2: tuple[float, float]


class ScheduledGains:
    """When the robot controller uploads scheduled gains, decided on the planned set-points.

    An upload takes ``upload_cycles`` cycles (one SDO step per cycle) before the joint
    runs the new gains, so at cycle k the controller looks at q2d(k + upload_cycles):
    when the schedule's interval for m_ii(q2d) there differs from the one last uploaded
    (and the axis has no upload in flight), it starts one, and the joint switches on
    COMMAND(k + upload_cycles), the cycle the set-point crosses the edge.  Both the bus
    master and the single-process loop follow this, so their runs are the same cycle
    for cycle.  ``sample(t_s)`` is the trajectory, ``link_inertia_kgm2(q)`` m_ii(q).
    """

    def __init__(self, schedules: dict[int, GainSchedule], sample: Callable[[float], np.ndarray],
                 link_inertia_kgm2: Callable[[np.ndarray], np.ndarray], period_s: float,
                 upload_cycles: int):
        if upload_cycles < 0:
            raise RobotControllerError(f"upload_cycles = {upload_cycles}: must be >= 0")
        self.schedules = dict(schedules)
        self._sample, self._inertia = sample, link_inertia_kgm2
        self.period_s, self.upload_cycles = period_s, int(upload_cycles)
        m0 = self._inertia(self._sample(0.0))
        self._target = {a: s.index_at(float(m0[a])) for a, s in self.schedules.items()}
        self._busy_until = {a: -1 for a in self.schedules}

        self._initial = {a: self._upload(0, 0, a, i) for a, i in self._target.items()}

    def initial(self, axis: int) -> GainUpload:
        """What axis ``axis`` starts with: the start-up upload, for q2d(0)."""
        return self._initial[axis]

    def _upload(self, request: int, apply: int, axis: int, index: int) -> GainUpload:
        s = self.schedules[axis]
        return GainUpload(request, apply, axis, index, s.gains[index],
                          (s.edges_kgm2[index], s.edges_kgm2[index + 1]))

    def due(self, cycle: int) -> list[GainUpload]:
        """The uploads to start at ``cycle`` (called once per cycle, in order)."""
        if not self.schedules:
            return []
        ahead = cycle + self.upload_cycles
        m = self._inertia(self._sample(ahead * self.period_s))
        out = []
        for axis, schedule in self.schedules.items():
            index = schedule.index_at(float(m[axis]))
            if index != self._target[axis] and cycle > self._busy_until[axis]:
                self._target[axis] = index
                self._busy_until[axis] = ahead
                out.append(self._upload(cycle, ahead, axis, index))
        return out


def gains_to_dict(gains: JointGains) -> dict[str, float]:
    return {"kp_nm_per_rad": gains.kp_nm_per_rad, "kd_nms_per_rad": gains.kd_nms_per_rad,
            "kt_nm_per_rad": gains.kt_nm_per_rad, "ks_nms_per_rad": gains.ks_nms_per_rad}


def gains_from_dict(entry: dict, source: str) -> JointGains:
    keys = ("kp_nm_per_rad", "kd_nms_per_rad", "kt_nm_per_rad", "ks_nms_per_rad")
    missing = [k for k in keys if k not in entry]
    unknown = [k for k in entry if k not in keys]
    if missing or unknown:
        raise RobotControllerError(f"{source}: gains need exactly {keys}; missing {missing}, "
                                   f"unknown {unknown}")
    values = []
    for k in keys:
        v = entry[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RobotControllerError(f"{source}: {k} = {v!r} must be a finite number")
        values.append(float(v))
    return JointGains(*values)

