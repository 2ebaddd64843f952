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
from typing import Any, Sequence

import yaml

from .errors import RobotModelError, value_text
from .yaml_loader import load_yaml, yaml_error_text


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


# Ranges that every real drive respects (reflected to the link side), from a hobby servo
# to the axis 1 of a heavy industrial robot.  Far outside them the later numerics break:
# 1e300 N m/rad overflows the gain validation, 1e-300 kg m^2 gives infinite plant matrices,
# a stiff spring on a tiny rotor needs millions of RK4 sub-steps per period.
# field name -> (lower, upper, lower bound included, unit)
_RANGES: dict[str, tuple[float, float, bool, str]] = {
    "motor_inertia_kgm2": (1e-6, 1e4, True, "kg m^2"),
    "stiffness_nm_per_rad": (1.0, 1e8, True, "N m/rad"),
    "damping_nms_per_rad": (0.0, 1e5, True, "N m s/rad"),
    "viscous_friction_nms_per_rad": (0.0, 1e5, True, "N m s/rad"),
    "coulomb_friction_nm": (0.0, 1e5, True, "N m"),
    "torque_dependent_friction": (0.0, 1.0, True, ""),
    "motor_torque_limit_nm": (1e-3, 1e5, True, "N m"),
    "motor_encoder_counts_per_rad": (1.0, 1e12, True, "counts/rad"),
    "link_encoder_counts_per_rad": (1.0, 1e12, True, "counts/rad"),
    "torque_sensor_lsb_nm": (1e-9, 1e3, True, "N m"),
    "max_velocity_rad_per_s": (1e-3, 1e3, True, "rad/s"),
}
# mu: upper bound excluded, mu < 1
_UPPER_EXCLUDED = {"torque_dependent_friction"}
# Revolute travel: at most one turn either way (UR-style +-360 deg joints).
POSITION_LIMIT_RAD = 2.0 * math.pi
# The 1 ms joint loop samples at 1 kHz: a joint mode above its 500 Hz Nyquist frequency
# cannot be controlled, and the plant would need more RK4 sub-steps than a period allows.
MAX_JOINT_MODE_RAD_PER_S = 2.0 * math.pi * 500.0
# Damping and viscous friction act on the rotor with rate (d + f_v) / J: a mechanical time
# constant below one 1 ms period is not a real drive, and RK4 at one sub-step needs rate h < 2.7.
MAX_DAMPING_RATE_PER_S = 1e3


def _accepted(field: str) -> str:
    lo, hi, lo_in, unit = _RANGES[field]
    left = "[" if lo_in else "("
    right = ")" if field in _UPPER_EXCLUDED else "]"
    unit = f" {unit}" if unit else ""
    return f"in {left}{lo:g}, {hi:g}{right}{unit}"


def _in_range(field: str, x: float) -> bool:
    lo, hi, lo_in, _ = _RANGES[field]
    above = x >= lo if lo_in else x > lo
    below = x < hi if field in _UPPER_EXCLUDED else x <= hi
    return above and below


def finite_number(value: Any) -> float | None:
    """``value`` as a finite float, or None for bools, non-numbers, non-finite and huge ints."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        x = float(value)
    except OverflowError:  # an int beyond the float range
        return None
    return x if math.isfinite(x) else None


_FLOAT_FIELDS = tuple(_RANGES)
FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(JointDrive))
OPTIONAL_FIELDS: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(JointDrive)
                                   if f.default is not dataclasses.MISSING}


def check_drive_fields(entry: dict[str, Any], source: str, joint: str) -> None:
    """Raise RobotModelError naming source, joint and field unless ``entry`` is a valid drive."""
    where = f"{source}: joint '{joint}'"
    unknown = sorted(set(entry) - set(FIELD_NAMES), key=str)
    if unknown:
        raise RobotModelError(f"{where}: unknown field(s) {', '.join(map(value_text, unknown))}; "
                              f"accepted fields are {list(FIELD_NAMES)}")
    missing = [f for f in FIELD_NAMES if f not in entry and f not in OPTIONAL_FIELDS]
    if missing:
        required = [f for f in FIELD_NAMES if f not in OPTIONAL_FIELDS]
        raise RobotModelError(f"{where}: missing field(s) {missing}; every joint needs all of {required}")
    entry = {**OPTIONAL_FIELDS, **entry}
    if not isinstance(entry["name"], str) or not entry["name"]:
        raise RobotModelError(f"{where}: field 'name' = {value_text(entry['name'])}; expected a non-empty string")
    values = {}
    for field in _RANGES:
        value = entry[field]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RobotModelError(f"{where}: field '{field}' = {value_text(value)} is not a number; "
                                  f"expected a finite number {_accepted(field)}")
        x = finite_number(value)
        if x is None or not _in_range(field, x):
            raise RobotModelError(f"{where}: field '{field}' = {value_text(value)} is out of range; "
                                  f"expected a finite number {_accepted(field)}")
        values[field] = x
    limits = entry["position_limits_rad"]
    accepted = (f"a pair [lower, upper] of finite numbers with lower < upper, both in "
                f"[{-POSITION_LIMIT_RAD:.6g}, {POSITION_LIMIT_RAD:.6g}] rad (one turn either way)")
    if not isinstance(limits, (list, tuple)) or len(limits) != 2:
        raise RobotModelError(f"{where}: field 'position_limits_rad' = {value_text(limits)}; expected {accepted}")
    lo, hi = (finite_number(x) for x in limits)
    if lo is None or hi is None or not -POSITION_LIMIT_RAD <= lo < hi <= POSITION_LIMIT_RAD:
        raise RobotModelError(f"{where}: field 'position_limits_rad' = {value_text(list(limits))} is out of range; "
                              f"expected {accepted}")
    k, j = values["stiffness_nm_per_rad"], values["motor_inertia_kgm2"]
    mode = math.sqrt(k / j)
    if mode > MAX_JOINT_MODE_RAD_PER_S:
        raise RobotModelError(
            f"{where}: fields 'stiffness_nm_per_rad' = {k:g} and 'motor_inertia_kgm2' = {j:g} give a "
            f"locked-link joint mode sqrt(k/J) = {mode:.4g} rad/s ({mode / (2 * math.pi):.4g} Hz); "
            f"expected at most {MAX_JOINT_MODE_RAD_PER_S:.4g} rad/s (500 Hz, the Nyquist frequency "
            f"of the 1 ms joint loop)")
    rate = (values["damping_nms_per_rad"] + values["viscous_friction_nms_per_rad"]) / j
    if rate > MAX_DAMPING_RATE_PER_S:
        raise RobotModelError(
            f"{where}: fields 'damping_nms_per_rad' + 'viscous_friction_nms_per_rad' = "
            f"{values['damping_nms_per_rad'] + values['viscous_friction_nms_per_rad']:g} over "
            f"'motor_inertia_kgm2' = {j:g} is a damping rate of {rate:.4g} 1/s; expected at most "
            f"{MAX_DAMPING_RATE_PER_S:g} 1/s (a mechanical time constant of at least one 1 ms period)")


def parse_drives_yaml(text: str, source: str, joint_names: Sequence[str]) -> tuple[JointDrive, ...]:
    """Parse drive YAML ``text`` (``source`` names it in errors) for the URDF's ``joint_names``."""
    try:
        doc = load_yaml(text)
    except yaml.YAMLError as exc:
        raise RobotModelError(f"{source}: not valid YAML: {yaml_error_text(exc)}") from exc
    if not isinstance(doc, dict) or "joints" not in doc:
        raise RobotModelError(f"{source}: expected a mapping with a top-level 'joints:' list")
    extra = sorted(set(doc) - {"joints", "robot", "notes"}, key=str)
    if extra:
        raise RobotModelError(f"{source}: unknown top-level key(s) {', '.join(map(value_text, extra))}; "
                              "accepted are 'joints', 'robot', 'notes'")
    if not isinstance(doc.get("robot", ""), str):
        raise RobotModelError(f"{source}: 'robot' = {value_text(doc['robot'])}; expected the robot's name")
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
                f"{source}: joints[{index}] is named {value_text(entry.get('name'))} but URDF joint {index} is '{urdf_name}'; "
                f"expected the URDF joint names in order {list(joint_names)}"
            )
        check_drive_fields(entry, source=source, joint=str(label))
        drives.append(JointDrive(**{**entry, "position_limits_rad": tuple(entry["position_limits_rad"])}))
    return tuple(drives)
