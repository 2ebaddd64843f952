"""Robot controller: the bus master's logic, hardware- and transport-free.

Interpolates the link set-points q2d (``trajectory``), computes the model
terms that need the whole arm (gravity g(q2d), eq. 6) and schedules per-axis
gains on the link inertia m_ii(q) (variable gains, Fig. 7) (``central``).
Uses the robot description (robot_model) and the gain design (joint_dsp.gains);
never imports the plant.
"""
from .central import CentralTerms, GainSchedule, RobotControllerError
from .trajectory import Move, Trajectory, TrajectoryError

__all__ = ["CentralTerms", "GainSchedule", "Move", "RobotControllerError", "Trajectory",
           "TrajectoryError"]
