"""Exceptions of robot_emu (the wiring and the command line)."""
from robot_errors import RobotEmuError


class ConfigError(RobotEmuError, ValueError):
    """A configuration file or option is wrong; the message says what and where."""


class UsageError(RobotEmuError):
    """The command line itself is wrong (an unknown flag, a value its parser refused)."""
