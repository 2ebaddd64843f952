"""The closed loop (C kernel + full 7-axis flexible-joint plant) against the
paper: Figs. 5/6 (PD vs state feedback), Fig. 7 (fixed vs scheduled gains over
a varying inertia), the Lyapunov function (18), the equilibrium (17) and the
friction dead zone (43)."""

import numpy as np
import pytest

from joint_dsp.gains import (JointGains, JointPlantLinear, bandwidth_hz, design_pd,
                             design_state_feedback,
                             overshoot_fraction, step_response, validate_gains,
                             worst_damping_ratio)
from plant import FlexibleJointPlant, SensorModel
from robot_controller import Trajectory
from robot_controller.central import joint_plant_linear
from robot_emu.closed_loop import ClosedLoop
from robot_emu.config import load_gains
from robot_emu.paper import (AXIS1, AXIS1_STEP_TIMES_S, AXIS2, FIG5_BANDWIDTH_HZ,
                             FIG5_DURATION_S, FIG5_STEP_AT_S, FIG5_STEP_RAD, FIG7_DURATION_S, FIG7_MOVE_S,
                             Q_M22_MAX, axis1_steps, fig5_trajectory, fig7_schedule,
                             fig7_trajectory)
from robot_model import RobotModel


@pytest.fixture(scope="module")
def model():
    return RobotModel.default()


@pytest.fixture(scope="module")
def default_gains(model):
    return list(load_gains(None, model).gains)


def frictionless(plant: JointPlantLinear) -> JointPlantLinear:
    return JointPlantLinear(**{**plant.__dict__, "viscous_friction_nms_per_rad": 0.0})


def run(model, gains, trajectory, duration_s, *, friction=False, quantize=False,
        variant="float", friction_compensation=False, q0=None, schedules=None):
    plant = FlexibleJointPlant(model, friction=friction,
                               sensor_model=SensorModel(model, quantize=quantize))
    plant.reset(trajectory.sample(0.0) if q0 is None else q0)
    loop = ClosedLoop(model, plant, gains, trajectory, variant=variant,
                      friction_compensation=friction_compensation, schedules=schedules)
    return loop.run(duration_s)


# --- Figs. 5/6: axis 2 at m22 max, PD versus state feedback --------------------

@pytest.fixture(scope="module")
def fig5(model, default_gains):
    mass = model.mass_matrix(Q_M22_MAX)
    m22 = mass[AXIS2, AXIS2]
    assert m22 == pytest.approx(10.277, rel=0.03)      # Table 1
    assert np.max(np.abs(np.delete(mass[AXIS2], AXIS2))) < 1e-6 * m22
    gamma = model.gravity_jacobian(Q_M22_MAX)[AXIS2, AXIS2]
    linear = frictionless(joint_plant_linear(model, AXIS2, (m22, m22)))
    sf = design_state_feedback(linear, FIG5_BANDWIDTH_HZ, m22)
    pd_same = design_pd(linear, FIG5_BANDWIDTH_HZ, m22)
    traj = fig5_trajectory()
    results = {}
    for name, g in (("sf", sf), ("pd", pd_same)):
        gains = list(default_gains)
        gains[AXIS2] = g
        tr = run(model, gains, traj, FIG5_DURATION_S)
        assert not np.any(tr["flags"][:, AXIS2] & 1), f"{name}: saturated, not a linear test"
        k0 = int(round(FIG5_STEP_AT_S / 1e-3))
        q2 = (tr["q2_rad"][k0:, AXIS2] - Q_M22_MAX[AXIS2]) / FIG5_STEP_RAD
        _, lin = step_response(linear, g, m22, duration_s=q2.size * 1e-3, gravity_gradient=gamma)
        results[name] = (g, q2, np.asarray(lin)[:q2.size])
    return linear, m22, results


def test_fig5_pd_at_same_bandwidth_oscillates_state_feedback_is_damped(fig5):
    linear, m22, results = fig5
    sf_gains, sf_q2, _ = results["sf"]
    pd_gains, pd_q2, _ = results["pd"]
    # the nonlinear 7-axis simulation: overshoot of the step
    sf_overshoot = overshoot_fraction(sf_q2)
    pd_overshoot = overshoot_fraction(pd_q2)
    assert sf_overshoot < 0.15
    assert pd_overshoot > 0.5
    # linear analysis: worst damping of the sampled loop at m22 max
    assert worst_damping_ratio(linear, sf_gains, m22) > 0.5
    assert worst_damping_ratio(linear, pd_gains, m22) < 0.15
    # same bandwidth by construction
    assert bandwidth_hz(linear, pd_gains, m22) == pytest.approx(
        bandwidth_hz(linear, sf_gains, m22), rel=0.02)


def test_fig5_linear_analysis_agrees_with_nonlinear_simulation(fig5):
    _, _, results = fig5
    for name, (_, q2, lin) in results.items():
        # normalized step responses agree within 1 % of the step over 1 s
        assert np.max(np.abs(q2 - lin)) < 0.01, name


def test_fig6_well_damped_pd_has_about_half_the_bandwidth(fig5):
    linear, m22, results = fig5
    sf_gains, sf_q2, _ = results["sf"]
    sf_bw = bandwidth_hz(linear, sf_gains, m22)
    sf_overshoot = overshoot_fraction(sf_q2)
    # the fastest PD whose step overshoots no more than the state feedback's
    best = 0.0
    for bw in np.arange(2.0, sf_bw, 0.25):
        g = design_pd(linear, float(bw), m22)
        _, y = step_response(linear, g, m22, duration_s=2.0)
        if overshoot_fraction(np.asarray(y)) <= sf_overshoot + 1e-3:
            best = float(bw)
    assert 0 < best <= 0.6 * sf_bw


# --- Fig. 7: axis 1 while axis 2 moves from 90 to 0 deg ------------------------

@pytest.fixture(scope="module")
def fig7(model, default_gains):
    linear = joint_plant_linear(model, AXIS1)
    m_lo, m_hi = linear.link_inertia_min_kgm2, linear.link_inertia_max_kgm2
    assert m_lo == pytest.approx(0.1, rel=0.1) and m_hi == pytest.approx(10.3, rel=0.03)
    fixed = default_gains[AXIS1]
    # scheduled: the bandwidth rises as the inertia falls
    schedule = fig7_schedule(model)         # examples/fig7_scheduled.yaml holds the same
    traj = fig7_trajectory()
    tr_fixed = run(model, default_gains, traj, FIG7_DURATION_S)
    tr_sched = run(model, default_gains, traj, FIG7_DURATION_S, schedules={AXIS1: schedule})
    return linear, fixed, schedule, tr_fixed, tr_sched


def test_fig7_fixed_gains_stay_stable_and_damped_over_the_inertia_range(model, fig7):
    linear, fixed, _, tr_fixed, _ = fig7
    validate_gains(linear, fixed)  # stable at every m11 in [0.1, 10.3]
    m11 = [model.mass_matrix(q)[AXIS1, AXIS1] for q in tr_fixed["q2_rad"][::500]]
    assert max(m11) > 9.0 and min(m11) < 0.15           # the run really sweeps the range
    for step in axis1_steps(tr_fixed):
        assert step.overshoot < 0.35, f"step at {step.start_s} s"
        assert abs(step.normalized[-1] - 1.0) < 0.05, f"step at {step.start_s} s has not settled"


def test_fig7_scheduled_gains_reach_a_higher_bandwidth_at_low_inertia(fig7):
    linear, fixed, schedule, tr_fixed, tr_sched = fig7
    m_lo = linear.link_inertia_min_kgm2
    low = schedule.gains_at(m_lo)
    assert bandwidth_hz(linear, low, m_lo) > 1.5 * bandwidth_hz(linear, fixed, m_lo)
    # in the nonlinear run: steps after axis 2 arrived near 0 deg (m11 ~ 0.1) rise faster
    late = [i for i, ts in enumerate(AXIS1_STEP_TIMES_S) if ts >= sum(FIG7_MOVE_S)]
    fixed_rows, sched_rows = axis1_steps(tr_fixed), axis1_steps(tr_sched)
    for i in late:
        assert sched_rows[i].rise_time_s < 0.8 * fixed_rows[i].rise_time_s
        assert sched_rows[i].overshoot < 0.35 and abs(sched_rows[i].normalized[-1] - 1.0) < 0.05
    assert set(np.unique(tr_sched["gain_index"][:, AXIS1])) >= {0, len(schedule.gains) - 1}


# --- (18): the Lyapunov function does not increase ------------------------------

def passive_gains(model):
    """PD plus torque feedback K_T = k with K_S = K_T d / k: the numerator of (36)
    vanishes, so (24), (27) and (36) hold (with f_v = 0, as friction is off)."""
    gains = []
    for axis, drive in enumerate(model.drives):
        k, d = drive.stiffness_nm_per_rad, drive.damping_nms_per_rad
        big = axis < 4
        g = JointGains(2000.0 if big else 800.0, 150.0 if big else 40.0, k, k * d / k)
        report = validate_gains(frictionless(joint_plant_linear(model, axis)), g,
                                strict_passivity=True)
        assert report.globally_stable_proven
        gains.append(g)
    return gains


def lyapunov_18(model, trace, gains, q2d):
    """V of eq. (18) at every cycle of the trace."""
    k = model.drive_vector("stiffness_nm_per_rad")
    j = model.drive_vector("motor_inertia_kgm2")
    kp = np.array([g.kp_nm_per_rad for g in gains])
    kt = np.array([g.kt_nm_per_rad for g in gains])
    g_d = model.gravity(q2d)
    q1d = q2d + g_d / k                                           # (17)
    u_d = model.potential_energy(q2d)
    values = []
    for q1, q2, v1, v2 in zip(trace["q1_rad"], trace["q2_rad"], trace["q1_dot_rad_per_s"],
                              trace["q2_dot_rad_per_s"]):
        e1, e2 = q1d - q1, q2d - q2
        values.append(0.5 * np.sum(k / (k + kt) * j * v1**2) + 0.5 * v2 @ model.mass_matrix(q2) @ v2
                      + 0.5 * np.sum(k * (e1 - e2) ** 2) + 0.5 * np.sum(kp * k / (k + kt) * e1**2)
                      + model.potential_energy(q2) - u_d + e2 @ g_d)
    return np.array(values)


def test_lyapunov_function_18_never_increases(model):
    gains = passive_gains(model)
    q2d = np.radians([10.0, 40.0, -20.0, -50.0, 30.0, 40.0, 20.0])
    q0 = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0])
    trace = run(model, gains, Trajectory(q2d), 3.0, q0=q0)
    v = lyapunov_18(model, trace, gains, q2d)
    assert v[0] > 100.0 and v[-1] < 1e-3 * v[0]
    assert np.max(np.diff(v)) < 1e-9 * v[0]     # integration tolerance


# --- (17) equilibrium and the (43) dead zone -------------------------------------

Q_HOLD = np.radians([20.0, 60.0, -30.0, -70.0, 40.0, 50.0, -20.0])
Q_START = np.radians([0.0, 45.0, 0.0, -50.0, 0.0, 30.0, 0.0])


def test_equilibrium_17_q2_reaches_q2d_under_gravity(model, default_gains):
    trace = run(model, default_gains, Trajectory(Q_HOLD), 6.0, q0=Q_START)
    q1, q2 = trace["q1_rad"][-1], trace["q2_rad"][-1]
    k = model.drive_vector("stiffness_nm_per_rad")
    g = model.gravity(Q_HOLD)
    assert np.max(np.abs(g)) > 50.0                            # a real gravity load
    assert np.max(np.abs(q2 - Q_HOLD)) < 1e-5                  # q2 -> q2d
    assert np.max(np.abs(q1 - (Q_HOLD + g / k))) < 1e-5        # q1 -> q1d of (17)
    assert np.max(np.abs(trace["tau_meas_nm"][-1] - g)) < 0.2  # the springs carry g(q2d)


def test_uncompensated_coulomb_friction_stops_in_the_dead_zone_43(model, default_gains):
    trace = run(model, default_gains, Trajectory(Q_HOLD), 6.0, q0=Q_START, friction=True,
                friction_compensation=False)
    q2 = trace["q2_rad"][-1]
    tau = trace["tau_meas_nm"][-1]
    alpha = model.gravity_gradient_bound()
    errors, bounds = [], []
    for axis, (g, drive) in enumerate(zip(default_gains, model.drives)):
        k = drive.stiffness_nm_per_rad
        delta = g.kp_nm_per_rad - alpha * (g.kp_nm_per_rad + g.kt_nm_per_rad + k) / k   # (44)
        tau_f_max = drive.coulomb_friction_nm + drive.torque_dependent_friction * abs(tau[axis])
        errors.append(abs(q2[axis] - Q_HOLD[axis]))
        bounds.append(tau_f_max / delta)
    errors, bounds = np.array(errors), np.array(bounds)
    assert np.all(errors < bounds), f"errors {errors} exceed (43) bounds {bounds}"
    assert np.max(errors) > 1e-4       # the dead zone is real: friction stops it short
    # at rest: the motors stick
    assert np.max(np.abs(trace["q2_dot_rad_per_s"][-200:])) < 1e-3
    # and it is friction that stops it short: without friction the same run reaches q2d
    frictionless_run = run(model, default_gains, Trajectory(Q_HOLD), 6.0, q0=Q_START)
    assert np.max(np.abs(frictionless_run["q2_rad"][-1] - Q_HOLD)) < 0.1 * np.max(errors)
