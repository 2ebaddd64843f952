"""Gain design and gain validation for one flexible joint (paper eqs. 5, 6, 24-36).

Everything here takes plain numbers: the controller side never imports the
plant.  Equation numbers refer to Albu-Schaeffer and Hirzinger (2001).

Per-joint linear model (linear part of eq. 5), link side, SI units::

    J q1_dd = tau_m - k (q1 - q2) - d (q1_d - q2_d) - f_v q1_d
    m q2_dd = k (q1 - q2) + d (q1_d - q2_d) - gamma (q2 - q2d)

J motor inertia seen at the link, k stiffness, d joint damping, f_v motor
viscous friction, m = m_ii link inertia in [m_min, m_max] and gamma the local
gravity gradient dg_i/dq2_i in [-alpha, +alpha] (alpha from eq. 12).

Law (eq. 6 / 14, linear part, g = 0 so q1d = q2d by eq. 17)::

    tau_m = kP (q1d - q1) - kD q1_dot_est - (kT/k) tau - (kS/k) tau_dot_est

with the measured torque tau = k (q1 - q2) (eq. 3, spring only).

Discrete loop (what the C kernel does): period T; at sample k the sensors
q1_k, tau_k are read and tau_m(k) is applied through a zero-order hold over
[t_k, t_k + T] (no extra delay).  Velocities come from a backward difference
followed by a first-order low-pass (backward Euler of s / (Tf s + 1))::

    v_k = a v_{k-1} + b (x_k - x_{k-1}),   a = Tf / (Tf + T),  b = 1 / (Tf + T)

for x = q1 and x = tau.  The closed-loop state is 8-dimensional:
[q1, q1_dot, q2, q2_dot, q1_{k-1}, v1_{k-1}, tau_{k-1}, vtau_{k-1}].

Definitions used everywhere in this module:

- bandwidth: the lowest frequency at which |q2/q2d| of the DISCRETE closed
  loop (gamma = 0 unless given) falls 3 dB below its DC gain;
- damping ratio of a discrete pole z: that of s = ln(z) / T (its s-plane
  equivalent), zeta = -Re(s) / |s|; "worst damping ratio" is the minimum over
  all eight discrete poles (poles at z = 0 count as zeta = 1).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np
import scipy.linalg
import scipy.optimize

from .errors import GainValidationError, ParameterError

DEFAULT_PERIOD_S = 1e-3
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


# --------------------------------------------------------------------------
# Continuous model


def _plant_matrices(plant: JointPlantLinear, m: float, gamma: float):
    """xp_dot = A xp + B tau_m + E q2d, xp = [q1, q1_dot, q2, q2_dot]."""
    J = plant.motor_inertia_kgm2
    k = plant.stiffness_nm_per_rad
    d = plant.damping_nms_per_rad
    fv = plant.viscous_friction_nms_per_rad
    A = np.array([
        [0.0, 1.0, 0.0, 0.0],
        [-k / J, -(d + fv) / J, k / J, d / J],
        [0.0, 0.0, 0.0, 1.0],
        [k / m, d / m, -(k + gamma) / m, -d / m],
    ])
    B = np.array([0.0, 1.0 / J, 0.0, 0.0])
    E = np.array([0.0, 0.0, 0.0, gamma / m])
    return A, B, E


def _state_feedback_row(gains: JointGains) -> np.ndarray:
    """Law (14) as u = -K xp + kP q2d: kP, kD, kT, kS map one-to-one onto K."""
    kp, kd, kt, ks = gains.as_tuple()
    return np.array([kp + kt, kd + ks, -kt, -ks])


def continuous_closed_loop_poles(plant: JointPlantLinear, gains: JointGains, link_inertia_kgm2=None,
                                 gravity_gradient: float = 0.0) -> np.ndarray:
    """Poles (rad/s, s-plane) of the continuous loop with ideal velocities."""
    m = _check_inertia(plant, link_inertia_kgm2)
    A, B, _ = _plant_matrices(plant, m, _finite("gravity_gradient", gravity_gradient))
    return np.linalg.eigvals(A - np.outer(B, _state_feedback_row(gains)))


def _char_poly_affine(plant: JointPlantLinear, m: float, gamma: float = 0.0):
    """Closed-loop characteristic polynomial, monic, as c = c_free + M g.

    c = [c3, c2, c1, c0] of s^4 + c3 s^3 + c2 s^2 + c1 s + c0 and
    g = [kP, kD, kT, kS].  Expanding det of the two-mass loop gives (times J m):
      s^3: J d + m (f_v + kD + d + kS)
      s^2: J (k + gamma) + d (f_v + kD) + m (kP + k + kT)
      s^1: (f_v + kD)(k + gamma) + d kP + (d + kS) gamma
      s^0: kP (k + gamma) + gamma (k + kT)
    """
    J = plant.motor_inertia_kgm2
    k = plant.stiffness_nm_per_rad
    d = plant.damping_nms_per_rad
    fv = plant.viscous_friction_nms_per_rad
    kg = k + gamma
    c_free = np.array([
        J * d + m * (fv + d),
        J * kg + d * fv + m * k,
        fv * kg + d * gamma,
        gamma * k,
    ])
    M = np.array([
        # kP      kD     kT      kS
        [0.0, m, 0.0, m],
        [m, d, m, 0.0],
        [d, kg, 0.0, gamma],
        [kg, 0.0, gamma, 0.0],
    ])
    jm = J * m
    return c_free / jm, M / jm


# --------------------------------------------------------------------------
# Discrete model


@functools.lru_cache(maxsize=256)
def _zoh(plant: JointPlantLinear, m: float, gamma: float, period_s: float):
    """ZOH discretization of the plant with inputs [tau_m, q2d]."""
    A, B, E = _plant_matrices(plant, m, gamma)
    aug = np.zeros((6, 6))
    aug[:4, :4] = A
    aug[:4, 4] = B
    aug[:4, 5] = E
    phi = scipy.linalg.expm(aug * period_s)
    Ad, Bd, Ed = phi[:4, :4], phi[:4, 4], phi[:4, 5]
    for arr in (Ad, Bd, Ed):
        arr.setflags(write=False)
    return Ad, Bd, Ed


def discrete_closed_loop_matrices(plant: JointPlantLinear, gains: JointGains, link_inertia_kgm2=None,
                                  period_s: float = DEFAULT_PERIOD_S,
                                  derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                                  gravity_gradient: float = 0.0):
    """(Phi, Gamma, C) of z_{k+1} = Phi z_k + Gamma q2d_k, q2_k = C z_k.

    z = [q1, q1_dot, q2, q2_dot, q1_{k-1}, v1_{k-1}, tau_{k-1}, vtau_{k-1}] at t_k
    (the last four are the filter memory before sample k).
    """
    m = _check_inertia(plant, link_inertia_kgm2)
    T, Tf = _check_timing(period_s, derivative_filter_s)
    gamma = _finite("gravity_gradient", gravity_gradient)
    k = plant.stiffness_nm_per_rad
    kp, kd, kt, ks = gains.as_tuple()
    Ad, Bd, Ed = _zoh(plant, m, gamma, T)
    a = Tf / (Tf + T)
    b = 1.0 / (Tf + T)

    e = np.eye(8)
    q1_row = e[0]
    tau_row = k * (e[0] - e[2])                    # eq. (3), sampled
    v1_row = a * e[5] + b * (q1_row - e[4])        # filtered q1_dot at sample k
    vt_row = a * e[7] + b * (tau_row - e[6])       # filtered tau_dot at sample k
    u_row = -kp * q1_row - kd * v1_row - (kt / k) * tau_row - (ks / k) * vt_row
    u_ref = kp                                     # kP q1d with q1d = q2d

    phi = np.zeros((8, 8))
    phi[:4, :4] = Ad
    phi[:4, :] += np.outer(Bd, u_row)
    phi[4] = q1_row
    phi[5] = v1_row
    phi[6] = tau_row
    phi[7] = vt_row
    gam = np.zeros(8)
    gam[:4] = Bd * u_ref + Ed
    c = e[2].copy()
    return phi, gam, c


def discrete_closed_loop_poles(plant: JointPlantLinear, gains: JointGains, link_inertia_kgm2=None,
                               period_s: float = DEFAULT_PERIOD_S,
                               derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                               gravity_gradient: float = 0.0) -> np.ndarray:
    """The eight z-plane poles of the sampled loop (plant ZOH + filters + law)."""
    phi, _, _ = discrete_closed_loop_matrices(plant, gains, link_inertia_kgm2, period_s,
                                              derivative_filter_s, gravity_gradient)
    return np.linalg.eigvals(phi)


def spectral_radius(plant: JointPlantLinear, gains: JointGains, link_inertia_kgm2=None, **kw) -> float:
    """max |z| over the discrete poles; < 1 means the sampled loop is stable."""
    return float(np.max(np.abs(discrete_closed_loop_poles(plant, gains, link_inertia_kgm2, **kw))))


def s_plane_equivalent(z_poles: np.ndarray, period_s: float) -> np.ndarray:
    """s = ln(z) / T for each discrete pole (z = 0 gives -inf)."""
    z = np.asarray(z_poles, dtype=complex)
    s = np.full(z.shape, -np.inf, dtype=complex)
    nz = np.abs(z) > 0
    s[nz] = np.log(z[nz]) / period_s
    return s


def damping_ratios(s_poles: np.ndarray) -> np.ndarray:
    """zeta = -Re(s) / |s|; 1 for poles at s = 0 or at -inf (z = 0)."""
    s = np.asarray(s_poles, dtype=complex)
    mag = np.abs(s)
    out = np.ones(s.shape)
    ok = np.isfinite(mag) & (mag > 0)
    out[ok] = -s.real[ok] / mag[ok]
    return out


def worst_damping_ratio(plant: JointPlantLinear, gains: JointGains, link_inertia_kgm2=None, *,
                        discrete: bool = True, period_s: float = DEFAULT_PERIOD_S,
                        derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                        gravity_gradient: float = 0.0) -> float:
    """Minimum damping ratio over the closed-loop poles (discrete: s-equivalents)."""
    if discrete:
        z = discrete_closed_loop_poles(plant, gains, link_inertia_kgm2, period_s, derivative_filter_s,
                                       gravity_gradient)
        s = s_plane_equivalent(z, period_s)
    else:
        s = continuous_closed_loop_poles(plant, gains, link_inertia_kgm2, gravity_gradient)
    return float(np.min(damping_ratios(s)))


# --------------------------------------------------------------------------
# Frequency and time response


def _freq_response(phi, gam, c, freqs_hz, period_s) -> np.ndarray:
    z = np.exp(2j * np.pi * np.asarray(freqs_hz, dtype=float) * period_s)
    mats = z[:, None, None] * np.eye(8)[None] - phi[None]
    x = np.linalg.solve(mats, np.broadcast_to(gam.astype(complex), (len(z), 8))[..., None])[..., 0]
    return x @ c


def frequency_response(plant: JointPlantLinear, gains: JointGains, freqs_hz, link_inertia_kgm2=None,
                       period_s: float = DEFAULT_PERIOD_S,
                       derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                       gravity_gradient: float = 0.0) -> np.ndarray:
    """Complex q2/q2d of the discrete loop at the given frequencies (Hz)."""
    phi, gam, c = discrete_closed_loop_matrices(plant, gains, link_inertia_kgm2, period_s,
                                                derivative_filter_s, gravity_gradient)
    return _freq_response(phi, gam, c, np.atleast_1d(freqs_hz), period_s)


def bandwidth_hz(plant: JointPlantLinear, gains: JointGains, link_inertia_kgm2=None,
                 period_s: float = DEFAULT_PERIOD_S,
                 derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                 gravity_gradient: float = 0.0, n_grid: int = 400) -> float:
    """-3 dB bandwidth (Hz) of |q2/q2d| of the DISCRETE closed loop.

    The lowest frequency where |H(e^{j w T})| drops to |H(1)| / sqrt(2).
    Raises ParameterError if the loop is unstable (no bandwidth then) or if
    |H| stays above -3 dB up to the Nyquist frequency.
    """
    T, _ = _check_timing(period_s, derivative_filter_s)
    phi, gam, c = discrete_closed_loop_matrices(plant, gains, link_inertia_kgm2, period_s,
                                                derivative_filter_s, gravity_gradient)
    rho = float(np.max(np.abs(np.linalg.eigvals(phi))))
    if rho >= 1.0:
        raise ParameterError(f"no bandwidth: discrete loop unstable (spectral radius {rho:.6g} >= 1)")
    dc = abs(c @ np.linalg.solve(np.eye(8) - phi, gam))
    if dc == 0 or not math.isfinite(dc):
        raise ParameterError(f"no bandwidth: DC gain of q2/q2d is {dc}")
    level = dc / math.sqrt(2.0)
    nyquist = 0.5 / T
    grid = np.geomspace(nyquist * 1e-6, nyquist, n_grid)
    mag = np.abs(_freq_response(phi, gam, c, grid, T))
    below = np.nonzero(mag < level)[0]
    if below.size == 0:
        raise ParameterError(f"no bandwidth: |q2/q2d| stays above -3 dB up to Nyquist ({nyquist:g} Hz)")
    i = int(below[0])
    if i == 0:
        return float(grid[0])

    def excess(f):
        return abs(_freq_response(phi, gam, c, [f], T)[0]) - level

    return float(scipy.optimize.brentq(excess, grid[i - 1], grid[i], xtol=1e-12, rtol=1e-10))


def step_response(plant: JointPlantLinear, gains: JointGains, link_inertia_kgm2=None,
                  duration_s: float = 1.0, period_s: float = DEFAULT_PERIOD_S,
                  derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                  gravity_gradient: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Linear discrete simulation of a unit step in q2d at t = 0 from rest.

    Returns (t_s, q2_rad) at the sample instants t_k = k T, k = 0..N.
    """
    T, _ = _check_timing(period_s, derivative_filter_s)
    phi, gam, c = discrete_closed_loop_matrices(plant, gains, link_inertia_kgm2, period_s,
                                                derivative_filter_s, gravity_gradient)
    n = int(round(_finite("duration_s", duration_s) / T))
    if n < 1:
        raise ParameterError(f"duration_s must cover at least one period, got {duration_s}")
    z = np.zeros(8)
    q2 = np.empty(n + 1)
    for i in range(n + 1):
        q2[i] = c @ z
        z = phi @ z + gam
    return np.arange(n + 1) * T, q2


def overshoot_fraction(q2: np.ndarray, final_value: float = 1.0) -> float:
    """(max q2 - final) / final for a step response; 0 if it never overshoots."""
    return max(0.0, (float(np.max(q2)) - final_value) / final_value)


def settling_time_s(t_s: np.ndarray, q2: np.ndarray, final_value: float = 1.0,
                    tolerance: float = 0.02) -> float:
    """First time after which |q2 - final| stays within tolerance * |final|."""
    outside = np.nonzero(np.abs(np.asarray(q2) - final_value) > tolerance * abs(final_value))[0]
    if outside.size == 0:
        return float(t_s[0])
    if outside[-1] == len(q2) - 1:
        return math.inf
    return float(t_s[outside[-1] + 1])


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


# --------------------------------------------------------------------------
# Design


def pattern_poles(pole_pattern: Sequence[tuple[float, float]], omega0_rad_s: float) -> np.ndarray:
    """Poles of a pattern of (relative natural frequency, damping ratio) pairs."""
    poles = []
    for w_rel, zeta in pole_pattern:
        w = w_rel * omega0_rad_s
        if not (w > 0 and 0 < zeta <= 1):
            raise ParameterError(f"pole pattern entry ({w_rel}, {zeta}) needs frequency > 0, 0 < zeta <= 1")
        im = w * math.sqrt(max(0.0, 1.0 - zeta * zeta))
        poles += [complex(-zeta * w, im), complex(-zeta * w, -im)]
    if len(poles) != 4:
        raise ParameterError(f"pole pattern must give 4 poles (two pairs), got {len(poles)}")
    return np.array(poles)


def _monic_coeffs(poles: np.ndarray) -> np.ndarray:
    c = np.real(np.poly(poles))
    return c[1:]  # [c3, c2, c1, c0]


def place_state_feedback_poles(plant: JointPlantLinear, poles_rad_s, link_inertia_kgm2=None,
                               gravity_gradient: float = 0.0) -> JointGains:
    """All four gains from four continuous poles (exact: the map is one-to-one).

    The characteristic polynomial is affine in (kP, kD, kT, kS), see
    _char_poly_affine, so matching its four coefficients is a 4x4 linear solve.
    """
    m = _check_inertia(plant, link_inertia_kgm2)
    poles = np.asarray(poles_rad_s, dtype=complex)
    if poles.shape != (4,):
        raise ParameterError(f"need 4 poles, got shape {poles.shape}")
    c_free, M = _char_poly_affine(plant, m, _finite("gravity_gradient", gravity_gradient))
    g = np.linalg.solve(M, _monic_coeffs(poles) - c_free)
    return JointGains(*g)


def place_passive_state_feedback(plant: JointPlantLinear, poles_rad_s, link_inertia_kgm2=None,
                                 gravity_gradient: float = 0.0) -> JointGains:
    """Three gains with kS = kT d / k (numerator of (36) vanishes), best match.

    Method: weighted least squares on the characteristic-polynomial
    coefficients.  With s = w0 sigma (w0 = geometric mean of |poles|) the
    coefficient c_i of s^i is compared as c_i / w0^(4-i), so all four
    residuals are dimensionless and of comparable size; since the
    coefficients are affine in (kP, kD, kT) this is a linear LS problem.
    """
    m = _check_inertia(plant, link_inertia_kgm2)
    poles = np.asarray(poles_rad_s, dtype=complex)
    k = plant.stiffness_nm_per_rad
    d = plant.damping_nms_per_rad
    c_free, M = _char_poly_affine(plant, m, _finite("gravity_gradient", gravity_gradient))
    # g = N h, h = (kP, kD, kT): kS = kT d / k
    N = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, 0, d / k]])
    w0 = float(np.exp(np.mean(np.log(np.abs(poles)))))
    scale = np.array([w0 ** -1, w0 ** -2, w0 ** -3, w0 ** -4])
    A = (M @ N) * scale[:, None]
    rhs = (_monic_coeffs(poles) - c_free) * scale
    h, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    return JointGains(h[0], h[1], h[2], h[2] * d / k)


def _pattern_bandwidth_rel(pole_pattern) -> float:
    """Continuous -3 dB bandwidth of c0 / P(s) for omega0 = 1 (rad/s)."""
    c = np.concatenate([[1.0], _monic_coeffs(pattern_poles(pole_pattern, 1.0))])
    f = lambda w: abs(c[-1] / np.polyval(c, 1j * w)) - 1 / math.sqrt(2)
    ws = np.geomspace(1e-3, 1e3, 2000)
    vals = np.array([f(w) for w in ws])
    i = int(np.nonzero(vals < 0)[0][0])
    return float(scipy.optimize.brentq(f, ws[i - 1], ws[i]))


def design_state_feedback(plant: JointPlantLinear, bandwidth_hz: float, link_inertia_kgm2=None, *,
                          keep_passivity: bool = False,
                          pole_pattern: Sequence[tuple[float, float]] = DEFAULT_POLE_PATTERN,
                          period_s: float = DEFAULT_PERIOD_S,
                          derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                          rel_tol: float = 1e-4) -> JointGains:
    """Pole placement on the continuous model at link_inertia (default m_max).

    The pattern (default two pairs: omega0 and 1.6 omega0, both zeta 0.7) is
    scaled by omega0, found by root finding so that the DISCRETE
    loop's -3 dB bandwidth equals bandwidth_hz.  Unconstrained: all four gains
    place the continuous poles exactly on the pattern.  keep_passivity: kS =
    kT d / k and (kP, kD, kT) from place_passive_state_feedback (the poles then
    only approximate the pattern).
    """
    target = _finite("bandwidth_hz", bandwidth_hz)
    if target <= 0:
        raise ParameterError(f"bandwidth_hz must be > 0, got {target}")
    m = _check_inertia(plant, link_inertia_kgm2)
    T, Tf = _check_timing(period_s, derivative_filter_s)
    if target >= 0.5 / T:
        raise ParameterError(f"bandwidth_hz {target:g} must be below Nyquist {0.5 / T:g} Hz")
    place = place_passive_state_feedback if keep_passivity else place_state_feedback_poles

    def gains_at(log_w0):
        return place(plant, pattern_poles(pole_pattern, math.exp(log_w0)), m)

    def err(log_w0):
        try:
            bw = bandwidth_hz_fn(plant, gains_at(log_w0), m, period_s=T, derivative_filter_s=Tf)
        except ParameterError:
            return math.inf  # unstable or no roll-off: treat as too fast
        return math.log(bw / target)

    w_guess = 2 * math.pi * target / _pattern_bandwidth_rel(pole_pattern)
    lo = hi = math.log(w_guess)
    e_lo = e_hi = err(lo)
    for _ in range(60):  # bracket: move the ends apart until the error changes sign
        if e_lo < 0 < e_hi:
            break
        if not e_lo < 0:
            lo -= 0.2
            e_lo = err(lo)
        if not e_hi > 0:
            hi += 0.2
            e_hi = err(hi)
    else:
        raise ParameterError(f"cannot bracket a design for {target:g} Hz")
    # shrink toward the crossing; inf (unstable) counts as positive
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        e_mid = err(mid)
        if e_mid < 0:
            lo, e_lo = mid, e_mid
        else:
            hi, e_hi = mid, e_mid
        if hi - lo < rel_tol * 1e-2:
            break
    gains = gains_at(lo)
    bw = bandwidth_hz_fn(plant, gains, m, period_s=T, derivative_filter_s=Tf)
    if abs(bw / target - 1) > 1e-3:
        raise ParameterError(
            f"bandwidth {target:g} Hz not reachable with this pattern at T = {T:g} s: scaling the "
            f"pattern reaches at most {bw:.4g} Hz before the discrete loop goes unstable or stops "
            f"rolling off (short by {100 * (1 - bw / target):.3g} %)")
    return gains


bandwidth_hz_fn = bandwidth_hz  # design_state_feedback's parameter shadows the function name


def _pd_kp_for_bandwidth(plant, kd, target, m, T, Tf):
    """kP of a PD (kD given) giving the discrete bandwidth target, or None."""
    def err(log_kp):
        try:
            return math.log(bandwidth_hz_fn(plant, JointGains(math.exp(log_kp), kd, 0.0, 0.0), m,
                                            period_s=T, derivative_filter_s=Tf) / target)
        except ParameterError:
            return math.inf
    xs = np.linspace(math.log(1e-2), math.log(1e7), 40)
    es = [err(x) for x in xs]
    for i in range(len(xs) - 1):
        if es[i] < 0 <= es[i + 1] and math.isfinite(es[i + 1]):
            return math.exp(scipy.optimize.brentq(err, xs[i], xs[i + 1], xtol=1e-10))
    return None


def _maximize_on_log_grid(score, xs: np.ndarray, failure: str):
    """Maximize ``score(x) -> (value, gains or None)`` over the grid ``xs``, then
    polish between the best point's neighbours; raises ParameterError(failure)
    when no grid point yields gains.  Returns (value, gains)."""
    scored = [score(x) for x in xs]
    i = int(np.argmax([v for v, _ in scored]))
    if scored[i][1] is None:
        raise ParameterError(failure)
    lo, hi = xs[max(i - 1, 0)], xs[min(i + 1, len(xs) - 1)]
    res = scipy.optimize.minimize_scalar(lambda x: -score(x)[0], bounds=(lo, hi), method="bounded",
                                         options={"xatol": 1e-3})
    value, gains = score(res.x)
    if gains is None or value < scored[i][0]:
        return scored[i]
    return value, gains


def design_pd(plant: JointPlantLinear, bandwidth_hz: float, link_inertia_kgm2=None, *,
              period_s: float = DEFAULT_PERIOD_S,
              derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S) -> JointGains:
    """PD (kT = kS = 0) with the requested discrete bandwidth and the best worst damping.

    For each kD, kP is solved so the bandwidth matches; kD is then chosen to
    maximize the worst damping ratio of the discrete poles (grid, then
    bounded scalar refinement in log kD).
    """
    target = _finite("bandwidth_hz", bandwidth_hz)
    if target <= 0:
        raise ParameterError(f"bandwidth_hz must be > 0, got {target}")
    m = _check_inertia(plant, link_inertia_kgm2)
    T, Tf = _check_timing(period_s, derivative_filter_s)

    def score(log_kd):
        kd = math.exp(log_kd)
        kp = _pd_kp_for_bandwidth(plant, kd, target, m, T, Tf)
        if kp is None:
            return -math.inf, None
        g = JointGains(kp, kd, 0.0, 0.0)
        return worst_damping_ratio(plant, g, m, period_s=T, derivative_filter_s=Tf), g

    _, gains = _maximize_on_log_grid(score, np.linspace(math.log(1e-1), math.log(1e5), 25),
                                     f"no PD reaches {target:g} Hz at T = {T:g} s")
    return gains


def pd_best_damped_bandwidth(plant: JointPlantLinear, min_damping_ratio: float, link_inertia_kgm2=None, *,
                             period_s: float = DEFAULT_PERIOD_S,
                             derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S
                             ) -> tuple[float, JointGains]:
    """Highest discrete bandwidth of a PD whose worst damping ratio >= min_damping_ratio.

    The worst damping ratio is not monotone in kP (at small kP the link mode
    is poorly damped too), so for each kD the damping is evaluated on a kP
    grid, the top of the feasible kP range is located by bisection and the
    bandwidth of that PD taken (bandwidth grows with kP); the result is
    maximized over kD (grid, then bounded refinement in log kD).
    """
    zmin = _finite("min_damping_ratio", min_damping_ratio)
    if not 0 < zmin < 1:
        raise ParameterError(f"min_damping_ratio must be in (0, 1), got {zmin}")
    m = _check_inertia(plant, link_inertia_kgm2)
    T, Tf = _check_timing(period_s, derivative_filter_s)
    log_kp_grid = np.linspace(math.log(1.0), math.log(1e7), 57)

    def zeta(log_kp, kd):
        g = JointGains(math.exp(log_kp), kd, 0.0, 0.0)
        return worst_damping_ratio(plant, g, m, period_s=T, derivative_filter_s=Tf)

    def best_at(log_kd):
        kd = math.exp(log_kd)
        ok = np.array([zeta(x, kd) >= zmin for x in log_kp_grid])
        idx = np.nonzero(ok)[0]
        if idx.size == 0:
            return 0.0, None
        i = int(idx[-1])
        lo = log_kp_grid[i]
        if i + 1 < len(log_kp_grid):
            hi = log_kp_grid[i + 1]
            for _ in range(40):  # bisection on the damping boundary
                mid = 0.5 * (lo + hi)
                if zeta(mid, kd) >= zmin:
                    lo = mid
                else:
                    hi = mid
        g = JointGains(math.exp(lo), kd, 0.0, 0.0)
        try:
            return bandwidth_hz_fn(plant, g, m, period_s=T, derivative_filter_s=Tf), g
        except ParameterError:
            return 0.0, None

    return _maximize_on_log_grid(best_at, np.linspace(math.log(1.0), math.log(1e5), 24),
                                 f"no PD reaches a worst damping ratio of {zmin:g}")


# --------------------------------------------------------------------------
# Reporting


def pole_table(plant: JointPlantLinear, gains: JointGains, n_points: int = 7, *,
               period_s: float = DEFAULT_PERIOD_S,
               derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
               gravity_gradient: float = 0.0) -> str:
    """Discrete closed-loop poles as (Hz, damping ratio) over the inertia range.

    Each pole z is shown by its s-plane equivalent ln(z)/T: natural
    frequency |s|/(2 pi) and damping ratio; one entry per conjugate pair.
    """
    T, Tf = _check_timing(period_s, derivative_filter_s)
    lines = [f"closed-loop poles, T = {T:g} s, Tf = {Tf:g} s, gamma = {gravity_gradient:+g} N m/rad "
             f"(f_n Hz / zeta of ln(z)/T)",
             f"{'m_ii kg m^2':>12} {'rho':>9}  poles"]
    for m in plant.inertia_samples(n_points):
        z = discrete_closed_loop_poles(plant, gains, m, T, Tf, gravity_gradient)
        s = s_plane_equivalent(z[z.imag >= -1e-12], T)
        zeta = damping_ratios(s)
        fn = np.abs(s) / (2 * math.pi)
        order = np.argsort(fn)
        cells = []
        for j in order:
            tag = "~" if abs(s[j].imag) > 1e-9 else " "
            cells.append(f"{fn[j]:8.3f}{tag}/{zeta[j]:+.3f}" if math.isfinite(fn[j]) else "     inf /+1.000")
        lines.append(f"{m:>12.5g} {np.max(np.abs(z)):>9.6f}  " + "  ".join(cells))
    lines.append("~ marks a complex pair")
    return "\n".join(lines)


# --------------------------------------------------------------------------
# Robust design: fixed gains over the whole inertia range (paper Fig. 7)


@dataclass(frozen=True)
class RobustDesign:
    """Result of design_robust_state_feedback.

    worst_damping_ratio: minimum damping ratio of the discrete poles (ln(z)/T)
    over the n_inertia_points inertia samples in [m_min, m_max] and gamma in
    {-alpha, 0, +alpha}; start_worst_damping_ratio: the same for the
    pole-placement design at m_max (design_state_feedback with the same
    keep_passivity), nan when that design does not exist.
    """

    gains: JointGains
    worst_damping_ratio: float
    bandwidth_at_max_inertia_hz: float
    bandwidth_at_min_inertia_hz: float
    evaluations: int
    start_worst_damping_ratio: float
    start_gains: JointGains | None = None
    keep_passivity: bool = False


# the robust design keeps kT >= -(1 - _KT_MARGIN) k: (24) with a margin, since
# kT -> -k cancels the spring torque in the motor loop
_KT_MARGIN = 0.1


class _RobustEvaluator:
    """Vectorized worst damping and bandwidth residual for many gain sets.

    The ZOH plant matrices per (inertia, gamma) do not depend on the gains, so
    the 8x8 loop matrices are formed as Phi = Phi0 + Bd u_row^T with u_row
    linear in the gains; one evaluation is one batched eigvals call plus a
    handful of 8x8 solves at m_max.
    """

    def __init__(self, plant, masses, gammas, T, Tf, target_hz):
        k = plant.stiffness_nm_per_rad
        self.T = T
        a = Tf / (Tf + T)
        b = 1.0 / (Tf + T)
        e = np.eye(8)
        q1_row = e[0]
        tau_row = k * (e[0] - e[2])
        v1_row = a * e[5] + b * (q1_row - e[4])
        vt_row = a * e[7] + b * (tau_row - e[6])
        # u_row = -U @ [kP, kD, kT, kS]
        self.U = np.stack([q1_row, v1_row, tau_row / k, vt_row / k], axis=1)
        pts = [(m, g) for m in masses for g in gammas]
        n = len(pts)
        self.phi0 = np.zeros((n, 8, 8))
        self.Bd = np.zeros((n, 8))
        self.Ed = np.zeros((n, 8))
        for i, (m, g) in enumerate(pts):
            Ad, Bd, Ed = _zoh(plant, float(m), float(g), T)
            self.phi0[i, :4, :4] = Ad
            self.phi0[i, 4] = q1_row
            self.phi0[i, 5] = v1_row
            self.phi0[i, 6] = tau_row
            self.phi0[i, 7] = vt_row
            self.Bd[i, :4] = Bd
            self.Ed[i, :4] = Ed
        # bandwidth point: m_max, gamma = 0 (appended separately)
        Ad, Bd, Ed = _zoh(plant, float(max(masses)), 0.0, T)
        self.bw_phi0 = self.phi0[0].copy()
        self.bw_phi0[:4, :4] = Ad
        self.bw_Bd = np.zeros(8)
        self.bw_Bd[:4] = Bd
        self.bw_Ed = np.zeros(8)
        self.bw_Ed[:4] = Ed
        # |H| must stay above -3 dB below the target and cross it there
        self.freqs = target_hz * np.array([0.0, 0.25, 0.5, 0.75, 1.0])
        self.z = np.exp(2j * np.pi * self.freqs * T)
        self.count = 0

    def worst_damping(self, g: np.ndarray) -> float:
        u_row = -(self.U @ g)
        phi = self.phi0.copy()
        phi[:, :4, :] += self.Bd[:, :4, None] * u_row[None, None, :]
        z = np.linalg.eigvals(phi).ravel()
        az = np.abs(z)
        if not np.all(np.isfinite(az)):
            return -1.0
        zeta = np.ones(z.shape)
        nz = az > 1e-300
        s = np.log(z[nz]) / self.T
        mag = np.abs(s)
        ok = mag > 0
        zz = np.ones(s.shape)
        zz[ok] = -s.real[ok] / mag[ok]
        zeta[nz] = zz
        return float(np.min(zeta))

    def magnitudes(self, g: np.ndarray) -> np.ndarray:
        """|q2/q2d| at m_max, gamma = 0 at 0, 0.25, 0.5, 0.75, 1 x target."""
        u_row = -(self.U @ g)
        phi = self.bw_phi0.copy()
        phi[:4, :] += np.outer(self.bw_Bd[:4], u_row)
        gam = self.bw_Bd * g[0] + self.bw_Ed
        mats = self.z[:, None, None] * np.eye(8)[None] - phi[None]
        try:
            x = np.linalg.solve(mats, np.broadcast_to(gam.astype(complex), (len(self.z), 8))[..., None])
        except np.linalg.LinAlgError:
            return np.full(len(self.z), np.nan)
        return np.abs(x[:, 2, 0])


def design_robust_state_feedback(plant: JointPlantLinear, bandwidth_hz: float, *,
                                 keep_passivity: bool = False, n_inertia_points: int = 9,
                                 period_s: float = DEFAULT_PERIOD_S,
                                 derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S,
                                 max_evaluations: int = 6000) -> RobustDesign:
    """Fixed gains that stay well damped over the whole link-inertia range.

    Why: law (6) runs with FIXED gains while m_ii varies with the pose (the
    paper's Fig. 7 shows fixed gains working "surprisingly well" over the
    range).  Pole placement at m_max (design_state_feedback) puts the poles on
    the pattern only there; at small m_ii the link mode moves up and loses
    almost all of its damping.  The torque feedback kT and the torque
    derivative feedback kS are what damp that mode, so they are chosen here for
    the whole range instead of for one inertia.

    What is optimized: maximize the worst damping ratio (discrete poles, via
    ln(z)/T) over n_inertia_points geometric samples of [m_min, m_max] times
    gamma in {-alpha, 0, +alpha}, subject to

    - the discrete -3 dB bandwidth of q2/q2d at m_max, gamma = 0, equal to
      bandwidth_hz (within 1 %; in practice 1e-6 after the final polish);
    - (24) kT > -k (enforced by the parametrization kT = k (e^x - 1)), (27)
      (kP > 0 by kP = e^x; alpha < k kP / (kP + kT + k) by penalty);
    - kD + f_v > 0 (kD = e^x - f_v: positive effective motor damping);
    - with keep_passivity, kS = kT d / k exactly, so (36) holds and only kP,
      kD, kT are free.

    Method (deterministic): starts are the pole-placement designs at m_max and
    at the geometric-mean inertia and a rigid-body PD; the best of them is
    improved by Nelder-Mead (restarted from its result while it still gains)
    on  -worst_damping + 1e3 log(|H(f_bw)| sqrt(2) / |H(0)|)^2 + penalties
    (|H| dipping below -3 dB before f_bw, broken (27) margin).  Finally kP
    alone is rescaled by a 1-D root find so that the true bandwidth
    (bandwidth_hz) equals the request, and the result is checked with
    stability_conditions (41 inertias, refined): (24), (27) and the spectral
    radius < 1 everywhere, plus (36) with keep_passivity.  ParameterError if
    no such gains are found.
    """
    target = _finite("bandwidth_hz", bandwidth_hz)
    if target <= 0:
        raise ParameterError(f"bandwidth_hz must be > 0, got {target}")
    T, Tf = _check_timing(period_s, derivative_filter_s)
    if target >= 0.5 / T:
        raise ParameterError(f"bandwidth_hz {target:g} must be below Nyquist {0.5 / T:g} Hz")
    if int(max_evaluations) < 10:
        raise ParameterError(f"max_evaluations must be >= 10, got {max_evaluations}")
    max_evaluations = int(max_evaluations)
    J = plant.motor_inertia_kgm2
    k = plant.stiffness_nm_per_rad
    d = plant.damping_nms_per_rad
    fv = plant.viscous_friction_nms_per_rad
    alpha = plant.gravity_gradient_bound_nm_per_rad
    m_lo, m_hi = plant.link_inertia_min_kgm2, plant.link_inertia_max_kgm2
    masses = plant.inertia_samples(int(n_inertia_points))
    gammas = sorted({-alpha, 0.0, alpha})
    ev = _RobustEvaluator(plant, masses, gammas, T, Tf, target)
    fv_eff = fv if fv > 0 else 0.0

    def to_gains(x):
        kp = math.exp(x[0])
        kd = math.exp(x[1]) - fv_eff
        kt = k * math.expm1(x[2])
        ks = kt * d / k if keep_passivity else x[3] * s_scale
        return np.array([kp, kd, kt, ks])

    def from_gains(g):
        kp, kd, kt, ks = g
        kp = max(kp, 1e-6)
        kd_eff = max(kd + fv_eff, 1e-6)
        kt = max(kt, -0.95 * k)
        x = [math.log(kp), math.log(kd_eff), math.log1p(kt / k)]
        if not keep_passivity:
            x.append(ks / s_scale)
        return np.array(x)

    w_bw = 2 * math.pi * target
    M = J + m_hi
    s_scale = M * w_bw  # natural size of kD and kS (N m s/rad)

    def objective(x):
        ev.count += 1
        if not np.all(np.isfinite(x)) or np.any(np.abs(x[:3]) > 50):
            return 1e6
        g = to_gains(x)
        zeta = ev.worst_damping(g)
        mag = ev.magnitudes(g)
        if not np.all(np.isfinite(mag)) or mag[0] <= 0:
            return 1e3
        level = mag[0] / math.sqrt(2.0)
        pen = 1e3 * math.log(mag[-1] / level) ** 2
        dips = np.maximum(0.0, 1.0 - mag[1:-1] / level)
        pen += 1e3 * float(np.sum(dips ** 2))
        pen += 1e3 * max(0.0, 1.0 - (1.0 + g[2] / k) / _KT_MARGIN) ** 2
        if alpha > 0:
            bound27 = k * g[0] / (g[0] + g[2] + k)
            pen += 1e3 * max(0.0, 1.0 - bound27 / (1.01 * alpha)) ** 2
        return -zeta + pen

    # --- starts
    starts = []
    start_gains = None
    start_zeta = math.nan
    for m_design in (m_hi, math.sqrt(m_lo * m_hi)):
        try:
            g0 = design_state_feedback(plant, target, m_design, keep_passivity=keep_passivity,
                                       period_s=T, derivative_filter_s=Tf)
        except ParameterError:
            continue
        if m_design == m_hi:
            start_gains = g0
            start_zeta = ev.worst_damping(np.array(g0.as_tuple()))
        starts.append(np.array(g0.as_tuple()))
    # rigid-body PD: M s^2 + (kD + f_v) s + kP with omega ~ 1.3 w_bw, zeta 0.7
    # and the same with torque feedback kT = c k, kP and kD + f_v scaled by (1 + c)
    # (the low-frequency loop gain drops by 1 / (1 + c)), kS = c d
    w_pd = 1.3 * w_bw
    for c in (0.0, 1.0, 4.0):
        starts.append(np.array([(1 + c) * M * w_pd ** 2, (1 + c) * 1.4 * M * w_pd - fv_eff,
                                c * k, c * d]))
    xs = [from_gains(g) for g in starts]
    fs = [objective(x) for x in xs]

    # --- Nelder-Mead: a short run from every start, then restarts from the best
    n_par = len(xs[0])

    def nelder_mead(x, f, budget, step):
        simplex = np.vstack([x] + [x + step * np.eye(n_par)[i] for i in range(n_par)])
        res = scipy.optimize.minimize(objective, x, method="Nelder-Mead",
                                      options={"initial_simplex": simplex, "maxfev": max(budget, 1),
                                               "xatol": 1e-6, "fatol": 1e-7, "adaptive": True})
        return (res.x, float(res.fun)) if res.fun < f else (x, f)

    per_start = max(n_par + 2, max_evaluations // (3 * len(xs)))
    runs = [nelder_mead(x, f, min(per_start, max_evaluations - ev.count), 0.3) for x, f in zip(xs, fs)]
    best_x, best_f = min(runs, key=lambda r: r[1])
    step = 0.3
    while max_evaluations - ev.count > n_par + 1:
        x, f = nelder_mead(best_x, best_f, max_evaluations - ev.count, step)
        gained = best_f - f
        best_x, best_f = x, f
        if gained < 1e-5:
            if step < 0.05:
                break
            step *= 0.3

    # --- polish the bandwidth exactly: rescale kP
    g_best = to_gains(best_x)

    def with_kp(scale_log):
        g = g_best.copy()
        g[0] *= math.exp(scale_log)
        if keep_passivity:
            g[3] = g[2] * d / k
        return JointGains(*g)

    def _bw_at(g, m):
        return bandwidth_hz_fn(plant, g, m, period_s=T, derivative_filter_s=Tf)

    def bw_err(scale_log):
        try:
            return math.log(_bw_at(with_kp(scale_log), m_hi) / target)
        except ParameterError:
            return math.nan


    e0 = bw_err(0.0)
    scale_log = 0.0
    if not math.isfinite(e0):
        raise ParameterError(f"robust design for {target:g} Hz: loop unstable at m_max")
    if abs(e0) > 1e-7:
        lo, hi, elo, ehi = 0.0, 0.0, e0, e0
        step = -0.02 if e0 > 0 else 0.02
        for _ in range(40):
            hi = lo + step
            ehi = bw_err(hi)
            if not math.isfinite(ehi):
                break
            if (ehi > 0) != (elo > 0):
                break
            lo, elo = hi, ehi
            step *= 1.5
        if not (math.isfinite(ehi) and (ehi > 0) != (elo > 0)):
            raise ParameterError(f"robust design: cannot match the bandwidth {target:g} Hz")
        scale_log = scipy.optimize.brentq(bw_err, min(lo, hi), max(lo, hi), xtol=1e-12)
    gains = with_kp(scale_log)
    zeta = ev.worst_damping(np.array(gains.as_tuple()))
    bw_max = _bw_at(gains, m_hi)
    try:
        bw_min = _bw_at(gains, m_lo)
    except ParameterError:
        bw_min = math.nan
    report = stability_conditions(plant, gains, period_s=T, derivative_filter_s=Tf)
    needed = ("(24)", "(27)", "linear-stability") + (("(36)",) if keep_passivity else ())
    for cond in needed:
        if not report.holds(cond):
            bad = [r for r in report.rows_for(cond) if not r.passed][0]
            raise ParameterError(f"robust design for {target:g} Hz found no admissible gains: "
                                 + bad.describe())
    return RobustDesign(gains=gains, worst_damping_ratio=zeta, bandwidth_at_max_inertia_hz=bw_max,
                        bandwidth_at_min_inertia_hz=bw_min, evaluations=ev.count,
                        start_worst_damping_ratio=start_zeta, start_gains=start_gains,
                        keep_passivity=keep_passivity)

