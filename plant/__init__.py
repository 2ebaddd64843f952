"""Flexible-joint plant of the arm emulator (Albu-Schaeffer & Hirzinger 2001, eqs. 1-4).

``FlexibleJointPlant`` integrates motor and link dynamics with friction for any
``robot_model.RobotModel``; ``SensorModel`` plays the q1/q2 encoders and the
joint torque sensor.  Never imports a controller (joint_dsp, robot_emu): only
the wiring code connects the two.  Equations: see ``plant.dynamics``.
"""

from .dynamics import (
    DEFAULT_STICTION_TIME_CONSTANT_S,
    DEFAULT_STICTION_VELOCITY_RAD_PER_S,
    MAX_SUBSTEP_TIMES_OMEGA,
    FlexibleJointPlant,
    PlantState,
)
from .errors import PlantError
from .sensors import SENSOR_NOISE, SensorModel, Sensors

__all__ = [
    "SENSOR_NOISE",
    "DEFAULT_STICTION_TIME_CONSTANT_S",
    "DEFAULT_STICTION_VELOCITY_RAD_PER_S",
    "MAX_SUBSTEP_TIMES_OMEGA",
    "FlexibleJointPlant",
    "PlantError",
    "PlantState",
    "SensorModel",
    "Sensors",
]
