"""The sampled linear loop of the whole arm: n flexible joints coupled through the link
inertia, each running its own law (the per-joint ``linear`` model, one joint at a time,
is this with a diagonal M and gravity gradient).

Linearized about a configuration q0 at rest (velocities 0, so Coriolis terms vanish;
the law's gravity compensation balances g(q0), leaving its gradient), SI units::

    J q1_dd = tau_m - K (q1 - q2) - D (q1_d - q2_d) - F_v q1_d          (diagonal)
    M(q0) q2_dd = K (q1 - q2) + D (q1_d - q2_d) - G(q0) q2               G = dg/dq

with M the full link inertia matrix (its off-diagonal terms couple the joints)
and each joint's law, filters and zero-order hold exactly as in ``linear``.  The
closed-loop state (8 n) is, per joint, [q1, q1_dot, q2, q2_dot] and the filter
memory [q1_{k-1}, v1_{k-1}, tau_{k-1}, vtau_{k-1}], grouped by kind.

Everything here takes plain numbers (the matrices at a configuration): the caller
evaluates the rigid-body model.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.linalg

from ..errors import ParameterError
from .types import (DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains, JointPlantLinear,
                    _check_timing)

N_KINDS = 8           # state blocks: q1, q1_dot, q2, q2_dot, q1_prev, v1_prev, tau_prev, vt_prev
Q2_BLOCK = 2


def _check_arm(plants, gains, mass_matrix, gravity_jacobian) -> tuple[int, np.ndarray, np.ndarray]:
    n = len(plants)
    if n == 0 or len(gains) != n:
        raise ParameterError(f"{n} joint plants and {len(gains)} gains: one of each per joint")
    M = np.asarray(mass_matrix, dtype=float)
    G = np.zeros((n, n)) if gravity_jacobian is None else np.asarray(gravity_jacobian, float)
    if M.shape != (n, n) or G.shape != (n, n):
        raise ParameterError(f"mass matrix {M.shape} and gravity Jacobian {G.shape}: both must "
                             f"be {n} x {n}")
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(G))):
        raise ParameterError("the mass matrix and the gravity Jacobian must be finite")
    return n, M, G


def arm_plant_matrices(plants: Sequence[JointPlantLinear], mass_matrix, gravity_jacobian=None):
    """(A, B) of x_dot = A x + B tau_m, x = [q1, q1_dot, q2, q2_dot] (each n long)."""
    n, M, G = _check_arm(plants, [None] * len(plants), mass_matrix, gravity_jacobian)
    J = np.diag([p.motor_inertia_kgm2 for p in plants])
    K = np.diag([p.stiffness_nm_per_rad for p in plants])
    D = np.diag([p.damping_nms_per_rad for p in plants])
    F = np.diag([p.viscous_friction_nms_per_rad for p in plants])
    Ji = np.linalg.inv(J)
    Mi = np.linalg.inv(M)
    z, i = np.zeros((n, n)), np.eye(n)
    A = np.block([
        [z, i, z, z],
        [-Ji @ K, -Ji @ (D + F), Ji @ K, Ji @ D],
        [z, z, z, i],
        [Mi @ K, Mi @ D, -Mi @ (K + G), -Mi @ D],
    ])
    B = np.vstack([z, Ji, z, z])
    return A, B


def arm_closed_loop_matrix(plants: Sequence[JointPlantLinear], gains: Sequence[JointGains],
                           mass_matrix, gravity_jacobian=None, *,
                           period_s: float = DEFAULT_PERIOD_S,
                           derivative_filter_s: float = DEFAULT_DERIVATIVE_FILTER_S) -> np.ndarray:
    """Phi of z_{k+1} = Phi z_k for the whole arm about one configuration (8 n x 8 n)."""
    n, M, G = _check_arm(plants, gains, mass_matrix, gravity_jacobian)
    T, Tf = _check_timing(period_s, derivative_filter_s)
    A, B = arm_plant_matrices(plants, M, G)
    aug = np.zeros((5 * n, 5 * n))
    aug[:4 * n, :4 * n] = A
    aug[:4 * n, 4 * n:] = B
    phi_aug = scipy.linalg.expm(aug * T)
    Ad, Bd = phi_aug[:4 * n, :4 * n], phi_aug[:4 * n, 4 * n:]
    a, b = Tf / (Tf + T), 1.0 / (Tf + T)

    e = np.eye(N_KINDS * n)

    def block(kind):                       # rows selecting one kind of state, joint by joint
        return e[kind * n:(kind + 1) * n]
    k = np.array([p.stiffness_nm_per_rad for p in plants])
    kp, kd, kt, ks = (np.array(v) for v in zip(*(g.as_tuple() for g in gains)))
    q1 = block(0)
    tau = k[:, None] * (block(0) - block(2))                 # eq. (3), sampled
    v1 = a * block(5) + b * (q1 - block(4))                  # filtered q1_dot
    vt = a * block(7) + b * (tau - block(6))                 # filtered tau_dot
    u = (-kp[:, None] * q1 - kd[:, None] * v1 - (kt / k)[:, None] * tau
         - (ks / k)[:, None] * vt)                           # law (14), per joint
    phi = np.zeros((N_KINDS * n, N_KINDS * n))
    phi[:4 * n] = np.hstack([Ad, np.zeros((4 * n, 4 * n))]) + Bd @ u
    phi[4 * n:5 * n] = q1
    phi[5 * n:6 * n] = v1
    phi[6 * n:7 * n] = tau
    phi[7 * n:] = vt
    return phi


def _shares(v: np.ndarray, i: int, n: int) -> np.ndarray:
    q2 = np.abs(v[Q2_BLOCK * n:(Q2_BLOCK + 1) * n, i])
    total = q2.sum()
    return q2 / total if total > 0 else np.full(n, 1.0 / n)


def arm_modes(phi: np.ndarray, n: int, eig=None) -> tuple[float, np.ndarray]:
    """(spectral radius, each joint's share of the worst mode's link motion): the shares
    are |q2 components| of its eigenvector, normalized to sum 1, so they name the axes
    that move in the mode that grows (or decays slowest).  ``eig``: ``np.linalg.eig(phi)``
    if the caller has it already."""
    w, v = np.linalg.eig(phi) if eig is None else eig
    i = int(np.argmax(np.abs(w)))
    return float(abs(w[i])), _shares(v, i, n)


def arm_worst_damping(phi: np.ndarray, n: int, period_s: float = DEFAULT_PERIOD_S,
                      eig=None) -> tuple[float, np.ndarray]:
    """(the lowest damping ratio of an oscillating mode that moves the links, its axis
    shares): zeta of s = ln(z) / T (``linear.damping_ratios``), over the oscillating modes
    whose link positions move at least 1 % as much as the motors' (the filters' own
    poles move neither).  ``eig`` as for ``arm_modes``."""
    from .linear import damping_ratios, s_plane_equivalent
    w, v = np.linalg.eig(phi) if eig is None else eig
    zeta = damping_ratios(s_plane_equivalent(w, period_s))
    link = np.abs(v[Q2_BLOCK * n:(Q2_BLOCK + 1) * n]).sum(axis=0)
    motor = np.abs(v[:n]).sum(axis=0)
    moving = (link >= 0.01 * (link + motor)) & (link > 0) & (np.abs(w.imag) > 1e-9)
    if not moving.any():
        return 1.0, np.full(n, 1.0 / n)
    i = int(np.flatnonzero(moving)[np.argmin(zeta[moving])])
    return float(zeta[i]), _shares(v, i, n)
