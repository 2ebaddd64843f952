"""Exceptions of the plant package: one root for everything it raises."""
from robot_errors import RobotEmuError


class PlantError(RobotEmuError, ValueError):
    """Bad plant input (shape, finiteness, range) or a state that stopped being finite.

    The plant raises before changing anything, or restores the state it had
    before the failing call, so a caught PlantError leaves a usable plant.
    """
