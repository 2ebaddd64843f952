"""Exceptions of robot_bus: one root under the project's, specific subclasses."""
from robot_errors import RobotEmuError


class RobotBusError(RobotEmuError):
    """Root exception of robot_bus."""


class ProtocolError(RobotBusError):
    """A frame that does not follow the protocol."""


class FrameLengthError(ProtocolError):
    pass


class FrameValueError(ProtocolError):
    pass


class UnknownFrameError(ProtocolError):
    pass
