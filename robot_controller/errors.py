"""Exceptions of the robot controller: one root under the project's."""
from robot_errors import RobotEmuError


class RobotControllerError(RobotEmuError, ValueError):
    """Bad robot-controller configuration (gains, schedule, set-points)."""


class TrajectoryError(RobotControllerError):
    """A move is malformed or leaves the joint limits."""
