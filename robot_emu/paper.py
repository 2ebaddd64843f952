"""The paper's experiments as scenarios, shared by tests/test_paper.py and
tools/paper_figures.py so the asserted and the drawn runs are the same.

Fig. 5: axis 2 at m22 max.  The arm is stretched (q4 = q6 = 0) so m22 is at its
maximum, and q3 = 90 deg turns the other pitch axes across axis 2 so the mass
matrix has no m_2j coupling (the per-joint model's premise: eq. 5 without the
bold terms); q2 = 30 deg keeps gravity moderate.  The step is small enough
that K_P * step stays below the motor limit, so the run is linear.

Fig. 7: axis 1 square-wave steps (10 ms set-point ramps, as fast as a joint accepts
over the bus) while axis 2 moves quintic from 90 to 0 deg, so m11 falls from 10.3 to
0.1 kg m^2; with gains fixed, or scheduled on m11 (the same run over the bus, from the
scenario ``fig7_scenario_doc`` writes: examples/fig7_scheduled.yaml).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot_controller import Move, Trajectory
from robot_controller.central import gains_to_dict

AXIS1, AXIS2 = 0, 1                    # 0-based indices of the paper's axes 1 and 2

Q_M22_MAX = np.radians([0.0, 30.0, 90.0, 0.0, 0.0, 0.0, 0.0])
FIG5_STEP_RAD = 0.002
FIG5_STEP_AT_S = 0.05
FIG5_BANDWIDTH_HZ = 8.0                # near the highest a four-gain design reaches at m22 max
FIG5_DURATION_S = 1.0

Q_FIG7 = np.radians([0.0, 90.0, 0.0, 0.0, 0.0, 0.0, 0.0])
FIG7_MOVE_S = (0.5, 3.0)               # axis 2: start and duration of the quintic 90 -> 0 deg
AXIS1_STEP_RAD = 0.005
AXIS1_STEP_PERIOD_S = 1.0              # fixed gains at m11 ~ 10 settle in about 0.6 s
AXIS1_STEP_TIMES_S = np.arange(0.25, 6.0, AXIS1_STEP_PERIOD_S)
# each "step" is a 10 ms quintic: over the bus a joint refuses a set-point that moves
# faster than its peak velocity (5 mrad in one cycle is 2.6x axis 1's 1.92 rad/s)
AXIS1_STEP_RISE_S = 0.01
FIG7_INTERVALS = 6
FIG7_DURATION_S = 6.25
SCHEDULE_CAP_HZ = 7.0                  # near what placement reaches at m11 = 0.1


def fig5_trajectory() -> Trajectory:
    target = Q_M22_MAX[AXIS2] + FIG5_STEP_RAD
    return Trajectory(Q_M22_MAX, [Move("step", (AXIS2,), (target,), FIG5_STEP_AT_S)])


def fig7_trajectory() -> Trajectory:
    moves = [Move("quintic", (AXIS2,), (0.0,), *FIG7_MOVE_S)]
    for i, t in enumerate(AXIS1_STEP_TIMES_S):
        moves.append(Move("quintic", (AXIS1,), (AXIS1_STEP_RAD * (i % 2 == 0),), float(t),
                          AXIS1_STEP_RISE_S))
    return Trajectory(Q_FIG7, moves)


def fig7_bandwidth_hz(link_inertia_kgm2: float, m11_max_kgm2: float) -> float:
    """Scheduled bandwidth: rises as the inertia falls, capped at SCHEDULE_CAP_HZ."""
    return min(SCHEDULE_CAP_HZ, 3.0 * (m11_max_kgm2 / link_inertia_kgm2) ** 0.3)


def fig7_schedule(model):
    """Axis 1's gains scheduled on m11 (robust designs on FIG7_INTERVALS geometric
    intervals, bandwidth ``fig7_bandwidth_hz``): ~9 s of design."""
    from robot_controller import GainSchedule
    from robot_controller.central import joint_plant_linear
    linear = joint_plant_linear(model, AXIS1)
    m_hi = linear.link_inertia_max_kgm2
    return GainSchedule.design(linear, lambda m: fig7_bandwidth_hz(m, m_hi),
                               n_intervals=FIG7_INTERVALS)


def fig7_scenario_doc(schedule) -> dict:
    """The scheduled Fig. 7 run as a scenario (for ``launch``/``simulate --config``):
    the arm without friction, float kernels, the paper's set-point law (no
    feed-forward), axis 1 scheduled by ``schedule``."""
    traj = fig7_trajectory()
    return {"initial_q2_deg": [math.degrees(v) for v in Q_FIG7],
            "moves": [{"kind": m.kind, "axes": [a + 1 for a in m.axes],
                       "target_deg": [math.degrees(t) for t in m.target_rad],
                       "start_s": m.start_s, "duration_s": m.duration_s} for m in traj.moves],
            "duration_s": FIG7_DURATION_S, "variant": "float", "friction": False,
            "friction_compensation": False, "feedforward": False,
            "gain_schedules": [{"axis": AXIS1 + 1, "edges_kgm2": list(schedule.edges_kgm2),
                                "gains": [gains_to_dict(g) for g in schedule.gains]}]}


@dataclass(frozen=True)
class StepResult:
    start_s: float
    overshoot: float                   # fraction of the step
    rise_time_s: float                 # 10-90 %, nan if never reached
    normalized: np.ndarray             # 0 -> 1 response over the step's window


def rise_time_s(t_s: np.ndarray, y: np.ndarray) -> float:
    if not (np.any(y >= 0.1) and np.any(y >= 0.9)):
        return math.nan
    return float(t_s[np.argmax(y >= 0.9)] - t_s[np.argmax(y >= 0.1)])


def axis1_steps(trace) -> list[StepResult]:
    """The axis-1 steps of a Fig. 7 run, one StepResult each."""
    t, q = trace.t_s, trace["q2_rad"][:, AXIS1]
    rows = []
    for i, ts in enumerate(AXIS1_STEP_TIMES_S):
        window = (t >= ts) & (t < ts + AXIS1_STEP_PERIOD_S)
        start, target = (0.0, AXIS1_STEP_RAD) if i % 2 == 0 else (AXIS1_STEP_RAD, 0.0)
        y = (q[window] - start) / (target - start)
        rows.append(StepResult(float(ts), float(np.max(y) - 1.0), rise_time_s(t[window] - ts, y), y))
    return rows
