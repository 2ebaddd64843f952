"""The whole-arm linear loop (joint_dsp.gains.arm) against independent computations: with
a diagonal link inertia it has exactly the per-joint loops' poles, and about a
configuration of the coupled arm its free response is the nonlinear arm's (the Pinocchio
plant with the law in C), decaying where the check says stable and growing at the
worst configuration it finds for gains designed joint by joint; the shipped gains
pass it and gains it fails are refused."""
import numpy as np
import pytest

from joint_dsp.gains import discrete_closed_loop_poles
from joint_dsp.gains.arm import arm_closed_loop_matrix, arm_modes
from robot_controller.arm_check import whole_arm_check
from robot_controller.central import joint_plant_linear
from robot_emu.config import load_gains
from robot_model.model import RobotModel

N = 7


@pytest.fixture(scope="module")
def model():
    return RobotModel.default()


@pytest.fixture(scope="module")
def gains(model):
    return list(load_gains(None, model).gains)


@pytest.fixture(scope="module")
def plants(model):
    return [joint_plant_linear(model, i) for i in range(N)]


def test_with_a_diagonal_inertia_the_arm_has_each_joints_own_poles(plants, gains):
    m = np.array([1.3, 2.1, 0.4, 0.9, 0.08, 0.05, 0.02])
    gamma = np.array([0.0, 25.0, -4.0, 12.0, 0.5, -0.3, 0.0])
    arm = np.linalg.eigvals(arm_closed_loop_matrix(plants, gains, np.diag(m), np.diag(gamma)))
    per_joint = np.concatenate([discrete_closed_loop_poles(plants[i], gains[i], m[i],
                                                           gravity_gradient=gamma[i])
                                for i in range(N)])
    assert np.allclose(np.sort_complex(arm), np.sort_complex(per_joint), atol=1e-12)


def free_responses(model, plants, gains, q0, delta_rad, n_cycles):
    """(nonlinear, linear) link deviations q2 - q0 after every joint starts delta_rad off q0
    with its spring deflected as at q0 (so only gravity's gradient and the coupling act)."""
    from plant import FlexibleJointPlant, SensorModel
    from robot_controller.trajectory import Trajectory
    from robot_emu.closed_loop import ClosedLoop
    k = model.drive_vector("stiffness_nm_per_rad")
    delta = np.full(N, delta_rad)
    plant = FlexibleJointPlant(model, friction=False, sensor_model=SensorModel(model, quantize=False))
    plant.reset(q0 + delta, q1_rad=q0 + model.gravity(q0) / k + delta)
    trace = ClosedLoop(model, plant, gains, Trajectory(q0), variant="float").run(
        n_cycles * 1e-3)
    nonlinear = trace["q2_rad"] - q0
    phi = arm_closed_loop_matrix(plants, gains, model.mass_matrix(q0), model.gravity_jacobian(q0))
    z = np.zeros(8 * N)
    z[0:N] = z[2 * N:3 * N] = z[4 * N:5 * N] = delta     # q1, q2 and the primed filter
    linear = []
    for _ in range(len(nonlinear)):
        linear.append(z[2 * N:3 * N].copy())
        z = phi @ z
    return nonlinear, np.array(linear), arm_modes(phi, N)[0]


def test_the_linear_arm_predicts_the_nonlinear_arm_where_it_is_stable(model, plants, gains):
    q0 = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0])
    nonlinear, linear, rho = free_responses(model, plants, gains, q0, 1e-4, 600)
    assert rho < 1
    assert np.max(np.abs(nonlinear - linear)) < 0.1 * 1e-4      # within 10 % of the step
    assert np.max(np.abs(nonlinear[-50:])) < 0.1 * 1e-4         # and it died away


@pytest.fixture(scope="module")
def per_joint_axis4_10hz(model, gains):
    """The shipped gains with axis 4 robust at 10 Hz over its own m_44 range only, as a
    per-joint design sees it: accepted joint by joint, unstable on the arm."""
    from joint_dsp.gains import design_robust_state_feedback, validate_gains
    plant = joint_plant_linear(model, 3)
    fast = list(gains)
    fast[3] = design_robust_state_feedback(plant, 10.0).gains
    validate_gains(plant, fast[3])                  # the per-joint check passes it
    return fast


def test_the_check_finds_where_per_joint_gains_fail_and_the_nonlinear_arm_agrees(
        model, plants, per_joint_axis4_10hz):
    gains = per_joint_axis4_10hz
    report = whole_arm_check(model, gains)
    # the stretched arm's m24 coupling lets axis 4 see far less than m_44: a mode of
    # axis 4 grows (what this check exists to catch)
    assert not report.stable and report.spectral_radius > 1.05, report.format()
    assert report.mode_axes[0] == 4 and "UNSTABLE" in report.format()
    q0 = np.array(report.configuration_rad)
    nonlinear, linear, rho = free_responses(model, plants, gains, q0, 1e-5, 250)
    assert rho == pytest.approx(report.spectral_radius, abs=1e-9)
    # compared until the linear arm is 100x off (then the motors saturate and it is not
    # linear any more)
    n = int(np.argmax(np.max(np.abs(linear), axis=1) > 100 * 1e-5))
    assert n > 20
    grow_nl = np.max(np.abs(nonlinear[n - 20:n])) / 1e-5
    grow_lin = np.max(np.abs(linear[n - 20:n])) / 1e-5
    assert grow_lin > 10 and grow_nl > 10                      # both grow ...
    assert 1 / 3 < grow_nl / grow_lin < 3                      # ... at the predicted rate
    assert np.max(np.abs(nonlinear[:20] - linear[:20])) < 0.1 * 1e-5     # and start alike


def test_the_shipped_gains_pass_and_their_worst_configuration_behaves_as_predicted(
        model, plants, gains):
    report = whole_arm_check(model, gains)
    assert report.stable and 0 < report.damping_ratio, report.format()
    for q0 in (report.configuration_rad, report.damping_configuration_rad):
        q0 = np.array(q0)
        nonlinear, linear, rho = free_responses(model, plants, gains, q0, 1e-4, 600)
        assert rho < 1
        assert np.max(np.abs(nonlinear - linear)) < 0.1 * 1e-4
        assert np.max(np.abs(nonlinear[-50:])) < 0.5 * 1e-4   # slowest mode: |z| ~ 0.996


def test_gains_unstable_on_the_arm_are_refused_naming_where(model, per_joint_axis4_10hz,
                                                            tmp_path):
    from robot_emu.config import ConfigError, GainsFile
    path = tmp_path / "fast_axis4.yaml"
    path.write_text(GainsFile(tuple(per_joint_axis4_10hz), (3.0, 4.0, 4.0, 10.0, 10.0, 10.0, 10.0),
                              "robust").to_yaml(model, "# axis 4 per-joint robust at 10 Hz\n"))
    with pytest.raises(ConfigError) as refused:
        load_gains(str(path), model)
    text = str(refused.value)
    report = whole_arm_check(model, per_joint_axis4_10hz)
    assert f"spectral radius {report.spectral_radius:.4f}" in text
    assert "q = [" in text and "axes 4 (" in text and str(path) in text
    assert load_gains(str(path), model, validate=False).gains[3] == per_joint_axis4_10hz[3]


def test_the_least_damped_mode_is_reported_and_agrees_with_the_radius(
        model, plants, gains, per_joint_axis4_10hz):
    from joint_dsp.gains.arm import arm_worst_damping
    report = whole_arm_check(model, per_joint_axis4_10hz, refine=False)
    # a growing oscillation has negative damping; the report names where and which axes
    assert report.damping_ratio < 0 and 4 in [a for a, s in enumerate(report.damping_shares, 1)
                                               if s >= 0.15]
    assert "lowest damping ratio" in report.format()
    q0 = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0])
    phi = arm_closed_loop_matrix(plants, gains, model.mass_matrix(q0), model.gravity_jacobian(q0))
    zeta, shares = arm_worst_damping(phi, N)
    z = np.linalg.eigvals(phi)
    s = np.log(z[np.abs(z.imag) > 1e-9]) / 1e-3       # every oscillating pole, in s
    dampings = -s.real / np.abs(s)
    assert zeta > 0                                    # a stable configuration
    assert np.min(np.abs(dampings - zeta)) < 1e-9      # the damping of one of its poles
    assert abs(sum(shares) - 1) < 1e-12
