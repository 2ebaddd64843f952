"""Robust design: fixed gains over the whole inertia range (paper Fig. 7)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from ..errors import ParameterError
from .types import DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains, JointPlantLinear, _check_timing, _finite
from .linear import _zoh
from .stability import stability_conditions
from .design import bandwidth_hz_fn, design_state_feedback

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
    problem = _RobustProblem(plant, target, keep_passivity, int(n_inertia_points), T, Tf)
    starts, start_gains, start_zeta = _robust_starts(problem)
    best_x = _robust_optimize(problem, starts, int(max_evaluations))
    gains = _match_bandwidth(problem, problem.to_gains(best_x))
    zeta = problem.ev.worst_damping(np.array(gains.as_tuple()))
    bw_max = problem.bandwidth_at(gains, problem.m_hi)
    try:
        bw_min = problem.bandwidth_at(gains, problem.m_lo)
    except ParameterError:
        bw_min = math.nan
    _check_admissible(problem, gains)
    ev = problem.ev
    return RobustDesign(gains=gains, worst_damping_ratio=zeta, bandwidth_at_max_inertia_hz=bw_max,
                        bandwidth_at_min_inertia_hz=bw_min, evaluations=ev.count,
                        start_worst_damping_ratio=start_zeta, start_gains=start_gains,
                        keep_passivity=keep_passivity)


class _RobustProblem:
    """The robust design's search space: gains <-> unconstrained parameters x
    (kP = e^x0, kD = e^x1 - f_v, kT = k (e^x2 - 1), kS = x3 * M w_bw or kT d / k with
    keep_passivity), and the objective the optimizer minimizes."""

    def __init__(self, plant: JointPlantLinear, target_hz: float, keep_passivity: bool,
                 n_inertia_points: int, period_s: float, derivative_filter_s: float):
        self.plant, self.target, self.keep_passivity = plant, target_hz, keep_passivity
        self.T, self.Tf = period_s, derivative_filter_s
        self.k = plant.stiffness_nm_per_rad
        self.d = plant.damping_nms_per_rad
        fv = plant.viscous_friction_nms_per_rad
        self.alpha = plant.gravity_gradient_bound_nm_per_rad
        self.m_lo, self.m_hi = plant.link_inertia_min_kgm2, plant.link_inertia_max_kgm2
        masses = plant.inertia_samples(n_inertia_points)
        gammas = sorted({-self.alpha, 0.0, self.alpha})
        self.ev = _RobustEvaluator(plant, masses, gammas, period_s, derivative_filter_s,
                                   target_hz)
        self.fv_eff = fv if fv > 0 else 0.0
        self.w_bw = 2 * math.pi * target_hz
        self.M = plant.motor_inertia_kgm2 + self.m_hi
        self.s_scale = self.M * self.w_bw  # natural size of kD and kS (N m s/rad)

    def to_gains(self, x):
        k = self.k
        kp = math.exp(x[0])
        kd = math.exp(x[1]) - self.fv_eff
        kt = k * math.expm1(x[2])
        ks = kt * self.d / k if self.keep_passivity else x[3] * self.s_scale
        return np.array([kp, kd, kt, ks])

    def from_gains(self, g):
        k = self.k
        kp, kd, kt, ks = g
        kp = max(kp, 1e-6)
        kd_eff = max(kd + self.fv_eff, 1e-6)
        kt = max(kt, -0.95 * k)
        x = [math.log(kp), math.log(kd_eff), math.log1p(kt / k)]
        if not self.keep_passivity:
            x.append(ks / self.s_scale)
        return np.array(x)

    def objective(self, x):
        """-(worst damping) + 1e3 log(|H(f_bw)| sqrt(2) / |H(0)|)^2 + penalties (a dip
        below -3 dB before f_bw, the (24) margin, a broken (27))."""
        ev, k, alpha = self.ev, self.k, self.alpha
        ev.count += 1
        if not np.all(np.isfinite(x)) or np.any(np.abs(x[:3]) > 50):
            return 1e6
        g = self.to_gains(x)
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

    def bandwidth_at(self, gains, m):
        return bandwidth_hz_fn(self.plant, gains, m, period_s=self.T, derivative_filter_s=self.Tf)


def _robust_starts(problem: _RobustProblem):
    """Starting gains: pole placement at m_max and at the geometric-mean inertia, and a
    rigid-body PD with and without torque feedback; (starts, the m_max design, its worst
    damping ratio)."""
    plant, target, k, d = problem.plant, problem.target, problem.k, problem.d
    starts = []
    start_gains = None
    start_zeta = math.nan
    for m_design in (problem.m_hi, math.sqrt(problem.m_lo * problem.m_hi)):
        try:
            g0 = design_state_feedback(plant, target, m_design,
                                       keep_passivity=problem.keep_passivity,
                                       period_s=problem.T, derivative_filter_s=problem.Tf)
        except ParameterError:
            continue
        if m_design == problem.m_hi:
            start_gains = g0
            start_zeta = problem.ev.worst_damping(np.array(g0.as_tuple()))
        starts.append(np.array(g0.as_tuple()))
    # rigid-body PD: M s^2 + (kD + f_v) s + kP with omega ~ 1.3 w_bw, zeta 0.7
    # and the same with torque feedback kT = c k, kP and kD + f_v scaled by (1 + c)
    # (the low-frequency loop gain drops by 1 / (1 + c)), kS = c d
    M, w_pd = problem.M, 1.3 * problem.w_bw
    for c in (0.0, 1.0, 4.0):
        starts.append(np.array([(1 + c) * M * w_pd ** 2, (1 + c) * 1.4 * M * w_pd - problem.fv_eff,
                                c * k, c * d]))
    return starts, start_gains, start_zeta


def _robust_optimize(problem: _RobustProblem, starts, max_evaluations: int):
    """Nelder-Mead: a short run from every start, then restarts from the best while it
    still gains (shrinking the simplex); the best parameters x."""
    ev, objective = problem.ev, problem.objective
    xs = [problem.from_gains(g) for g in starts]
    fs = [objective(x) for x in xs]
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
    return best_x


def _match_bandwidth(problem: _RobustProblem, g_best) -> JointGains:
    """kP alone rescaled (1-D root find) so that the bandwidth at m_max is the request."""
    target, k, d, m_hi = problem.target, problem.k, problem.d, problem.m_hi

    def with_kp(scale_log):
        g = g_best.copy()
        g[0] *= math.exp(scale_log)
        if problem.keep_passivity:
            g[3] = g[2] * d / k
        return JointGains(*g)

    def bw_err(scale_log):
        try:
            return math.log(problem.bandwidth_at(with_kp(scale_log), m_hi) / target)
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
    return with_kp(scale_log)


def _check_admissible(problem: _RobustProblem, gains: JointGains) -> None:
    """(24), (27) and the spectral radius < 1 over the range (and (36) with
    keep_passivity), by stability_conditions; ParameterError naming the first failure."""
    report = stability_conditions(problem.plant, gains, period_s=problem.T,
                                  derivative_filter_s=problem.Tf)
    needed = ("(24)", "(27)", "linear-stability") + (("(36)",) if problem.keep_passivity else ())
    for cond in needed:
        if not report.holds(cond):
            bad = [r for r in report.rows_for(cond) if not r.passed][0]
            raise ParameterError(f"robust design for {problem.target:g} Hz found no admissible "
                                 f"gains: " + bad.describe())
