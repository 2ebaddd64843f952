"""Exceptions of the robot_model package: one root for everything it raises."""
from robot_errors import RobotEmuError


class RobotModelError(RobotEmuError, ValueError):
    """A robot description (URDF, drive YAML) or an argument is invalid.

    Messages name the file, joint and field that were wrong and the accepted
    range, e.g. ``lwr7_drives.yaml: joint 'a2': field 'stiffness_nm_per_rad'
    = -1.0 is out of range; expected a finite number > 0``.
    """


def value_text(value, limit: int = 60) -> str:
    """``repr(value)`` for a message: at most ``limit`` characters, never raising."""
    try:
        text = repr(value)
    except ValueError:  # holds an int of more than 4300 digits
        text = f"<{type(value).__name__} with an integer too long to print>"
    return text if len(text) <= limit else text[: limit - 3] + "..."
