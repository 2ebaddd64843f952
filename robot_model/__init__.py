"""Shared robot description of the flexible-joint arm emulator.

``RobotModel`` gives the link-side rigid-body terms M, C, g (Pinocchio) and the
per-joint ``JointDrive`` parameters (J, K, D, friction, limits, sensor
resolution) of Albu-Schaeffer & Hirzinger 2001, eqs. (1)-(5).  Used by the
plant and by controllers, so it imports neither.  ``RobotModel.default()`` is
the shipped 7-axis ``lwr7`` (package data ``data/lwr7.urdf``,
``data/lwr7_drives.yaml``), tuned to Table 1 for axis 2.
"""

from .drives import FIELD_NAMES, JointDrive, parse_drives_yaml
from .errors import RobotModelError
from .model import GRAVITY_GRADIENT_SAFETY_FACTOR, GRAVITY_M_PER_S2, RobotModel

__all__ = [
    "FIELD_NAMES",
    "GRAVITY_GRADIENT_SAFETY_FACTOR",
    "GRAVITY_M_PER_S2",
    "JointDrive",
    "RobotModel",
    "RobotModelError",
    "parse_drives_yaml",
]
