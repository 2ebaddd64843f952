"""Exceptions of the joint DSP package: one root, specific subclasses."""
from robot_errors import RobotEmuError


class JointDspError(RobotEmuError):
    """Root of every error raised by joint_dsp."""


class ParameterError(JointDspError, ValueError):
    """A parameter, gain or input is out of range, not finite or of the wrong shape."""


class GainValidationError(ParameterError):
    """Gains refused: the linearized loop is unstable or a stability condition fails.

    ``condition`` names what failed, e.g. ``"(24)"``, ``"(27)"``, ``"(36)"`` or
    ``"linear-stability"``; ``margin`` is by how much (negative means broken).
    """

    def __init__(self, message: str, condition: str, margin: float):
        super().__init__(message)
        self.condition = condition
        self.margin = margin
