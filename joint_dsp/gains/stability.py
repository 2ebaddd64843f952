"""The paper's stability conditions (24), (27), (36), and gain validation."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from ..errors import GainValidationError, ParameterError
from .types import DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains, JointPlantLinear, _check_timing
from .linear import spectral_radius

# --------------------------------------------------------------------------
# Stability conditions


@dataclass(frozen=True)
class StabilityCondition:
    """One row: holds when value `sense` bound ('<' or '>'), margin > 0.

    margin = bound - value for '<', value - bound for '>' (same unit as value);
    relative_margin = margin / |bound| (or +-inf / 0 when bound = 0).
    """

    condition: str          # "(24)", "(27)", "(36)", "linear-stability"
    label: str              # what is compared, e.g. "alpha < k kP / (kP + kT + k)"
    value: float
    bound: float
    sense: str
    unit: str = ""
    where: str = ""         # e.g. worst inertia for linear-stability

    @property
    def margin(self) -> float:
        if math.isnan(self.value) or math.isnan(self.bound):
            return -math.inf
        return self.bound - self.value if self.sense == "<" else self.value - self.bound

    @property
    def relative_margin(self) -> float:
        mg = self.margin
        if self.bound != 0 and math.isfinite(self.bound):
            return mg / abs(self.bound)
        return 0.0 if mg == 0 else math.copysign(math.inf, mg)

    @property
    def passed(self) -> bool:
        return self.margin > 0

    def describe(self) -> str:
        u = f" {self.unit}" if self.unit else ""
        w = f" at {self.where}" if self.where else ""
        return (f"condition {self.condition} {self.label}: value {self.value:.6g}{u}, bound "
                f"{self.bound:.6g}{u}, margin {self.margin:.6g}{u} ({100 * self.relative_margin:.3g} %){w}")


@dataclass(frozen=True)
class StabilityReport:
    rows: tuple[StabilityCondition, ...]
    worst_link_inertia_kgm2: float
    worst_gravity_gradient_nm_per_rad: float
    worst_spectral_radius: float
    period_s: float
    derivative_filter_s: float

    def rows_for(self, condition: str) -> tuple[StabilityCondition, ...]:
        return tuple(r for r in self.rows if r.condition == condition)

    def holds(self, condition: str) -> bool:
        return all(r.passed for r in self.rows_for(condition))

    @property
    def globally_stable_proven(self) -> bool:
        """(24), (27) and (36) all hold: the paper's sufficient conditions."""
        return all(self.holds(c) for c in ("(24)", "(27)", "(36)"))

    @property
    def linearly_stable(self) -> bool:
        return self.holds("linear-stability")

    def format(self) -> str:
        head = f"{'condition':<17} {'compared':<36} {'value':>12} {'bound':>12} {'margin':>12} {'rel.':>9}  ok"
        lines = [head, "-" * len(head)]
        for r in self.rows:
            lines.append(f"{r.condition:<17} {r.label:<36} {r.value:>12.5g} {r.bound:>12.5g} "
                         f"{r.margin:>12.5g} {100 * r.relative_margin:>8.3g}%  {'pass' if r.passed else 'FAIL'}")
        lines.append(f"worst spectral radius {self.worst_spectral_radius:.6f} at m_ii = "
                     f"{self.worst_link_inertia_kgm2:.5g} kg m^2, gamma = "
                     f"{self.worst_gravity_gradient_nm_per_rad:+.5g} N m/rad "
                     f"(T = {self.period_s:g} s, Tf = {self.derivative_filter_s:g} s)")
        lines.append(f"globally stable proven ((24), (27), (36)): {self.globally_stable_proven}")
        return "\n".join(lines)


def passivity_bound_kd(plant: JointPlantLinear, gains: JointGains) -> float:
    """Right-hand side of (36): (kS k - kT d)^2 / (4 k d (k + kT)), N m s/rad."""
    k = plant.stiffness_nm_per_rad
    d = plant.damping_nms_per_rad
    kt, ks = gains.kt_nm_per_rad, gains.ks_nms_per_rad
    num = (ks * k - kt * d) ** 2
    den = 4.0 * k * d * (k + kt)
    if den > 0:
        return num / den
    # d = 0 (or (24) broken): only a vanishing numerator can satisfy (36)
    return 0.0 if num == 0 and k + kt > 0 else math.inf


def worst_spectral_radius(plant: JointPlantLinear, gains: JointGains, *,
                          period_s: float = DEFAULT_PERIOD_S,
                          derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                          n_inertia_points: int = 41, refine: bool = True) -> tuple[float, float, float]:
    """(rho, m_ii, gamma): max spectral radius over the inertia range and gamma in {-a, 0, a}."""
    alpha = plant.gravity_gradient_bound_nm_per_rad
    gammas = sorted({-alpha, 0.0, alpha})
    masses = plant.inertia_samples(n_inertia_points)
    best = (-1.0, masses[-1], 0.0)
    grid = {}
    for g in gammas:
        rhos = np.array([spectral_radius(plant, gains, m, period_s=period_s,
                                         derivative_filter_s=derivative_filter_s, gravity_gradient=g)
                         for m in masses])
        grid[g] = rhos
        i = int(np.argmax(rhos))
        if rhos[i] > best[0]:
            best = (float(rhos[i]), float(masses[i]), g)
    if refine and len(masses) > 2:
        # the worst point may sit between samples: polish it locally
        g = best[2]
        i = int(np.argmin(np.abs(masses - best[1])))
        lo, hi = masses[max(i - 1, 0)], masses[min(i + 1, len(masses) - 1)]
        res = scipy.optimize.minimize_scalar(
            lambda lm: -spectral_radius(plant, gains, math.exp(lm), period_s=period_s,
                                        derivative_filter_s=derivative_filter_s, gravity_gradient=g),
            bounds=(math.log(lo), math.log(hi)), method="bounded", options={"xatol": 1e-4})
        if -res.fun > best[0]:
            best = (float(-res.fun), float(math.exp(res.x)), g)
    return best


def stability_conditions(plant: JointPlantLinear, gains: JointGains, *,
                         period_s: float = DEFAULT_PERIOD_S,
                         derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                         n_inertia_points: int = 41) -> StabilityReport:
    """Margins of (24), (27), (36) and of the discrete loop over the inertia range.

    (36) is evaluated with kD_eff = kD + f_v: the motor viscous friction acts
    like extra kD (paper section 5, friction is dissipative).
    """
    if not isinstance(plant, JointPlantLinear) or not isinstance(gains, JointGains):
        raise ParameterError("stability_conditions needs a JointPlantLinear and a JointGains")
    period_s, derivative_filter_s = _check_timing(period_s, derivative_filter_s)
    k = plant.stiffness_nm_per_rad
    fv = plant.viscous_friction_nms_per_rad
    alpha = plant.gravity_gradient_bound_nm_per_rad
    kp, kd, kt, ks = gains.as_tuple()

    den27 = kp + kt + k
    bound27b = k * kp / den27 if den27 > 0 else math.nan   # (27b) meaningless without (24)/kP > 0
    rows = [
        StabilityCondition("(24)", "kT > -k", kt, -k, ">", "N m/rad"),
        StabilityCondition("(27)", "alpha < k", alpha, k, "<", "N m/rad"),
        StabilityCondition("(27)", "kP > 0", kp, 0.0, ">", "N m/rad"),
        StabilityCondition("(27)", "alpha < k kP / (kP + kT + k)", alpha, bound27b, "<", "N m/rad"),
        StabilityCondition("(36)", "kD + f_v > (kS k - kT d)^2/(4kd(k+kT))",
                           kd + fv, passivity_bound_kd(plant, gains), ">", "N m s/rad"),
    ]
    rho, m_worst, g_worst = worst_spectral_radius(plant, gains, period_s=period_s,
                                                  derivative_filter_s=derivative_filter_s,
                                                  n_inertia_points=n_inertia_points)
    rows.append(StabilityCondition("linear-stability", "spectral radius < 1", rho, 1.0, "<", "",
                                   where=f"m_ii = {m_worst:.5g} kg m^2, gamma = {g_worst:+.5g} N m/rad"))
    return StabilityReport(tuple(rows), m_worst, g_worst, rho, period_s, derivative_filter_s)


def validate_gains(plant: JointPlantLinear, gains: JointGains, *, strict_passivity: bool = False,
                   period_s: float = DEFAULT_PERIOD_S,
                   derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                   n_inertia_points: int = 41) -> StabilityReport:
    """Report every margin; raise GainValidationError on a refusal.

    Always refused: (24) or (27) broken, or the discrete loop unstable somewhere
    in [m_min, m_max] x {-alpha, 0, +alpha} ("linear-stability").  With
    strict_passivity, also (36).  Checked in that order, so the first broken
    sufficient condition is named even when it also destabilizes the loop.
    Non-finite or ill-typed inputs raise ParameterError.
    """
    if not isinstance(plant, JointPlantLinear) or not isinstance(gains, JointGains):
        raise ParameterError("validate_gains needs a JointPlantLinear and a JointGains")
    report = stability_conditions(plant, gains, period_s=period_s, derivative_filter_s=derivative_filter_s,
                                  n_inertia_points=n_inertia_points)
    order = ["(24)", "(27)", "linear-stability"] + (["(36)"] if strict_passivity else [])
    for cond in order:
        for row in report.rows_for(cond):
            if not row.passed:
                if cond == "linear-stability":
                    msg = (f"gains refused: discrete closed loop unstable, spectral radius "
                           f"{row.value:.6g} >= 1 at {row.where} (margin {row.margin:.6g}); "
                           f"T = {period_s:g} s, Tf = {derivative_filter_s:g} s")
                else:
                    msg = "gains refused: " + row.describe()
                raise GainValidationError(msg, cond, row.margin)
    return report


