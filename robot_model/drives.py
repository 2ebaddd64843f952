"""Per-joint drive parameters (motor, gear spring, friction, sensors) and their YAML loader.

One ``JointDrive`` per joint, in the notation of Albu-Schaeffer & Hirzinger 2001:

    J q1_dd = tau_m - tau - D K^-1 tau_dot - tau_F            (eq. 1)
    tau = K (q1 - q2)                                        (eq. 3)
    tau_F: stiction/Coulomb (tau_C + mu |tau|) plus viscous d1 q1_dot  (eq. 4)

J is the motor inertia seen at the link, k = K_ii, d = D_ii, d1 = f_v.
The YAML file has a top-level ``joints:`` list whose entries carry exactly the
``JointDrive`` field names, in the URDF's joint order.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import yaml

from .errors import RobotModelError


@dataclass(frozen=True)
class JointDrive:
    """Drive of one joint; all quantities are seen at the link side of the gear."""

    name: str
    motor_inertia_kgm2: float  # J
    stiffness_nm_per_rad: float  # k
    damping_nms_per_rad: float  # d
    viscous_friction_nms_per_rad: float  # d1 = f_v
    coulomb_friction_nm: float  # tau_C
    torque_dependent_friction: float  # mu
    motor_torque_limit_nm: float
    position_limits_rad: tuple[float, float]
    motor_encoder_counts_per_rad: float
    link_encoder_counts_per_rad: float
    torque_sensor_lsb_nm: float
    # peak link velocity; bounds how far a set-point may move in one cycle
    max_velocity_rad_per_s: float = math.radians(180.0)

    def __post_init__(self) -> None:
        check_drive_fields(dataclasses.asdict(self), source="JointDrive", joint=self.name)
        # Normalize types so equal drives compare equal whatever the YAML spelled.
        for f in _FLOAT_FIELDS:
            object.__setattr__(self, f, float(getattr(self, f)))
        lo, hi = self.position_limits_rad
        object.__setattr__(self, "position_limits_rad", (float(lo), float(hi)))

    def breakaway_torque_nm(self, joint_torque_nm: float) -> float:
        """Stiction (breakaway) torque tau_C + mu |tau| of eq. (4) at joint torque ``tau``."""
        return self.coulomb_friction_nm + self.torque_dependent_friction * abs(joint_torque_nm)


# field name -> (predicate, text of the accepted range)
_RULES: dict[str, tuple[Callable[[float], bool], str]] = {
    "motor_inertia_kgm2": (lambda x: x > 0, "> 0"),
    "stiffness_nm_per_rad": (lambda x: x > 0, "> 0"),
    "damping_nms_per_rad": (lambda x: x >= 0, ">= 0"),
    "viscous_friction_nms_per_rad": (lambda x: x >= 0, ">= 0"),
    "coulomb_friction_nm": (lambda x: x >= 0, ">= 0"),
    "torque_dependent_friction": (lambda x: 0 <= x < 1, "in [0, 1)"),
    "motor_torque_limit_nm": (lambda x: x > 0, "> 0"),
    "motor_encoder_counts_per_rad": (lambda x: x > 0, "> 0"),
    "link_encoder_counts_per_rad": (lambda x: x > 0, "> 0"),
    "torque_sensor_lsb_nm": (lambda x: x > 0, "> 0"),
    "max_velocity_rad_per_s": (lambda x: x > 0, "> 0"),
}
_FLOAT_FIELDS = tuple(_RULES)
FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(JointDrive))
OPTIONAL_FIELDS: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(JointDrive)
                                   if f.default is not dataclasses.MISSING}


def check_drive_fields(entry: dict[str, Any], source: str, joint: str) -> None:
    """Raise RobotModelError naming source, joint and field unless ``entry`` is a valid drive."""
    where = f"{source}: joint '{joint}'"
    unknown = sorted(set(entry) - set(FIELD_NAMES))
    if unknown:
        raise RobotModelError(f"{where}: unknown field(s) {unknown}; accepted fields are {list(FIELD_NAMES)}")
    missing = [f for f in FIELD_NAMES if f not in entry and f not in OPTIONAL_FIELDS]
    if missing:
        required = [f for f in FIELD_NAMES if f not in OPTIONAL_FIELDS]
        raise RobotModelError(f"{where}: missing field(s) {missing}; every joint needs all of {required}")
    entry = {**OPTIONAL_FIELDS, **entry}
    if not isinstance(entry["name"], str) or not entry["name"]:
        raise RobotModelError(f"{where}: field 'name' = {entry['name']!r}; expected a non-empty string")
    for field, (ok, accepted) in _RULES.items():
        value = entry[field]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RobotModelError(f"{where}: field '{field}' = {value!r} is not a number; expected a finite number {accepted}")
        if not math.isfinite(value) or not ok(value):
            raise RobotModelError(f"{where}: field '{field}' = {value!r} is out of range; expected a finite number {accepted}")
    limits = entry["position_limits_rad"]
    accepted = "a pair [lower, upper] of finite numbers with lower < upper"
    if not isinstance(limits, (list, tuple)) or len(limits) != 2:
        raise RobotModelError(f"{where}: field 'position_limits_rad' = {limits!r}; expected {accepted}")
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in limits) or not (
        limits[0] < limits[1]
    ):
        raise RobotModelError(f"{where}: field 'position_limits_rad' = {list(limits)!r} is out of range; expected {accepted}")


def parse_drives_yaml(text: str, source: str, joint_names: Sequence[str]) -> tuple[JointDrive, ...]:
    """Parse drive YAML ``text`` (``source`` names it in errors) for the URDF's ``joint_names``."""
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RobotModelError(f"{source}: not valid YAML: {exc}") from exc
    if not isinstance(doc, dict) or "joints" not in doc:
        raise RobotModelError(f"{source}: expected a mapping with a top-level 'joints:' list")
    extra = sorted(set(doc) - {"joints", "robot", "notes"})
    if extra:
        raise RobotModelError(f"{source}: unknown top-level key(s) {extra}; accepted are 'joints', 'robot', 'notes'")
    entries = doc["joints"]
    if not isinstance(entries, list):
        raise RobotModelError(f"{source}: 'joints' must be a list of per-joint mappings, got {type(entries).__name__}")
    if len(entries) != len(joint_names):
        raise RobotModelError(
            f"{source}: lists {len(entries)} joint(s) but the URDF has {len(joint_names)} movable joints "
            f"{list(joint_names)}; expected one entry per URDF joint, in URDF order"
        )
    drives = []
    for index, (entry, urdf_name) in enumerate(zip(entries, joint_names)):
        if not isinstance(entry, dict):
            raise RobotModelError(f"{source}: joints[{index}] is {type(entry).__name__}; expected a mapping of drive fields")
        label = entry.get("name", f"#{index}")
        if entry.get("name") != urdf_name:
            raise RobotModelError(
                f"{source}: joints[{index}] is named {entry.get('name')!r} but URDF joint {index} is '{urdf_name}'; "
                f"expected the URDF joint names in order {list(joint_names)}"
            )
        check_drive_fields(entry, source=source, joint=str(label))
        drives.append(JointDrive(**{**entry, "position_limits_rad": tuple(entry["position_limits_rad"])}))
    return tuple(drives)
