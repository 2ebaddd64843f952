"""Gain design and gain validation for one flexible joint (paper eqs. 5, 6, 24-36).

Modules: ``types`` (gains, the linear joint model, shared checks), ``linear`` (the
sampled loop: poles, responses), ``stability`` (conditions (24), (27), (36), validation),
``design`` (pole placement, PD, the pole table), ``robust`` (fixed gains over the
inertia range, Fig. 7).  Everything public is re-exported here.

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

from .types import (DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, DEFAULT_POLE_PATTERN,
                    JointGains, JointPlantLinear)
from .linear import (bandwidth_hz, continuous_closed_loop_poles, damping_ratios,
                     discrete_closed_loop_matrices, discrete_closed_loop_poles,
                     frequency_response, overshoot_fraction, s_plane_equivalent,
                     settling_time_s, spectral_radius, step_response, worst_damping_ratio)
from .stability import (StabilityCondition, StabilityReport, passivity_bound_kd,
                        stability_conditions, validate_gains, worst_spectral_radius)
from .design import (bandwidth_hz_fn, design_pd, design_state_feedback, pattern_poles,
                     pd_best_damped_bandwidth, place_passive_state_feedback,
                     place_state_feedback_poles, pole_table)
from .robust import (RobustDesign, design_robust_state_feedback)

__all__ = ["DEFAULT_DERIVATIVE_FILTER_S", "DEFAULT_PERIOD_S", "DEFAULT_POLE_PATTERN",
           "JointGains", "JointPlantLinear", "bandwidth_hz", "continuous_closed_loop_poles",
           "damping_ratios", "discrete_closed_loop_matrices", "discrete_closed_loop_poles",
           "frequency_response", "overshoot_fraction", "s_plane_equivalent", "settling_time_s",
           "spectral_radius", "step_response", "worst_damping_ratio", "StabilityCondition",
           "StabilityReport", "passivity_bound_kd", "stability_conditions", "validate_gains",
           "worst_spectral_radius", "bandwidth_hz_fn", "design_pd", "design_state_feedback",
           "pattern_poles", "pd_best_damped_bandwidth", "place_passive_state_feedback",
           "place_state_feedback_poles", "pole_table", "RobustDesign",
           "design_robust_state_feedback"]
