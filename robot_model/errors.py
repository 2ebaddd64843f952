"""Exceptions of the robot_model package: one root for everything it raises."""


class RobotModelError(ValueError):
    """A robot description (URDF, drive YAML) or an argument is invalid.

    Messages name the file, joint and field that were wrong and the accepted
    range, e.g. ``lwr7_drives.yaml: joint 'a2': field 'stiffness_nm_per_rad'
    = -1.0 is out of range; expected a finite number > 0``.
    """
