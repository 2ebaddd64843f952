"""The root of every error this project raises for bad input or a failed run.

Each package keeps its own errors under it (``robot_bus.errors``,
``joint_dsp.errors``, ``plant.errors``, ``robot_model.errors``,
``robot_controller.errors``, ``robot_emu.errors``), so a caller, the
``robot-emu`` command line among them, catches ``RobotEmuError`` once.  It
imports nothing, so every package may import it.
"""


class RobotEmuError(Exception):
    """Root of the project's errors; the message says what was wrong and what would be right."""


__all__ = ["RobotEmuError"]
