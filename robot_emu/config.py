"""Configuration files of the emulator: robot model, gains file, scenario.

Layering: a YAML file gives the base, command-line flags override it.  Every
loader validates completely and raises ``ConfigError`` naming the file, the
entry and what would be accepted; nothing half-loaded is ever used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from joint_dsp.errors import JointDspError
from joint_dsp.gains import JointGains, validate_gains
from robot_controller import Move, RobotControllerError, Trajectory, TrajectoryError
from robot_controller.central import gains_from_dict, gains_to_dict, joint_plant_linear
from robot_model import RobotModel, RobotModelError

DEFAULT_GAINS_RESOURCE = "lwr7_gains.yaml"
GAINS_FILE_VERSION = 1


class ConfigError(ValueError):
    """A configuration file or option is wrong; the message says what and where."""


def load_model(urdf_path: str | None = None, drives_path: str | None = None) -> RobotModel:
    if (urdf_path is None) != (drives_path is None):
        raise ConfigError("--urdf and --drives go together: give both (any URDF plus its "
                          "drive-parameter YAML) or neither (the shipped lwr7)")
    try:
        return RobotModel.default() if urdf_path is None else RobotModel.from_files(urdf_path, drives_path)
    except (RobotModelError, OSError) as exc:
        raise ConfigError(str(exc)) from exc


def read_yaml(path: str | Path, what: str) -> Any:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc.strerror}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{what} {path} is not valid YAML: {exc}") from exc


@dataclass(frozen=True)
class GainsFile:
    """Per-axis gains with the design that produced them (persisted config)."""

    gains: tuple[JointGains, ...]
    bandwidth_hz: tuple[float, ...]
    design: str
    period_s: float = 1e-3
    derivative_filter_s: float = 5e-4
    source: str = "<memory>"

    def to_yaml(self, model: RobotModel, header: str = "") -> str:
        doc = {"version": GAINS_FILE_VERSION, "robot": model.name, "design": self.design,
               "period_s": self.period_s, "derivative_filter_s": self.derivative_filter_s,
               "axes": [{"name": name, "bandwidth_hz": float(bw),
                         **{k: float(v) for k, v in gains_to_dict(g).items()}}
                        for name, g, bw in zip(model.joint_names, self.gains, self.bandwidth_hz)]}
        return header + yaml.safe_dump(doc, sort_keys=False)


def parse_gains_file(doc: Any, model: RobotModel, source: str, *, validate: bool = True,
                     strict_passivity: bool = False) -> GainsFile:
    if not isinstance(doc, dict) or "axes" not in doc:
        raise ConfigError(f"{source}: a gains file is a mapping with an 'axes' list "
                          "(write one with `robot-emu gains --all --write FILE`)")
    if doc.get("version", GAINS_FILE_VERSION) != GAINS_FILE_VERSION:
        raise ConfigError(f"{source}: version {doc.get('version')!r}, this program reads "
                          f"version {GAINS_FILE_VERSION}")
    axes = doc["axes"]
    if not isinstance(axes, list) or len(axes) != model.n_joints:
        raise ConfigError(f"{source}: 'axes' must list {model.n_joints} entries "
                          f"({', '.join(model.joint_names)}), got "
                          f"{len(axes) if isinstance(axes, list) else type(axes).__name__}")
    period_s = _number(doc.get("period_s", 1e-3), f"{source}: period_s", positive=True)
    filter_s = _number(doc.get("derivative_filter_s", 5e-4), f"{source}: derivative_filter_s")
    gains, bandwidths = [], []
    for i, (entry, name) in enumerate(zip(axes, model.joint_names)):
        where = f"{source}: axes[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: must be a mapping of gains")
        if entry.get("name", name) != name:
            raise ConfigError(f"{where}: name {entry.get('name')!r} but the robot's axis {i + 1} "
                              f"is {name!r}")
        values = {k: v for k, v in entry.items() if k not in ("name", "bandwidth_hz")}
        try:
            g = gains_from_dict(values, where)
        except RobotControllerError as exc:
            raise ConfigError(str(exc)) from exc
        if validate:
            try:
                validate_gains(joint_plant_linear(model, i), g, strict_passivity=strict_passivity,
                               period_s=period_s, derivative_filter_s=filter_s)
            except JointDspError as exc:
                raise ConfigError(f"{where} ({name}): {exc}") from exc
        gains.append(g)
        bandwidths.append(float(entry.get("bandwidth_hz", math.nan)))
    return GainsFile(tuple(gains), tuple(bandwidths), str(doc.get("design", "unknown")),
                     period_s, filter_s, source)


def load_gains(path: str | None, model: RobotModel, *, strict_passivity: bool = False,
               validate: bool = True) -> GainsFile:
    """The gains file at ``path``, or the shipped default for the shipped robot."""
    if path is None:
        if model.name != "lwr7":
            raise ConfigError(f"no default gains for robot {model.name!r}: design them with "
                              "`robot-emu gains --all --write GAINS.yaml` and pass --gains GAINS.yaml")
        ref = resources.files("robot_emu") / "data" / DEFAULT_GAINS_RESOURCE
        return parse_gains_file(yaml.safe_load(ref.read_text()), model,
                                f"<default {DEFAULT_GAINS_RESOURCE}>",
                                strict_passivity=strict_passivity, validate=validate)
    return parse_gains_file(read_yaml(path, "gains file"), model, str(path),
                            strict_passivity=strict_passivity, validate=validate)


def _number(value: Any, where: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}: must be a finite number")
    if positive and value <= 0:
        raise ConfigError(f"{where} = {value!r}: must be > 0")
    return float(value)


def _axis_list(value: Any, n: int, where: str) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: axes must be a list of axis numbers 1..{n}")
    for a in value:
        if isinstance(a, bool) or not isinstance(a, int) or not 1 <= a <= n:
            raise ConfigError(f"{where}: axis {a!r} does not exist; axes are numbered 1..{n}")
    return tuple(a - 1 for a in value)


@dataclass
class Scenario:
    """What `robot-emu simulate` runs: set-points, duration and loop options."""

    initial_q2_rad: np.ndarray
    moves: list[Move]
    duration_s: float = 3.0
    variant: str = "fixed"
    friction: bool = True
    friction_compensation: bool = True
    sensor_noise: bool = False
    seed: int = 0
    extra: dict = field(default_factory=dict)

    def trajectory(self, model: RobotModel) -> Trajectory:
        try:
            return Trajectory(self.initial_q2_rad, self.moves, model.position_limits_rad)
        except TrajectoryError as exc:
            raise ConfigError(str(exc)) from exc


SCENARIO_KEYS = {"initial_q2_deg", "moves", "duration_s", "variant", "friction",
                 "friction_compensation", "sensor_noise", "seed", "gain_changes"}
GAIN_CHANGE_KEYS = {"at_s", "axis", "kp_nm_per_rad", "kd_nms_per_rad", "kt_nm_per_rad",
                    "ks_nms_per_rad"}
MOVE_KEYS = {"kind", "axes", "target_deg", "start_s", "duration_s"}


def parse_scenario(doc: Any, n_axes: int, source: str) -> Scenario:
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: a scenario is a mapping with keys {sorted(SCENARIO_KEYS)}")
    unknown = sorted(set(doc) - SCENARIO_KEYS)
    if unknown:
        raise ConfigError(f"{source}: unknown keys {unknown}; known: {sorted(SCENARIO_KEYS)}")
    initial = doc.get("initial_q2_deg", [0.0] * n_axes)
    if not isinstance(initial, list) or len(initial) != n_axes:
        raise ConfigError(f"{source}: initial_q2_deg must list {n_axes} angles in degrees")
    initial_rad = np.radians([_number(v, f"{source}: initial_q2_deg[{i}]")
                              for i, v in enumerate(initial)])
    moves = []
    for i, m in enumerate(doc.get("moves", []) or []):
        where = f"{source}: moves[{i}]"
        if not isinstance(m, dict) or set(m) - MOVE_KEYS:
            raise ConfigError(f"{where}: a move is a mapping with keys {sorted(MOVE_KEYS)}")
        axes = _axis_list(m.get("axes"), n_axes, where)
        targets = m.get("target_deg")
        if isinstance(targets, (int, float)) and not isinstance(targets, bool):
            targets = [targets] * len(axes)
        if not isinstance(targets, list) or len(targets) != len(axes):
            raise ConfigError(f"{where}: target_deg needs one angle per axis ({len(axes)})")
        try:
            moves.append(Move(kind=str(m.get("kind", "quintic")), axes=axes,
                              target_rad=tuple(math.radians(_number(t, f"{where}: target_deg"))
                                               for t in targets),
                              start_s=_number(m.get("start_s", 0.0), f"{where}: start_s"),
                              duration_s=_number(m.get("duration_s", 0.0), f"{where}: duration_s")))
        except TrajectoryError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
    variant = doc.get("variant", "fixed")
    if variant not in ("fixed", "float"):
        raise ConfigError(f"{source}: variant {variant!r}: must be 'fixed' or 'float'")
    flags = {}
    for key in ("friction", "friction_compensation", "sensor_noise"):
        if key in doc and not isinstance(doc[key], bool):
            raise ConfigError(f"{source}: {key} = {doc[key]!r}: must be true or false")
        flags[key] = doc.get(key, Scenario.__dataclass_fields__[key].default)
    changes = []
    for i, ch in enumerate(doc.get("gain_changes", []) or []):
        where = f"{source}: gain_changes[{i}]"
        if not isinstance(ch, dict) or set(ch) != GAIN_CHANGE_KEYS:
            raise ConfigError(f"{where}: a gain change is a mapping with exactly the keys "
                              f"{sorted(GAIN_CHANGE_KEYS)} (the robot controller uploads it "
                              f"over SDO at at_s)")
        axis = _axis_list([ch["axis"]], n_axes, where)[0]
        changes.append({"at_s": _number(ch["at_s"], f"{where}: at_s"), "axis": axis + 1,
                        **{k: _number(ch[k], f"{where}: {k}") for k in GAIN_CHANGE_KEYS
                           if k.endswith("_per_rad")}})
    return Scenario(initial_q2_rad=initial_rad, moves=moves, extra={"gain_changes": changes},
                    duration_s=_number(doc.get("duration_s", 3.0), f"{source}: duration_s",
                                       positive=True),
                    variant=variant, seed=int(doc.get("seed", 0)), **flags)


def default_scenario(n_axes: int) -> Scenario:
    """The main job: every axis moves by a quintic point-to-point move, then holds."""
    home_deg = [0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0][:n_axes] + [0.0] * max(0, n_axes - 7)
    delta_deg = [30.0, 20.0, 30.0, 25.0, 40.0, -30.0, 45.0][:n_axes] + [10.0] * max(0, n_axes - 7)
    target = tuple(math.radians(h + d) for h, d in zip(home_deg, delta_deg))
    return Scenario(initial_q2_rad=np.radians(home_deg),
                    moves=[Move("quintic", tuple(range(n_axes)), target, 0.2, 1.5)],
                    duration_s=3.0)


def axes_argument(text: str, n_axes: int) -> tuple[int, ...]:
    """'2' or '1,2,7' (1-based, as in the paper) -> 0-based axis tuple."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise ConfigError(f"--axes {text!r}: give axis numbers 1..{n_axes} separated by commas") from exc
    return _axis_list(values, n_axes, "--axes")


def floats_argument(text: str, name: str, count: int | None = None) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise ConfigError(f"{name} {text!r}: give numbers separated by commas") from exc
    if count is not None and len(values) not in (1, count):
        raise ConfigError(f"{name} {text!r}: give 1 value or {count}")
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{name} {text!r}: values must be finite")
    return values * count if count is not None and len(values) == 1 else values


def sequence_to_text(values: Sequence[float], fmt: str = "{:.4g}") -> str:
    return ", ".join(fmt.format(v) for v in values)
