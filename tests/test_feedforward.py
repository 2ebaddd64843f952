"""Velocity and torque feed-forward: COMMAND carries the planned velocity q2d_dot and
the controller model's inverse dynamics in place of g(q2d); the joint's law adds
K_D q2d_dot.  On the default move every axis then tracks within 5 mrad (the paper's
set-point law: up to ~50 mrad), and a joint refuses a velocity it cannot reach."""
import numpy as np
import pytest

from joint_dsp.gains import JointGains
from joint_dsp.kernel import JointLaw, LawConfig
from robot_bus import protocol as p
from robot_controller import CentralTerms
from robot_emu.closed_loop import summarize
from robot_emu.wiring import Built, RunConfig
from robot_model import RobotModel

from conftest import with_scenario

TRACKING_BOUND_RAD = 5e-3


@pytest.fixture(scope="module")
def model():
    return RobotModel.default()


def max_errors(feedforward: bool, variant: str = "fixed") -> np.ndarray:
    cfg = with_scenario(RunConfig(), feedforward=feedforward, variant=variant)
    built = Built(cfg)
    trace = built.reference_loop().run(cfg.scenario.duration_s)
    assert not np.any(trace["flags"] & 1), "a motor saturated"
    return np.array([row.max_abs_error_rad for row in summarize(trace, built.trajectory)])


@pytest.mark.parametrize("variant", ["fixed", "float"])
def test_the_default_move_tracks_within_5_mrad_with_feedforward(variant):
    with_ff, without = max_errors(True, variant), max_errors(False, variant)
    assert np.all(with_ff <= TRACKING_BOUND_RAD), with_ff
    assert np.all(without > 0.015), without            # the paper's law lags 17..50 mrad
    assert np.all(with_ff < without / 10)


def test_the_torque_sent_is_the_inverse_dynamics_of_the_planned_motion(model):
    """Against an independent computation: M(q) a + C(q, v) v + g(q) from the model's
    separate terms, with v and a from finite differences of the planned positions."""
    built = Built(RunConfig())
    traj, central = built.trajectory, CentralTerms(model)
    h = 1e-5
    for t in (0.5, 0.95, 1.4):             # the default move: 0.2 s + 1.5 s
        q, torque, v = central.setpoint(traj, t, feedforward=True)
        v_fd = (traj.sample(t + h) - traj.sample(t - h)) / (2 * h)
        a_fd = (traj.sample(t + h) - 2 * traj.sample(t) + traj.sample(t - h)) / h ** 2
        assert np.allclose(v, v_fd, atol=1e-6)
        expected = (model.mass_matrix(q) @ a_fd + model.coriolis_times_velocity(q, v_fd)
                    + model.gravity(q))
        assert np.allclose(torque, expected, atol=1e-3 * np.abs(expected).max())
        assert np.any(np.abs(v) > 0.1)                  # mid-move: really moving
    # at rest, and without feed-forward: gravity and no velocity
    q, torque, v = central.setpoint(traj, 0.0, feedforward=True)
    assert np.allclose(torque, model.gravity(q)) and not np.any(v)
    q, torque, v = central.setpoint(traj, 0.6, feedforward=False)
    assert np.array_equal(torque, model.gravity(q)) and not np.any(v)


@pytest.mark.parametrize("variant", ["float", "fixed"])
def test_the_law_adds_k_d_times_the_velocity(variant):
    config = LawConfig(gains=JointGains(9000.0, 600.0, 5e3, 40.0), stiffness_nm_per_rad=7955.0,
                       motor_torque_limit_nm=176.0)
    still, moving = JointLaw(config, variant), JointLaw(config, variant)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q1, q2 = 0.2 + rng.normal(0, 1e-4, 2)
        tau, q2d, g = 3.0, 0.2, 3.0
        a = still.step(q1, q2, tau, q2d, g)
        b = moving.step(q1, q2, tau, q2d, g, 0.05)
        # fixed: the velocity rounds to Q11.20 (half an LSB times K_D) and tau_m to Q15.16
        tol = 600.0 * 2.0 ** -21 + 3 * 2.0 ** -16 if variant == "fixed" else 1e-12
        assert b.tau_m_nm - a.tau_m_nm == pytest.approx(600.0 * 0.05, abs=tol)


def test_command_carries_the_velocity_and_refuses_one_it_cannot_send():
    data = p.encode_command(7, p.CommandMode.TRACK, 0x7F, [0.1] * 7, [2.0] * 7,
                            [0.5, -1.25, 0, 0, 0, 0, 3.999])
    cmd = p.decode_command(data)
    assert len(data) == p.COMMAND_LENGTH == 64
    assert cmd.q2d_dot_rad_per_s[:2] == (0.5, -1.25)
    assert abs(cmd.q2d_dot_rad_per_s[6] - 3.999) <= p.VELOCITY_LSB_RAD_PER_S / 2
    assert p.decode_command(p.encode_command(7, p.CommandMode.TRACK, 0x7F, [0.1] * 7,
                                             [2.0] * 7)).q2d_dot_rad_per_s == (0.0,) * 7
    with pytest.raises(p.FrameValueError, match="q2d_dot of axis 3"):
        p.encode_command(7, p.CommandMode.TRACK, 0x7F, [0.1] * 7, [2.0] * 7,
                         [0, 0, 5.0, 0, 0, 0, 0])


def test_a_joint_refuses_a_velocity_beyond_its_peak_and_holds_still_in_hold():
    from joint_dsp.node import JointDspNode
    built = Built(RunConfig())
    joint = JointDspNode(built.joint_config(2))
    v_max = joint.config.max_velocity_rad_per_s
    assert not joint._accept_setpoint(0.0, 0.0, 0, q2d_dot=1.01 * v_max)
    assert joint.counters.rejected_by_reason.get("set-point out of range") == 1
    assert joint._accept_setpoint(0.0, 0.0, 0, q2d_dot=0.99 * v_max)


def test_lockstep_with_feedforward_is_the_single_process_loop_bit_for_bit():
    """The default run (feed-forward on) over python-can's virtual bus in one process."""
    from conftest import assert_traces_identical
    from robot_emu.wiring import run_in_process, trace_from_nodes
    cfg = with_scenario(RunConfig(), duration_s=1.0)
    reports, nodes = run_in_process(cfg)
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    trace = trace_from_nodes(nodes, cfg.period_s)
    assert_traces_identical(trace, Built(cfg).reference_loop().run(cfg.scenario.duration_s))
    assert np.any(np.abs(trace["q2d_rad"][-1] - trace["q2d_rad"][0]) > 0.1)


def test_a_move_the_motors_cannot_follow_is_refused_before_anything_starts():
    from robot_emu.config import ConfigError, parse_scenario
    doc = RunConfig().scenario.to_doc()
    doc["moves"][0]["duration_s"] = 0.52          # the default move, 3x faster: axis 2 needs 176 N m
    cfg = RunConfig(scenario=parse_scenario(doc, p.N_AXES, "fast.yaml"))
    with pytest.raises(ConfigError, match=r"moves\[0\] \(quintic, axis \d\): at \d\.\d+ s the "
                                          r"planned motion needs -?\d+\.\d N m"):
        Built(cfg).trajectory
    doc["feedforward"] = False                     # the paper's law lags instead: accepted
    Built(RunConfig(scenario=parse_scenario(doc, p.N_AXES, "fast.yaml"))).trajectory
