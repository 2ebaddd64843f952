"""Checks of a URDF's numbers before Pinocchio sees them.

urdfdom (Pinocchio's URDF parser) prints an error and drops an element it
cannot parse: a link with ``mass="nan"`` loads as a massless link, and a
negative mass or an inertia that no body can have loads as written.  So the
XML is checked first: every number that enters the dynamics must be finite;
masses > 0 on links that move, at most MAX_LINK_MASS_KG; inertia tensors
symmetric positive semi-definite with principal moments satisfying the
triangle inequality (I1 + I2 >= I3); joint axes non-zero; limits ordered.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET

import numpy as np

from .errors import RobotModelError, value_text

# A plain decimal number as urdfdom reads it (no inf/nan, no hex, no underscores).
_NUMBER = re.compile(r"^[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?$")
# Bounds far beyond any arm (a 100 t link, 1e6 kg m^2, 1 km offsets) that keep M(q) well scaled.
MAX_LINK_MASS_KG = 1e5
MAX_LINK_INERTIA_KGM2 = 1e6
MAX_OFFSET_M = 1e3
INERTIA_KEYS = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
# numeric attributes of a joint's child elements (urdfdom reads all of them)
_JOINT_NUMBERS = {
    "limit": ("lower", "upper", "effort", "velocity"),
    "dynamics": ("damping", "friction"),
    "safety_controller": ("soft_lower_limit", "soft_upper_limit", "k_position", "k_velocity"),
    "calibration": ("rising", "falling", "reference_position"),
    "mimic": ("multiplier", "offset"),
}
MOVABLE_TYPES = ("revolute", "continuous", "prismatic", "floating", "planar")


def _number(text: str | None, where: str) -> float:
    if text is None or not _NUMBER.match(text.strip()):
        raise RobotModelError(f"{where} = {value_text(text)}; expected a finite decimal number")
    x = float(text)
    if not math.isfinite(x):
        raise RobotModelError(f"{where} = {value_text(text)}; expected a finite decimal number")
    return x


def _vector(text: str | None, where: str, default: str = "0 0 0") -> np.ndarray:
    parts = (default if text is None else text).split()
    if len(parts) != 3 or not all(_NUMBER.match(p) and math.isfinite(float(p)) for p in parts):
        raise RobotModelError(f"{where} = {value_text(text)}; expected three finite decimal numbers")
    return np.array([float(p) for p in parts])


def _check_origin(parent: ET.Element, where: str) -> None:
    origin = parent.find("origin")
    if origin is None:
        return
    xyz = _vector(origin.get("xyz"), f"{where} <origin xyz>")
    _vector(origin.get("rpy"), f"{where} <origin rpy>")
    if np.max(np.abs(xyz)) > MAX_OFFSET_M:
        raise RobotModelError(f"{where} <origin xyz> = {value_text(origin.get('xyz'))}; expected offsets of "
                              f"at most {MAX_OFFSET_M:g} m")


def _moving_links(root: ET.Element) -> set[str]:
    """Links with a movable joint between them and the root of the tree."""
    parent_of: dict[str, tuple[str, str]] = {}
    for joint in root.findall("joint"):
        parent, child = joint.find("parent"), joint.find("child")
        if parent is not None and child is not None:
            parent_of[child.get("link", "")] = (parent.get("link", ""), joint.get("type", ""))
    moving: set[str] = set()
    for link in parent_of:
        seen, name = set(), link
        while name in parent_of and name not in seen:
            seen.add(name)
            name, kind = parent_of[name]
            if kind in MOVABLE_TYPES:
                moving.add(link)
                break
    return moving


def _check_inertial(link: ET.Element, where: str, moving: bool) -> None:
    inertial = link.find("inertial")
    if inertial is None:
        return
    _check_origin(inertial, f"{where} <inertial>")
    mass_el = inertial.find("mass")
    if mass_el is None:
        raise RobotModelError(f"{where}: <inertial> has no <mass value=...>")
    mass = _number(mass_el.get("value"), f"{where} <mass value>")
    if mass < 0 or mass > MAX_LINK_MASS_KG or (moving and mass == 0):
        low = "> 0 (the link moves)" if moving else ">= 0"
        raise RobotModelError(f"{where} <mass value> = {value_text(mass_el.get('value'))}; expected a mass "
                              f"{low} and at most {MAX_LINK_MASS_KG:g} kg")
    inertia_el = inertial.find("inertia")
    if inertia_el is None:
        raise RobotModelError(f"{where}: <inertial> has no <inertia ixx=... izz=...>")
    i = {k: _number(inertia_el.get(k), f"{where} <inertia {k}>") for k in INERTIA_KEYS}
    tensor = np.array([[i["ixx"], i["ixy"], i["ixz"]],
                       [i["ixy"], i["iyy"], i["iyz"]],
                       [i["ixz"], i["iyz"], i["izz"]]])
    moments = np.linalg.eigvalsh(tensor)
    tol = 1e-9 * max(float(np.max(np.abs(tensor))), 1e-300)
    shown = ", ".join(f"{k}={inertia_el.get(k)}" for k in INERTIA_KEYS)
    if moments[0] < -tol:
        raise RobotModelError(f"{where} <inertia {shown}>: not positive semi-definite (principal "
                              f"moment {moments[0]:.4g} kg m^2); expected the inertia tensor of a body "
                              "about its centre of mass")
    if moments[0] + moments[1] < moments[2] - tol:
        raise RobotModelError(f"{where} <inertia {shown}>: principal moments {moments[0]:.4g}, "
                              f"{moments[1]:.4g}, {moments[2]:.4g} kg m^2 break the triangle "
                              "inequality I1 + I2 >= I3 that every body satisfies")
    if moments[2] > MAX_LINK_INERTIA_KGM2:
        raise RobotModelError(f"{where} <inertia {shown}>: principal moment {moments[2]:.4g} kg m^2; "
                              f"expected at most {MAX_LINK_INERTIA_KGM2:g} kg m^2")


def _check_joint(joint: ET.Element, where: str) -> None:
    _check_origin(joint, where)
    kind = joint.get("type", "")
    axis = joint.find("axis")
    if axis is not None:
        xyz = _vector(axis.get("xyz"), f"{where} <axis xyz>", default="1 0 0")
        if kind in MOVABLE_TYPES and not np.linalg.norm(xyz) > 1e-9:
            raise RobotModelError(f"{where} <axis xyz> = {value_text(axis.get('xyz'))}; expected a non-zero "
                                  "direction")
    for tag, keys in _JOINT_NUMBERS.items():
        el = joint.find(tag)
        if el is None:
            continue
        values = {k: _number(el.get(k), f"{where} <{tag} {k}>") for k in keys if el.get(k) is not None}
        if tag == "limit":
            if "lower" in values and "upper" in values and values["lower"] > values["upper"]:
                raise RobotModelError(f"{where} <limit lower={value_text(el.get('lower'))} upper="
                                      f"{value_text(el.get('upper'))}>: expected lower <= upper")
            for k in ("effort", "velocity"):
                if values.get(k, 0.0) < 0:
                    raise RobotModelError(f"{where} <limit {k}> = {value_text(el.get(k))}; expected a "
                                          "number >= 0")


def check_urdf_numbers(text: str, source: str) -> None:
    """Raise RobotModelError naming the link/joint and attribute of the first bad number."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RobotModelError(f"{source}: not well-formed XML: {exc}") from exc
    if root.tag != "robot":
        raise RobotModelError(f"{source}: the root element is <{root.tag}>; expected <robot>")
    moving = _moving_links(root)
    for link in root.findall("link"):
        name = link.get("name", "")
        _check_inertial(link, f"{source}: link '{name}'", name in moving)
    for joint in root.findall("joint"):
        _check_joint(joint, f"{source}: joint '{joint.get('name', '')}'")
