"""Gain and plant types, the checks every other module shares."""


from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from robot_bus.frames import CYCLE_PERIOD_S

from ..errors import ParameterError

DEFAULT_PERIOD_S = CYCLE_PERIOD_S      # the law is sampled once a bus cycle
DEFAULT_DERIVATIVE_FILTER_S = 5e-4

# Default closed-loop pole pattern: two complex pairs given as
# (natural frequency relative to omega0, damping ratio).  Distinct (repeated
# poles are ill-conditioned), damping 0.7; the second pair is faster so the
# slow pair dominates q2/q2d.  Of the patterns tried on Table 1 axis 2 this
# one keeps fixed gains stable over the widest inertia range.
DEFAULT_POLE_PATTERN: tuple[tuple[float, float], ...] = ((1.0, 0.7), (1.6, 0.7))


# --------------------------------------------------------------------------
# Data


def _finite(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(x):
        raise ParameterError(f"{name} must be finite, got {x}")
    return x


@dataclass(frozen=True)
class JointGains:
    """Gains of law (6) in physical units, as in the paper.

    tau_m = kP (q1d - q1) - kD q1_dot - (kT / k) tau - (kS / k) tau_dot, so
    kT (N m/rad) and kS (N m s/rad) have the units of k and d.
    """

    kp_nm_per_rad: float
    kd_nms_per_rad: float
    kt_nm_per_rad: float
    ks_nms_per_rad: float

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, _finite(f.name, getattr(self, f.name)))

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.kp_nm_per_rad, self.kd_nms_per_rad, self.kt_nm_per_rad, self.ks_nms_per_rad)


@dataclass(frozen=True)
class JointPlantLinear:
    """What the analysis needs about one axis (linear part of eq. 5)."""

    motor_inertia_kgm2: float
    stiffness_nm_per_rad: float
    damping_nms_per_rad: float
    viscous_friction_nms_per_rad: float
    link_inertia_min_kgm2: float
    link_inertia_max_kgm2: float
    gravity_gradient_bound_nm_per_rad: float  # alpha, eq. (12)

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, _finite(f.name, getattr(self, f.name)))
        if self.motor_inertia_kgm2 <= 0:
            raise ParameterError(f"motor_inertia_kgm2 must be > 0, got {self.motor_inertia_kgm2}")
        if self.stiffness_nm_per_rad <= 0:
            raise ParameterError(f"stiffness_nm_per_rad must be > 0, got {self.stiffness_nm_per_rad}")
        if self.damping_nms_per_rad < 0:
            raise ParameterError(f"damping_nms_per_rad must be >= 0, got {self.damping_nms_per_rad}")
        if self.viscous_friction_nms_per_rad < 0:
            raise ParameterError(
                f"viscous_friction_nms_per_rad must be >= 0, got {self.viscous_friction_nms_per_rad}")
        if not 0 < self.link_inertia_min_kgm2 <= self.link_inertia_max_kgm2:
            raise ParameterError(
                "need 0 < link_inertia_min_kgm2 <= link_inertia_max_kgm2, got "
                f"{self.link_inertia_min_kgm2} and {self.link_inertia_max_kgm2}")
        if self.gravity_gradient_bound_nm_per_rad < 0:
            raise ParameterError(
                f"gravity_gradient_bound_nm_per_rad must be >= 0, got {self.gravity_gradient_bound_nm_per_rad}")

    def within(self, lo_kgm2: float, hi_kgm2: float) -> "JointPlantLinear | None":
        """This axis over the link-inertia interval [lo, hi] clipped to its own range (NaN:
        its own bound), where scheduled gains are proven; None if nothing is left."""
        lo = self.link_inertia_min_kgm2 if math.isnan(lo_kgm2) else max(lo_kgm2,
                                                                         self.link_inertia_min_kgm2)
        hi = self.link_inertia_max_kgm2 if math.isnan(hi_kgm2) else min(hi_kgm2,
                                                                         self.link_inertia_max_kgm2)
        if not lo <= hi:
            return None
        return replace(self, link_inertia_min_kgm2=lo, link_inertia_max_kgm2=hi)

    def inertia_samples(self, n_points: int) -> np.ndarray:
        """n_points link inertias, geometric spacing, both ends included."""
        lo, hi = self.link_inertia_min_kgm2, self.link_inertia_max_kgm2
        if n_points < 2 or lo == hi:
            return np.array([hi]) if lo == hi else np.array([lo, hi])
        # geometric: frequencies scale with 1/sqrt(m), so this spaces them evenly
        return np.geomspace(lo, hi, n_points)


def _check_timing(period_s: float, derivative_filter_s: float) -> tuple[float, float]:
    period_s = _finite("period_s", period_s)
    derivative_filter_s = _finite("derivative_filter_s", derivative_filter_s)
    if period_s <= 0:
        raise ParameterError(f"period_s must be > 0, got {period_s}")
    if derivative_filter_s < 0:
        raise ParameterError(f"derivative_filter_s must be >= 0, got {derivative_filter_s}")
    return period_s, derivative_filter_s


def _check_inertia(plant: JointPlantLinear, link_inertia_kgm2) -> float:
    if link_inertia_kgm2 is None:
        return plant.link_inertia_max_kgm2
    m = _finite("link_inertia_kgm2", link_inertia_kgm2)
    if m <= 0:
        raise ParameterError(f"link_inertia_kgm2 must be > 0, got {m}")
    return m


