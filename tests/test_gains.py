"""Tests of joint_dsp.gains on Table 1, axis 2 (equation numbers: the paper)."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from joint_dsp.errors import GainValidationError, ParameterError
from joint_dsp.gains import (
    DEFAULT_POLE_PATTERN,
    JointGains,
    JointPlantLinear,
    bandwidth_hz,
    continuous_closed_loop_poles,
    damping_ratios,
    design_pd,
    design_state_feedback,
    discrete_closed_loop_poles,
    frequency_response,
    overshoot_fraction,
    passivity_bound_kd,
    pattern_poles,
    pd_best_damped_bandwidth,
    place_state_feedback_poles,
    pole_table,
    s_plane_equivalent,
    spectral_radius,
    stability_conditions,
    step_response,
    validate_gains,
    worst_damping_ratio,
)

# Table 1, axis 2.  alpha ~ g_max = 105.1 N m rounded up (the real alpha comes
# from the robot model); m_min = 0.1 m_max for the range checks.
M_MAX = 10.277
AXIS2 = JointPlantLinear(
    motor_inertia_kgm2=4.44,
    stiffness_nm_per_rad=1.4e4,
    damping_nms_per_rad=0.1075,
    viscous_friction_nms_per_rad=41.995,
    link_inertia_min_kgm2=0.1 * M_MAX,
    link_inertia_max_kgm2=M_MAX,
    gravity_gradient_bound_nm_per_rad=110.0,
)
K = AXIS2.stiffness_nm_per_rad
D = AXIS2.damping_nms_per_rad
FV = AXIS2.viscous_friction_nms_per_rad
ALPHA = AXIS2.gravity_gradient_bound_nm_per_rad

# 3 Hz: both designs stay stable with fixed gains over the 10:1 inertia range.
RANGE_BW_HZ = 3.0
# 8 Hz: the Fig. 5 comparison at m22 max (the PD rings there).
FIG5_BW_HZ = 8.0


@pytest.fixture(scope="module")
def sf_range():
    return design_state_feedback(AXIS2, RANGE_BW_HZ)


@pytest.fixture(scope="module")
def passive_range():
    return design_state_feedback(AXIS2, RANGE_BW_HZ, keep_passivity=True)


@pytest.fixture(scope="module")
def sf_fig5():
    return design_state_feedback(AXIS2, FIG5_BW_HZ)


@pytest.fixture(scope="module")
def pd_fig5():
    return design_pd(AXIS2, FIG5_BW_HZ)


def _sorted(p):
    p = np.asarray(p, dtype=complex)
    return p[np.lexsort((p.imag, p.real))]


# ---------------------------------------------------------------- model


def test_characteristic_polynomial_matches_state_matrix():
    g = JointGains(3000.0, 200.0, 5000.0, 30.0)
    for m, gamma in ((M_MAX, 0.0), (2.0, ALPHA), (5.0, -ALPHA)):
        s = continuous_closed_loop_poles(AXIS2, g, m, gamma)
        J = AXIS2.motor_inertia_kgm2
        kp, kd, kt, ks = g.as_tuple()
        # det of the two-mass loop expanded by hand (see _char_poly_affine)
        c = np.array([
            J * m,
            J * D + m * (FV + kd + D + ks),
            J * (K + gamma) + D * (FV + kd) + m * (kp + K + kt),
            (FV + kd) * (K + gamma) + D * kp + (D + ks) * gamma,
            kp * (K + gamma) + gamma * (K + kt),
        ])
        np.testing.assert_allclose(_sorted(s), _sorted(np.roots(c)), rtol=1e-9)


def test_dc_gain_is_one_even_with_gravity_gradient():
    g = JointGains(3000.0, 200.0, 5000.0, 30.0)
    for gamma in (-ALPHA, 0.0, ALPHA):
        h = frequency_response(AXIS2, g, [1e-9], gravity_gradient=gamma)
        assert abs(h[0] - 1.0) < 1e-6
        t, q2 = step_response(AXIS2, g, None, 5.0, gravity_gradient=gamma)
        assert abs(q2[-1] - 1.0) < 1e-6


def test_discrete_poles_tend_to_exp_sT():
    """Independent check of the 8-state sampled loop: T -> 0, Tf = 0."""
    g = design_state_feedback(AXIS2, 4.0)
    s = continuous_closed_loop_poles(AXIS2, g)
    errs = []
    for T in (1e-5, 1e-6):
        z = discrete_closed_loop_poles(AXIS2, g, period_s=T, derivative_filter_s=0.0)
        near = [z[np.argmin(np.abs(z - np.exp(si * T)))] for si in s]
        s_eq = s_plane_equivalent(np.array(near), T)
        errs.append(np.max(np.abs(s_eq - s) / np.abs(s)))
        # closeness in the z-plane itself, relative to the distance from 1
        assert np.max(np.abs(np.array(near) - np.exp(s * T)) / np.abs(s * T)) < 2e-2
    assert errs[0] < 1e-2
    assert errs[1] < errs[0] / 5  # first-order convergence


def test_bandwidth_is_the_discrete_minus_3db_frequency(sf_range):
    f = bandwidth_hz(AXIS2, sf_range)
    h = np.abs(frequency_response(AXIS2, sf_range, [0.5 * f, f, 1.01 * f]))
    assert h[1] == pytest.approx(1 / math.sqrt(2), rel=1e-8)
    assert h[0] > h[1] > h[2]


# ---------------------------------------------------------------- pole placement


def test_exact_pole_placement_all_four_gains():
    poles = np.array([-30 + 25j, -30 - 25j, -45 + 10j, -45 - 10j])
    g = place_state_feedback_poles(AXIS2, poles)
    np.testing.assert_allclose(_sorted(continuous_closed_loop_poles(AXIS2, g)), _sorted(poles), rtol=1e-6)


@pytest.mark.parametrize("bw_hz", [3.0, 5.0, 8.0])
def test_design_state_feedback_places_pattern_and_bandwidth(bw_hz):
    g = design_state_feedback(AXIS2, bw_hz)
    s = continuous_closed_loop_poles(AXIS2, g)
    omega0 = np.min(np.abs(s)) / DEFAULT_POLE_PATTERN[0][0]
    want = pattern_poles(DEFAULT_POLE_PATTERN, omega0)
    np.testing.assert_allclose(_sorted(s), _sorted(want), rtol=1e-6)
    np.testing.assert_allclose(np.sort(damping_ratios(s)), [0.7] * 4, atol=1e-9)
    assert bandwidth_hz(AXIS2, g) == pytest.approx(bw_hz, rel=0.01)


def test_design_passive_bandwidth_and_constraint(passive_range):
    assert bandwidth_hz(AXIS2, passive_range) == pytest.approx(RANGE_BW_HZ, rel=0.01)
    assert passive_range.ks_nms_per_rad == pytest.approx(passive_range.kt_nm_per_rad * D / K, rel=1e-12)


# ---------------------------------------------------------------- Figs. 5 / 6


def test_fig5_pd_at_same_bandwidth_rings(sf_fig5, pd_fig5):
    assert bandwidth_hz(AXIS2, pd_fig5) == pytest.approx(FIG5_BW_HZ, rel=0.01)
    assert pd_fig5.kt_nm_per_rad == 0 and pd_fig5.ks_nms_per_rad == 0
    zeta_sf = worst_damping_ratio(AXIS2, sf_fig5)
    zeta_pd = worst_damping_ratio(AXIS2, pd_fig5)
    # 0.56 (the 0.7 pattern, lowered by sampling) vs 0.057 for the best-damped PD
    assert zeta_sf > 0.5
    assert zeta_pd < 0.1
    _, y_sf = step_response(AXIS2, sf_fig5, None, 2.0)
    _, y_pd = step_response(AXIS2, pd_fig5, None, 2.0)
    assert overshoot_fraction(y_sf) < 0.1     # ~6 %
    assert overshoot_fraction(y_pd) > 0.5     # ~84 %


def test_fig5_well_damped_pd_needs_about_half_the_bandwidth(sf_fig5):
    zeta_sf = worst_damping_ratio(AXIS2, sf_fig5)
    bw_pd, g_pd = pd_best_damped_bandwidth(AXIS2, zeta_sf)
    assert worst_damping_ratio(AXIS2, g_pd) >= zeta_sf - 1e-9
    # same worst damping: 4.77 Hz of 8 Hz (0.60)
    assert bw_pd / FIG5_BW_HZ < 0.65
    # same overshoot (~6 %): the best-damped PD at 0.55 x 8 Hz already overshoots more
    _, y_sf = step_response(AXIS2, sf_fig5, None, 2.0)
    _, y_pd = step_response(AXIS2, design_pd(AXIS2, 0.55 * FIG5_BW_HZ), None, 2.0)
    assert overshoot_fraction(y_pd) > overshoot_fraction(y_sf)


# ---------------------------------------------------------------- (36)


def test_unconstrained_design_breaks_36_by_orders_of_magnitude(sf_range):
    row = stability_conditions(AXIS2, sf_range).rows_for("(36)")[0]
    assert row.value == pytest.approx(sf_range.kd_nms_per_rad + FV)
    assert row.bound / row.value > 1e3   # ~1.8e3 at 3 Hz
    assert not row.passed


def test_passive_design_keeps_36_and_is_stable_over_the_range(passive_range):
    rep = stability_conditions(AXIS2, passive_range)
    assert rep.holds("(36)") and rep.holds("(24)") and rep.holds("(27)")
    assert rep.globally_stable_proven
    assert rep.worst_spectral_radius < 1
    validate_gains(AXIS2, passive_range, strict_passivity=True)


def test_range_check_includes_both_inertia_ends(sf_range):
    rep = stability_conditions(AXIS2, sf_range)
    for m in (AXIS2.link_inertia_min_kgm2, M_MAX):
        for gamma in (-ALPHA, 0.0, ALPHA):
            assert spectral_radius(AXIS2, sf_range, m, gravity_gradient=gamma) <= rep.worst_spectral_radius + 1e-12


# ---------------------------------------------------------------- validate_gains


def test_validate_accepts_unconstrained_but_not_proven(sf_range):
    rep = validate_gains(AXIS2, sf_range)
    assert rep.linearly_stable
    assert not rep.globally_stable_proven
    text = rep.format()
    for name in ("(24)", "(27)", "(36)", "linear-stability", "FAIL", "pass"):
        assert name in text


def test_validate_strict_refuses_unconstrained_with_36(sf_range):
    with pytest.raises(GainValidationError) as exc:
        validate_gains(AXIS2, sf_range, strict_passivity=True)
    e = exc.value
    assert e.condition == "(36)"
    bound = passivity_bound_kd(AXIS2, sf_range)
    assert e.margin == pytest.approx(sf_range.kd_nms_per_rad + FV - bound)
    assert "(36)" in str(e) and f"{e.margin:.6g}" in str(e)


def test_validate_refuses_negative_kd_as_linear_instability():
    g = JointGains(3000.0, -500.0, 0.0, 0.0)
    with pytest.raises(GainValidationError) as exc:
        validate_gains(AXIS2, g)
    e = exc.value
    assert e.condition == "linear-stability" and e.margin < 0
    assert "m_ii =" in str(e) and "spectral radius" in str(e)


def test_validate_refuses_gains_too_high_for_1ms():
    g = JointGains(1e6, 2e4, 0.0, 0.0)
    assert stability_conditions(AXIS2, g).holds("(24)")
    with pytest.raises(GainValidationError) as exc:
        validate_gains(AXIS2, g)
    assert exc.value.condition == "linear-stability"
    # the same gains sampled 20x faster, without filter, are fine at m_max
    assert spectral_radius(AXIS2, g, M_MAX, period_s=5e-5, derivative_filter_s=0.0) < 1


def test_validate_refuses_broken_24():
    g = JointGains(3000.0, 200.0, -1.05 * K, 0.0)
    with pytest.raises(GainValidationError) as exc:
        validate_gains(AXIS2, g)
    assert exc.value.condition == "(24)"
    assert exc.value.margin == pytest.approx(-0.05 * K)
    assert f"{-0.05 * K:.6g}" in str(exc.value)


def test_validate_refuses_broken_27_tiny_kp():
    g = JointGains(50.0, 200.0, 0.0, 0.0)   # k kP/(kP + kT + k) = 49.8 < alpha
    with pytest.raises(GainValidationError) as exc:
        validate_gains(AXIS2, g)
    e = exc.value
    assert e.condition == "(27)"
    assert e.margin == pytest.approx(K * 50.0 / (50.0 + K) - ALPHA)
    assert "alpha < k kP" in str(e)


def test_validate_refuses_27_alpha_above_k():
    stiff_gravity = dataclasses.replace(AXIS2, gravity_gradient_bound_nm_per_rad=1.2 * K)
    with pytest.raises(GainValidationError) as exc:
        validate_gains(stiff_gravity, JointGains(3000.0, 200.0, 0.0, 0.0))
    assert exc.value.condition == "(27)" and exc.value.margin == pytest.approx(-0.2 * K)


def test_non_finite_inputs_raise_parameter_error():
    with pytest.raises(ParameterError):
        JointGains(float("nan"), 1.0, 0.0, 0.0)
    with pytest.raises(ParameterError):
        JointGains(1.0, float("inf"), 0.0, 0.0)
    with pytest.raises(ParameterError):
        dataclasses.replace(AXIS2, stiffness_nm_per_rad=float("nan"))
    with pytest.raises(ParameterError):
        dataclasses.replace(AXIS2, link_inertia_min_kgm2=2 * M_MAX)
    with pytest.raises(ParameterError):
        validate_gains(AXIS2, JointGains(1.0, 1.0, 0.0, 0.0), period_s=float("nan"))
    with pytest.raises(ParameterError):
        validate_gains(AXIS2, (1.0, 1.0, 0.0, 0.0))


def test_pole_table_lists_every_inertia(sf_range):
    text = pole_table(AXIS2, sf_range, n_points=5)
    assert len(text.splitlines()) == 2 + 5 + 1
    assert f"{AXIS2.link_inertia_min_kgm2:.5g}" in text and f"{M_MAX:.5g}" in text


# ---------------------------------------------------------------- hypothesis


@settings(max_examples=40, deadline=None)
@given(
    kp=st.floats(1.0, 1e5),
    kd=st.floats(-50.0, 3e3),
    kt=st.floats(-2e4, 5e4),
    ks=st.floats(-3e3, 3e3),
)
def test_margins_agree_with_paper_formulas(kp, kd, kt, ks):
    g = JointGains(kp, kd, kt, ks)
    rep = stability_conditions(AXIS2, g, n_inertia_points=5)
    r24, r27a, r27kp, r27b, r36, rlin = rep.rows
    assert r24.margin == pytest.approx(K + kt)                       # (24)
    assert r27a.margin == pytest.approx(K - ALPHA)                   # (27a)
    assert r27kp.margin == pytest.approx(kp)
    if kp + kt + K > 0:
        assert r27b.margin == pytest.approx(K * kp / (kp + kt + K) - ALPHA)   # (27b)
        # (27b) <=> delta of (44) > 0 and Hessian (26) positive definite
        delta = kp - ALPHA * (kp + kt + K) / K
        assert r27b.passed == (delta > 0)
        if K + kt > 0:
            h26 = 0.5 * np.array([[K - ALPHA, -K], [-K, K * (1 + kp / (K + kt))]])
            assert r27b.passed == bool(np.all(np.linalg.eigvalsh(h26) > 0))
    else:
        assert not r27b.passed
    bound36 = (ks * K - kt * D) ** 2 / (4 * K * D * (K + kt)) if K + kt > 0 else math.inf
    if math.isfinite(bound36):
        assert r36.margin == pytest.approx(kd + FV - bound36, rel=1e-9, abs=1e-9)
        # (36) <=> Hessian (35) with kD_eff positive definite
        kde = kd + FV
        h35 = np.array([[2 * (kde + ks + D) * K, -ks * K - 2 * D * K - D * kt],
                        [-ks * K - 2 * D * K - D * kt, 2 * (D * kt + D * K)]]) / (2 * (K + kt))
        eig = np.linalg.eigvalsh(h35)
        if abs(r36.margin) > 1e-6 * max(1.0, bound36):
            assert r36.passed == bool(np.all(eig > 0))
    rho = max(spectral_radius(AXIS2, g, m, gravity_gradient=gm)
              for m in (AXIS2.link_inertia_min_kgm2, M_MAX) for gm in (-ALPHA, 0.0, ALPHA))
    assert rlin.value >= rho - 1e-12
    assert rep.globally_stable_proven == (r24.passed and r27a.passed and r27kp.passed and r27b.passed
                                          and r36.passed)
