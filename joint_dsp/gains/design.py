"""Gain design by pole placement and for PD control, and the pole table report."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import scipy.linalg
import scipy.optimize

from ..errors import ParameterError
from .types import DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, DEFAULT_POLE_PATTERN, JointGains, JointPlantLinear, _check_inertia, _check_timing, _finite
from .linear import _char_poly_affine, bandwidth_hz, damping_ratios, discrete_closed_loop_poles, s_plane_equivalent, worst_damping_ratio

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


