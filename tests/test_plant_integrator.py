"""The plant's integrator (RK4 stages in C around Pinocchio's aba) against the
numpy formulation it replaced, written out again in tests/plant_rk4_reference.py:
the same state to the bit, every period, over the default move in closed loop,
over a torque step on the stiffest axis, with friction off and with brakes."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import with_scenario

from plant import FlexibleJointPlant
from plant_rk4_reference import NumpyRk4
from robot_model import RobotModel

PERIOD_S = 1e-3


def state_of(plant) -> np.ndarray:
    s = plant.state
    return np.concatenate([s.q1_rad, s.q2_rad, s.q1_dot_rad_per_s, s.q2_dot_rad_per_s])


def assert_same_every_period(plant, reference, torques, brakes_at=None):
    for k, tau in enumerate(torques):
        if brakes_at is not None and k in brakes_at:
            plant.set_brakes(brakes_at[k])
            reference.set_brakes(brakes_at[k])
        plant.step(tau, PERIOD_S)
        reference.step(tau, PERIOD_S)
        got, want = state_of(plant), reference.x
        if not np.array_equal(got, want):
            raise AssertionError(f"period {k}: largest state difference "
                                 f"{np.max(np.abs(got - want)):.3g}")


@pytest.fixture(scope="module")
def model():
    return RobotModel.default()


def test_the_default_move_in_closed_loop_integrates_bit_for_bit(model):
    from robot_emu.closed_loop import ClosedLoop
    from robot_emu.wiring import Built, RunConfig
    cfg = with_scenario(RunConfig(), duration_s=0.6)
    built = Built(cfg)
    plant = built.plant()
    reference = NumpyRk4(plant)
    loop = ClosedLoop(built.model, plant, built.gains, built.trajectory,
                      variant=built.scenario.variant,
                      friction_compensation=built.scenario.friction_compensation)
    trace = loop.run(cfg.scenario.duration_s)
    torques = trace["tau_m_nm"]
    assert np.max(np.abs(trace["q2_rad"][-1] - trace["q2_rad"][0])) > 0.05   # it moved
    for k, tau in enumerate(torques):       # the trace holds the state at the start of cycle k
        assert np.array_equal(reference.x[7:14], trace["q2_rad"][k]), k
        assert np.array_equal(reference.x[:7], trace["q1_rad"][k]), k
        reference.step(tau, PERIOD_S)


@pytest.mark.parametrize("friction", [True, False])
def test_a_torque_step_on_the_stiffest_axis_integrates_bit_for_bit(model, friction):
    plant = FlexibleJointPlant(model, friction=friction)
    plant.reset(np.array([0.3, 0.8, -0.2, 1.0, 0.1, -0.5, 0.2]))
    reference = NumpyRk4(plant)
    hold = plant.joint_torque()                        # gravity held: static equilibrium
    stiffest = int(np.argmax([d.stiffness_nm_per_rad / d.motor_inertia_kgm2
                              for d in model.drives]))
    step = hold.copy()
    step[stiffest] += 0.5 * model.drives[stiffest].motor_torque_limit_nm
    torques = [hold] * 20 + [step] * 300 + [hold] * 100
    q1_before = plant.state.q1_rad[stiffest]
    assert_same_every_period(plant, reference, torques)
    assert abs(plant.state.q1_rad[stiffest] - q1_before) > 1e-3     # the step moved the rotor


def test_brakes_engaged_and_released_integrate_bit_for_bit(model):
    plant = FlexibleJointPlant(model)
    plant.reset(np.array([0.3, 0.8, -0.2, 1.0, 0.1, -0.5, 0.2]))
    reference = NumpyRk4(plant)
    rng = np.random.default_rng(5)
    hold = plant.joint_torque()
    torques = [hold + rng.normal(0, 5.0, 7) for _ in range(300)]
    brakes = {50: [True, False, False, True, False, False, True], 200: [False] * 7}
    assert_same_every_period(plant, reference, torques, brakes)
