"""The sampled linear loop of one joint: continuous and discrete models, poles, frequency and step responses."""
from __future__ import annotations

import functools
import math

import numpy as np
import scipy.linalg
import scipy.optimize

from ..errors import ParameterError
from .types import DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains, JointPlantLinear, _check_inertia, _check_timing, _finite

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


