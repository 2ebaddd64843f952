"""Whole-arm stability of a set of joint gains: the coupled 7-axis loop
(``joint_dsp.gains.arm``) about configurations that cover every axis's inertia range
and the couplings between axes.

The per-joint check (``validate_gains``) sees one joint with its own m_ii and
gravity gradient; the link inertia's off-diagonal terms (m24 on the lwr7, largest
with the elbow stretched) can make gains it accepts unstable on the arm.  Search:

1. a grid over q2..q(n-1) at ``GRID_POINTS`` values each, spread over 95 % of the
   joint range (q1 turns the arm about gravity and changes neither M nor dg/dq;
   the last axis moves only the flange, held at 0);
2. from the ``REFINE_STARTS`` worst grid points, a Nelder-Mead search over the same
   axes for the largest spectral radius, kept inside the limits; and the same from the
   least damped grid points for the lowest damping ratio of an oscillating link mode.

The result names the worst configuration, its spectral radius (< 1: stable) and the
axes that move in its slowest mode (each one's share of the mode's link motion), and
the same for the least damped mode.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.optimize

from joint_dsp.gains import DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains
from joint_dsp.gains.arm import arm_closed_loop_matrix, arm_modes, arm_worst_damping

from .central import joint_plant_linear

GRID_POINTS = 4
REFINE_STARTS = 3
RANGE_USED = 0.95
MODE_AXIS_SHARE = 0.15        # an axis "moves in the mode" with at least this share


@dataclass(frozen=True)
class ArmReport:
    spectral_radius: float
    configuration_rad: tuple[float, ...]
    mode_shares: tuple[float, ...]       # per axis, sum 1
    configurations: int                  # evaluated
    # the lowest damping ratio of an oscillating link mode (searched for as the radius
    # is), where, which axes
    damping_ratio: float = 1.0
    damping_configuration_rad: tuple[float, ...] = ()
    damping_shares: tuple[float, ...] = ()

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    @property
    def mode_axes(self) -> list[int]:
        """1-based axes that move in the worst mode, largest share first."""
        return _axes(self.mode_shares)

    def instability(self) -> str:
        """One line naming what makes the gains unstable on the arm."""
        q = ", ".join(f"{math.degrees(v):.0f}" for v in self.configuration_rad)
        axes = ", ".join(f"{a} ({self.mode_shares[a - 1]:.0%})" for a in self.mode_axes)
        return (f"unstable on the coupled arm: spectral radius {self.spectral_radius:.4f} "
                f"(>= 1) at q = [{q}] deg, in a mode of axes {axes}")

    def format(self) -> str:
        q = ", ".join(f"{math.degrees(v):.0f}" for v in self.configuration_rad)
        shares = ", ".join(f"{a}: {self.mode_shares[a - 1]:.2f}" for a in self.mode_axes)
        verdict = "stable" if self.stable else "UNSTABLE"
        text = (f"whole arm: worst spectral radius {self.spectral_radius:.4f} ({verdict}; "
                f"margin {1 - self.spectral_radius:+.4f}) at q = [{q}] deg, in the mode of "
                f"axes {shares} ({self.configurations} configurations)")
        if self.damping_configuration_rad:
            qd = ", ".join(f"{math.degrees(v):.0f}" for v in self.damping_configuration_rad)
            axes = _axes(self.damping_shares)
            text += (f"; lowest damping ratio {self.damping_ratio:.3f} at q = [{qd}] deg, axes "
                     + ", ".join(f"{a}: {self.damping_shares[a - 1]:.2f}" for a in axes))
        return text


def _axes(shares) -> list[int]:
    order = sorted(range(len(shares)), key=lambda i: -shares[i])
    return [i + 1 for i in order if shares[i] >= MODE_AXIS_SHARE]


def whole_arm_check(model, gains: Sequence[JointGains], *, grid_points: int = GRID_POINTS,
                    refine: bool = True, period_s: float = DEFAULT_PERIOD_S,
                    derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S) -> ArmReport:
    """The worst configuration of the coupled arm for ``gains`` (see the module doc)."""
    n = model.n_joints
    if len(gains) != n:
        raise ValueError(f"{len(gains)} gains for a {n}-axis arm")
    plants = [joint_plant_linear(model, i) for i in range(n)]
    lo, hi = (np.asarray(v, dtype=float) for v in model.position_limits_rad)
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) * RANGE_USED
    searched = list(range(1, n - 1))
    count = 0
    least_damped = [2.0, None, None]

    def at(q_searched) -> tuple[float, np.ndarray, np.ndarray, float]:
        nonlocal count
        q = np.zeros(n)
        q[searched] = np.clip(q_searched, mid[searched] - half[searched],
                              mid[searched] + half[searched])
        phi = arm_closed_loop_matrix(plants, gains, model.mass_matrix(q),
                                     model.gravity_jacobian(q), period_s=period_s,
                                     derivative_filter_s=derivative_filter_s)
        count += 1
        eig = np.linalg.eig(phi)           # once, for both figures
        rho, share = arm_modes(phi, n, eig)
        zeta, zshare = arm_worst_damping(phi, n, period_s, eig)
        if zeta < least_damped[0]:
            least_damped[:] = [zeta, q, zshare]
        return rho, q, share, zeta

    axes = [np.linspace(mid[i] - half[i], mid[i] + half[i], grid_points) for i in searched]
    results = [at(np.array(c)) for c in itertools.product(*axes)]
    best = max(results, key=lambda r: r[0])
    if refine:
        def search(score, starts):
            for start in starts:
                x0 = start[1][searched]
                res = scipy.optimize.minimize(score, x0, method="Nelder-Mead",
                                              options={"xatol": 1e-3, "fatol": 1e-6,
                                                       "maxfev": 150,
                                                       "initial_simplex": _simplex(
                                                           x0, half[searched])})
                yield at(res.x)
        # the largest radius; then the lowest damping (``at`` keeps the least damped)
        for cand in search(lambda x: -at(x)[0],
                           sorted(results, key=lambda r: -r[0])[:REFINE_STARTS]):
            if cand[0] > best[0]:
                best = cand
        for _ in search(lambda x: at(x)[3],
                        sorted(results, key=lambda r: r[3])[:REFINE_STARTS]):
            pass
    rho, q, share, _zeta = best
    zeta, zq, zshare = least_damped
    return ArmReport(float(rho), tuple(float(v) for v in q), tuple(float(s) for s in share),
                     count, float(zeta), tuple(float(v) for v in zq),
                     tuple(float(s) for s in zshare))


def checked_whole_arm(model, gains: Sequence[JointGains], *,
                      period_s: float = DEFAULT_PERIOD_S,
                      derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S) -> ArmReport:
    """``whole_arm_check``, computed once per gains, sampling and model texts (the
    model's ``derived`` cache): loading the same gains again costs nothing."""
    key = ("whole-arm check", tuple(tuple(g.as_tuple()) for g in gains), float(period_s),
           float(derivative_filter_s))
    return model.derived(key, lambda: whole_arm_check(
        model, gains, period_s=period_s, derivative_filter_s=derivative_filter_s))


def _simplex(x0: np.ndarray, half: np.ndarray) -> np.ndarray:
    """A start simplex a grid cell wide, so the search looks between grid points."""
    step = half / (GRID_POINTS - 1)
    return np.vstack([x0] + [x0 + np.eye(len(x0))[i] * step[i] for i in range(len(x0))])
