"""Tests of the flexible-joint plant (eqs. 1-4) and its sensor model."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from plant import FlexibleJointPlant, PlantError, SensorModel
from robot_model import RobotModel

PERIOD_S = 1e-3
Q_START = np.array([0.3, 0.8, -0.2, 1.0, 0.1, -0.5, 0.2])  # arm leaning over: g is large on axes 2, 4


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.default()


@pytest.fixture(scope="module")
def undamped(model) -> RobotModel:
    return model.with_drives([dataclasses.replace(d, damping_nms_per_rad=0.0) for d in model.drives])


def test_default_substeps_follow_the_fastest_mode(model):
    p = FlexibleJointPlant(model)
    n = p.substeps_for(PERIOD_S)
    omega = model.fastest_joint_mode_rad_per_s()
    assert (PERIOD_S / n) * omega <= 0.3 < (PERIOD_S / (n - 1)) * omega if n > 1 else True
    assert n == 3  # lwr7: omega_max = 858 rad/s


def test_energy_is_conserved_without_damping_friction_or_control(undamped):
    # Springs relaxed (q1 = q2) far from equilibrium, tau_m = 0: the arm falls and swings for 10 s.
    p = FlexibleJointPlant(undamped, friction=False)
    p.reset(Q_START, q1_rad=Q_START)
    e0 = p.total_energy()
    drift, peak_kinetic = 0.0, 0.0
    zero = np.zeros(7)
    for k in range(10_000):
        p.step(zero, PERIOD_S)
        if k % 20 == 0:
            s = p.state
            drift = max(drift, abs(p.total_energy() - e0))
            peak_kinetic = max(peak_kinetic, undamped.kinetic_energy(s.q2_rad, s.q2_dot_rad_per_s))
    assert p.time_s == pytest.approx(10.0)
    assert peak_kinetic > 10.0  # the motion is violent, so the check means something
    # Bound: drift <= 1e-4 of the peak kinetic energy (measured ~3e-6 with 3 RK4 sub-steps).
    assert drift <= 1e-4 * peak_kinetic


def test_damping_and_friction_only_remove_energy(model):
    p = FlexibleJointPlant(model, friction=True)
    p.reset(Q_START, q1_rad=Q_START)
    e_prev = p.total_energy()
    for _ in range(500):
        p.step(np.zeros(7), PERIOD_S)
        e = p.total_energy()
        assert e <= e_prev + 1e-9
        e_prev = e


def test_halving_the_substep_changes_a_2s_trajectory_by_less_than_one_encoder_count(model):
    tau = model.gravity(Q_START) + np.array([3.0, 5.0, -2.0, 3.0, 0.3, -0.2, 0.3])  # friction on, joints slip
    trajectories = []
    for substeps in (3, 6):
        p = FlexibleJointPlant(model, substeps_per_period=substeps, friction=True)
        p.reset(Q_START)
        rows = []
        for _ in range(2000):
            p.step(tau, PERIOD_S)
            s = p.state
            rows.append(np.concatenate([s.q1_rad, s.q2_rad]))
        trajectories.append(np.array(rows))
    moved = np.abs(trajectories[0][-1] - trajectories[0][0]).max()
    assert moved > 0.01
    # Bound 5e-6 rad ~ one motor-encoder count (1 / 208608.6 rad); measured ~1e-7.
    assert np.abs(trajectories[0] - trajectories[1]).max() < 5e-6


@pytest.mark.parametrize("friction", [True, False])
def test_static_equilibrium_reset_stays_put(model, friction):
    p = FlexibleJointPlant(model, friction=friction)
    p.reset(Q_START)
    g = model.gravity(Q_START)
    k = model.drive_vector("stiffness_nm_per_rad")
    np.testing.assert_allclose(p.state.q1_rad, Q_START + g / k, rtol=0, atol=1e-15)  # eq. (17)
    np.testing.assert_allclose(p.joint_torque(), g, atol=1e-10)
    for _ in range(1000):
        p.step(g, PERIOD_S)
    s = p.state
    np.testing.assert_allclose(s.q2_rad, Q_START, rtol=0, atol=1e-10)
    np.testing.assert_allclose(s.q1_rad, Q_START + g / k, rtol=0, atol=1e-10)
    assert np.abs(s.q2_dot_rad_per_s).max() < 1e-9


def _push_one_rotor(model, axis: int, q2, extra_nm: float, duration_s: float = 0.5):
    """Equilibrium at q2, then tau_m = g + extra on ``axis``; returns motor displacement and peak speed."""
    p = FlexibleJointPlant(model, friction=True)
    p.reset(q2)
    tau = model.gravity(q2)
    tau[axis] += extra_nm
    q1_start = p.state.q1_rad[axis]
    peak = 0.0
    for _ in range(int(round(duration_s / PERIOD_S))):
        p.step(tau, PERIOD_S)
        peak = max(peak, abs(p.state.q1_dot_rad_per_s[axis]))
    return p.state.q1_rad[axis] - q1_start, peak


def _breakaway_nm(model, axis, q2):
    return model.drives[axis].breakaway_torque_nm(model.gravity(q2)[axis])


@pytest.mark.parametrize("axis", [0, 1, 3])
def test_stiction_holds_below_breakaway_and_releases_above(model, axis):
    q2 = np.array([0.0, np.pi / 2, 0.0, 0.6, 0.0, 0.0, 0.0])  # axis 2 and 4 loaded: mu |tau| matters
    breakaway = _breakaway_nm(model, axis, q2)
    if axis in (1, 3):
        # below breakaway, yet above tau_C alone: only the torque-dependent part (eq. 4) holds it
        assert 0.9 * breakaway > model.drives[axis].coulomb_friction_nm
    moved, peak = _push_one_rotor(model, axis, q2, 0.9 * breakaway)
    assert abs(moved) < 1e-12 and peak < 1e-12
    moved, peak = _push_one_rotor(model, axis, q2, -0.9 * breakaway)
    assert abs(moved) < 1e-12
    moved, peak = _push_one_rotor(model, axis, q2, 1.1 * breakaway)
    assert moved > 1e-4 and peak > 1e-3  # slides, out of the eps band
    moved, _ = _push_one_rotor(model, axis, q2, -1.1 * breakaway)
    assert moved < -1e-4


def test_friction_off_lets_a_tiny_torque_move_the_rotor(model):
    q2 = np.array([0.0, np.pi / 2, 0.0, 0.6, 0.0, 0.0, 0.0])
    p = FlexibleJointPlant(model, friction=False)
    p.reset(q2)
    tau = model.gravity(q2)
    tau[0] += 0.1
    for _ in range(300):
        p.step(tau, PERIOD_S)
    assert p.state.q1_rad[0] > 1e-4


def test_sliding_rotor_comes_to_rest_inside_the_band(model):
    p = FlexibleJointPlant(model, friction=True)
    q2 = np.zeros(7)
    p.reset(q2, q1_dot_rad_per_s=np.full(7, 0.05))  # spin every rotor, no drive torque beyond g
    for _ in range(3000):
        p.step(model.gravity(q2), PERIOD_S)
    speeds = np.abs(p.state.q1_dot_rad_per_s)
    assert speeds.max() < 1e-6


# ---- sensors --------------------------------------------------------------------------
def test_sensor_quantization_is_to_the_lsb(model):
    p = FlexibleJointPlant(model)
    p.reset(Q_START, q1_rad=Q_START + 1e-3 * np.arange(7))
    s = p.read_sensors()
    true = p.state
    for measured, exact, counts in (
        (s.q1_rad, true.q1_rad, model.drive_vector("motor_encoder_counts_per_rad")),
        (s.q2_rad, true.q2_rad, model.drive_vector("link_encoder_counts_per_rad")),
        (s.tau_nm, p.joint_torque(), 1.0 / model.drive_vector("torque_sensor_lsb_nm")),
    ):
        steps = measured * counts
        np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)
        assert np.all(np.abs(measured - exact) <= 0.5 / counts * (1 + 1e-9))


def test_sensor_noise_is_seeded_and_reproducible(model):
    p = FlexibleJointPlant(model)
    p.reset(Q_START)
    kwargs = dict(q1_noise_std_rad=1e-4, q2_noise_std_rad=1e-4, tau_noise_std_nm=0.5)
    a = SensorModel(model, seed=42, **kwargs)
    b = SensorModel(model, seed=42, **kwargs)
    c = SensorModel(model, seed=43, **kwargs)
    ra = [a.read(p.state) for _ in range(5)]
    rb = [b.read(p.state) for _ in range(5)]
    rc = c.read(p.state)
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x.q1_rad, y.q1_rad)
        np.testing.assert_array_equal(x.tau_nm, y.tau_nm)
    assert not np.array_equal(ra[0].tau_nm, rc.tau_nm)
    assert not np.array_equal(ra[0].tau_nm, ra[1].tau_nm)  # fresh noise each read
    assert np.abs(ra[0].tau_nm - p.joint_torque()).max() > 0.01


def test_sensor_offset_and_no_quantization(model):
    p = FlexibleJointPlant(model)
    p.reset(Q_START)
    offsets = np.linspace(-0.01, 0.01, 7)
    sm = SensorModel(model, quantize=False, q2_offset_rad=offsets, tau_offset_nm=1.5)
    s = sm.read(p.state)
    np.testing.assert_allclose(s.q2_rad, Q_START + offsets, atol=1e-15)
    np.testing.assert_allclose(s.tau_nm, p.joint_torque() + 1.5, atol=1e-12)
    np.testing.assert_array_equal(s.q1_rad, p.state.q1_rad)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"q1_noise_std_rad": -1.0}, r"q1_noise_std_rad must be finite and >= 0"),
        ({"tau_offset_nm": [1.0, 2.0]}, r"tau_offset_nm must be a number or 7 numbers"),
        ({"q2_offset_rad": float("inf")}, r"q2_offset_rad must be finite"),
    ],
)
def test_sensor_model_rejects_bad_parameters(model, kwargs, match):
    with pytest.raises(PlantError, match=match):
        SensorModel(model, **kwargs)


# ---- bad inputs ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "tau, match",
    [
        (np.zeros(6), r"tau_m_nm must have shape \(7,\)"),
        (np.zeros((1, 7)), r"tau_m_nm must have shape \(7,\)"),
        (3.0, r"tau_m_nm must have shape \(7,\)"),
        ([0.0] * 6 + [np.nan], r"tau_m_nm must be finite"),
        ([0.0] * 6 + [np.inf], r"tau_m_nm must be finite"),
        (["a"] * 7, r"tau_m_nm must have shape"),
    ],
)
def test_bad_torque_raises_and_leaves_state_unchanged(model, tau, match):
    p = FlexibleJointPlant(model)
    p.reset(Q_START)
    p.step(model.gravity(Q_START), PERIOD_S)
    before, t_before = p.state, p.time_s
    with pytest.raises(PlantError, match=match):
        p.step(tau, PERIOD_S)
    after = p.state
    np.testing.assert_array_equal(after.q1_rad, before.q1_rad)
    np.testing.assert_array_equal(after.q2_dot_rad_per_s, before.q2_dot_rad_per_s)
    assert p.time_s == t_before
    p.step(model.gravity(Q_START), PERIOD_S)  # still usable


@pytest.mark.parametrize("period", [0.0, -1e-3, float("nan"), "1ms"])
def test_bad_period_raises(model, period):
    p = FlexibleJointPlant(model)
    with pytest.raises(PlantError, match=r"period_s must be a finite number > 0"):
        p.step(np.zeros(7), period)


def test_bad_reset_and_constructor_arguments(model):
    p = FlexibleJointPlant(model)
    with pytest.raises(PlantError, match=r"q2_rad must have shape \(7,\)"):
        p.reset(np.zeros(3))
    with pytest.raises(PlantError, match=r"q1_dot_rad_per_s must be finite"):
        p.reset(np.zeros(7), q1_dot_rad_per_s=[np.nan] * 7)
    with pytest.raises(PlantError, match=r"substeps_per_period must be an int >= 1"):
        FlexibleJointPlant(model, substeps_per_period=0)
    with pytest.raises(PlantError, match=r"model must be a robot_model.RobotModel"):
        FlexibleJointPlant("lwr7")  # type: ignore[arg-type]


def test_blow_up_raises_and_restores_the_state(model):
    p = FlexibleJointPlant(model, substeps_per_period=1)
    p.reset(Q_START)
    before = p.state
    with pytest.raises(PlantError, match=r"non-finite.*restored"):
        p.step(np.full(7, 1e300), 1.0)  # a 1 s RK4 step far past the stability limit
    np.testing.assert_array_equal(p.state.q2_rad, before.q2_rad)


def test_plant_imports_no_controller():
    code = "import sys, plant; bad = [m for m in ('joint_dsp', 'robot_emu', 'robot_controller', 'c_kernels') if m in sys.modules]; print(bad)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

