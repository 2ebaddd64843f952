"""Tests of design_robust_state_feedback: fixed gains over the inertia range (paper Fig. 7)."""

import math

import numpy as np
import pytest

from joint_dsp.errors import ParameterError
from joint_dsp.gains import (
    JointPlantLinear,
    RobustDesign,
    bandwidth_hz,
    design_robust_state_feedback,
    design_state_feedback,
    passivity_bound_kd,
    stability_conditions,
    validate_gains,
    worst_damping_ratio,
)

ALPHA = 143.9
# Table 1, axis 2, and the axis-1 inertia range of the default robot
AXIS2 = JointPlantLinear(4.44, 1.4e4, 0.1075, 41.995, 1.143, 10.277, ALPHA)
AXIS1 = JointPlantLinear(4.44, 1.4e4, 0.1075, 41.995, 0.1, 10.302, ALPHA)
# a light wrist axis with a fixed link inertia
WRIST = JointPlantLinear(0.9586, 3023.0, 0.02321, 9.07, 0.014, 0.014, ALPHA)


def _worst_over(plant, gains, n):
    """Independent recomputation with the public per-pole function."""
    a = plant.gravity_gradient_bound_nm_per_rad
    return min(worst_damping_ratio(plant, gains, m, gravity_gradient=g)
               for m in plant.inertia_samples(n) for g in (-a, 0.0, a))


@pytest.fixture(scope="module")
def designs():
    cache = {}

    def get(name, bw, passive=False):
        key = (name, bw, passive)
        if key not in cache:
            plant = {"axis1": AXIS1, "axis2": AXIS2, "wrist": WRIST}[name]
            cache[key] = design_robust_state_feedback(plant, bw, keep_passivity=passive)
        return cache[key]
    return get


FOUR_GAIN_CASES = [
    # (plant, bandwidth Hz, robust worst zeta at least; achieved: ax1 3 Hz 0.372, ax2 3 Hz 0.479)
    ("axis1", 3.0, 0.35),
    ("axis2", 3.0, 0.45),
]
PLANTS = {"axis1": AXIS1, "axis2": AXIS2, "wrist": WRIST}


@pytest.mark.parametrize("name,bw,zmin", FOUR_GAIN_CASES)
def test_robust_beats_pole_placement_at_least_twice(designs, name, bw, zmin):
    plant = PLANTS[name]
    r = designs(name, bw)
    assert isinstance(r, RobustDesign)
    start = design_state_feedback(plant, bw)
    assert r.start_worst_damping_ratio == pytest.approx(_worst_over(plant, start, 9), abs=1e-9)
    assert r.start_worst_damping_ratio < 0.21          # pole placement: 0.048 (axis 1), 0.20 (axis 2)
    assert r.worst_damping_ratio >= 2.0 * r.start_worst_damping_ratio
    assert r.worst_damping_ratio >= zmin
    # the reported worst damping is what the public functions give
    assert r.worst_damping_ratio == pytest.approx(_worst_over(plant, r.gains, 9), abs=1e-9)
    # and a denser inertia grid does not reveal a much worse point
    assert _worst_over(plant, r.gains, 33) >= 0.9 * r.worst_damping_ratio


@pytest.mark.parametrize("name,bw,zmin", FOUR_GAIN_CASES)
def test_robust_bandwidth_and_validation(designs, name, bw, zmin):
    plant = PLANTS[name]
    r = designs(name, bw)
    bw_max = bandwidth_hz(plant, r.gains, plant.link_inertia_max_kgm2)
    assert bw_max == pytest.approx(bw, rel=1e-2)
    assert r.bandwidth_at_max_inertia_hz == pytest.approx(bw_max, rel=1e-9)
    assert r.bandwidth_at_min_inertia_hz == pytest.approx(
        bandwidth_hz(plant, r.gains, plant.link_inertia_min_kgm2), rel=1e-9)
    report = validate_gains(plant, r.gains)
    assert report.holds("(24)") and report.holds("(27)") and report.linearly_stable
    assert report.worst_spectral_radius < 1.0
    assert r.gains.kt_nm_per_rad > -0.9 * plant.stiffness_nm_per_rad * (1 + 1e-9)
    assert 0 < r.evaluations <= 6000


def test_robust_design_is_deterministic(designs):
    r1 = designs("axis2", 3.0)
    r2 = design_robust_state_feedback(AXIS2, 3.0)
    assert r1.gains == r2.gains
    assert r1.worst_damping_ratio == r2.worst_damping_ratio
    assert r1.evaluations == r2.evaluations


def test_axis1_5hz_robust_where_pole_placement_is_unstable(designs):
    r = designs("axis1", 5.0)
    assert r.start_worst_damping_ratio < 0          # fixed pole-placement gains go unstable
    assert r.worst_damping_ratio >= 0.2             # achieved 0.227
    assert r.bandwidth_at_max_inertia_hz == pytest.approx(5.0, rel=1e-2)
    validate_gains(AXIS1, r.gains)


@pytest.mark.parametrize("name,bw,zmin", [("axis2", 3.0, 0.42), ("axis1", 3.0, 0.27)])
def test_keep_passivity_exact_and_strictly_valid(designs, name, bw, zmin):
    plant = PLANTS[name]
    r = designs(name, bw, True)
    k, d = plant.stiffness_nm_per_rad, plant.damping_nms_per_rad
    g = r.gains
    assert g.ks_nms_per_rad == g.kt_nm_per_rad * d / k
    assert passivity_bound_kd(plant, g) < 1e-12
    report = validate_gains(plant, g, strict_passivity=True)
    assert report.globally_stable_proven
    assert r.bandwidth_at_max_inertia_hz == pytest.approx(bw, rel=1e-2)
    # the passive pole-placement start: 0.048 (axis 2), 0.0036 (axis 1); achieved 0.450 / 0.285
    assert r.worst_damping_ratio >= 2.0 * r.start_worst_damping_ratio
    assert r.worst_damping_ratio >= zmin
    assert r.worst_damping_ratio == pytest.approx(_worst_over(plant, g, 9), abs=1e-9)


def test_passive_design_is_deterministic(designs):
    r1 = designs("axis2", 3.0, True)
    r2 = design_robust_state_feedback(AXIS2, 3.0, keep_passivity=True)
    assert r1.gains == r2.gains


def test_light_wrist_20hz_four_gain_and_passive(designs):
    four = designs("wrist", 20.0)
    passive = designs("wrist", 20.0, True)
    # pole placement at 20 Hz breaks (24) (kT < -k) and is unstable; the passive
    # pattern does not reach 20 Hz at all
    assert four.start_worst_damping_ratio < 0
    assert math.isnan(passive.start_worst_damping_ratio) and passive.start_gains is None
    assert four.worst_damping_ratio >= 0.3          # achieved 0.331
    assert passive.worst_damping_ratio >= 0.22      # achieved 0.250: kS tied to kT d / k
    assert passive.worst_damping_ratio < four.worst_damping_ratio
    for r in (four, passive):
        assert r.bandwidth_at_max_inertia_hz == pytest.approx(20.0, rel=1e-2)
        # m fixed: min and max inertia are the same point
        assert r.bandwidth_at_min_inertia_hz == pytest.approx(r.bandwidth_at_max_inertia_hz, rel=1e-9)
    validate_gains(WRIST, four.gains)
    validate_gains(WRIST, passive.gains, strict_passivity=True)
    k, d = WRIST.stiffness_nm_per_rad, WRIST.damping_nms_per_rad
    assert passive.gains.ks_nms_per_rad == passive.gains.kt_nm_per_rad * d / k


def test_bad_requests_raise_parameter_error():
    for bw in (0.0, -1.0, 500.0, math.nan):
        with pytest.raises(ParameterError):
            design_robust_state_feedback(AXIS2, bw)
    with pytest.raises(ParameterError):
        design_robust_state_feedback(AXIS2, 3.0, max_evaluations=3)


def test_stability_conditions_unchanged_for_plain_design():
    g = design_state_feedback(AXIS2, 3.0)
    rep = stability_conditions(AXIS2, g)
    assert [r.condition for r in rep.rows] == ["(24)", "(27)", "(27)", "(27)", "(36)", "linear-stability"]
    assert np.isfinite(rep.worst_spectral_radius)
