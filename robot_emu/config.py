"""Configuration files of the emulator: robot model, gains file, scenario.

Layering: a YAML file gives the base, command-line flags override it.  Every
loader validates completely and raises ``ConfigError`` naming the file, the
entry and what would be accepted; nothing half-loaded is ever used.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from joint_dsp.errors import JointDspError
from joint_dsp.gains import (DEFAULT_DERIVATIVE_FILTER_S, DEFAULT_PERIOD_S, JointGains,
                             validate_gains)
from robot_controller import GainSchedule, Move, RobotControllerError, Trajectory, TrajectoryError
from robot_controller.central import CentralTerms, gains_from_dict, gains_to_dict, joint_plant_linear
from robot_controller.arm_check import checked_whole_arm
from robot_controller.trajectory import MOVE_KINDS
from robot_model import RobotModel, RobotModelError
from robot_model.drives import finite_number
from robot_model.errors import value_text
from robot_model.yaml_loader import dump_yaml, load_yaml, yaml_error_text
from robot_emu.errors import ConfigError

DEFAULT_GAINS_RESOURCE = "lwr7_gains.yaml"
GAINS_FILE_VERSION = 1
# The joint loop of every run (simulate and launch) and its velocity filter.
PERIOD_S = DEFAULT_PERIOD_S
DERIVATIVE_FILTER_S = DEFAULT_DERIVATIVE_FILTER_S
# Longest run that ends: its trace (15 signals x 7 axes, ~0.8 kB per 1 ms cycle) is held
# in memory, ~0.5 GB at 600 s, and writing it as CSV takes a few times that.
MAX_DURATION_S = 600.0
# a configuration file is a few kB; anything this large is not one (e.g. /dev/zero)
MAX_FILE_BYTES = 16 << 20
MAX_SEED = 2**64 - 1
# |gain| in N m/rad or N m s/rad: far beyond any drive (1e5 N m saturates at 1e-7 rad), and
# small enough that the stability conditions' products (e.g. (kS k - kT d)^2) stay finite
MAX_GAIN = 1e12


def load_model(urdf_path: str | None = None, drives_path: str | None = None) -> RobotModel:
    if (urdf_path is None) != (drives_path is None):
        raise ConfigError("--urdf and --drives go together: give both (any URDF plus its "
                          "drive-parameter YAML) or neither (the shipped lwr7)")
    try:
        return RobotModel.default() if urdf_path is None else RobotModel.from_files(urdf_path, drives_path)
    except (RobotModelError, OSError) as exc:
        raise ConfigError(str(exc)) from exc


def read_text(path: str | Path, what: str) -> str:
    """The UTF-8 text of a configuration file; ConfigError if unreadable, binary or huge."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        raise ConfigError(f"cannot read {what} {path}: {getattr(exc, 'strerror', None) or exc}") from exc
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"{what} {path} is larger than {MAX_FILE_BYTES >> 20} MiB; expected a "
                          "text file of a few kB")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {path} is not UTF-8 text (byte {data[exc.start]:#04x} at offset "
                          f"{exc.start}); expected a text file, not a binary one") from exc


def parse_yaml(text: str, what: str, path: str | Path) -> Any:
    try:
        return load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{what} {path} is not valid YAML: {yaml_error_text(exc)}") from exc


def read_yaml(path: str | Path, what: str) -> Any:
    return parse_yaml(read_text(path, what), what, path)


@dataclass(frozen=True)
class GainsFile:
    """Per-axis gains with the design that produced them (persisted config)."""

    gains: tuple[JointGains, ...]
    bandwidth_hz: tuple[float, ...]
    design: str
    period_s: float = PERIOD_S
    derivative_filter_s: float = DERIVATIVE_FILTER_S
    source: str = "<memory>"

    def to_yaml(self, model: RobotModel, header: str = "") -> str:
        doc = {"version": GAINS_FILE_VERSION, "robot": model.name, "design": self.design,
               "period_s": self.period_s, "derivative_filter_s": self.derivative_filter_s,
               "axes": [{"name": name, "bandwidth_hz": float(bw),
                         **{k: float(v) for k, v in gains_to_dict(g).items()}}
                        for name, g, bw in zip(model.joint_names, self.gains, self.bandwidth_hz)]}
        return header + dump_yaml(doc, sort_keys=False)


GAINS_FILE_KEYS = ("version", "robot", "design", "period_s", "derivative_filter_s", "axes")
GAIN_KEYS = ("kp_nm_per_rad", "kd_nms_per_rad", "kt_nm_per_rad", "ks_nms_per_rad")


def _same_time(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


def parse_gains_file(doc: Any, model: RobotModel, source: str, *, period_s: float = PERIOD_S,
                     derivative_filter_s: float = DERIVATIVE_FILTER_S, validate: bool = True,
                     strict_passivity: bool = False) -> GainsFile:
    """Gains for ``model``, validated at the run's ``period_s`` and ``derivative_filter_s``.

    Gains are stable only at the sampling they were validated for, so a file that
    names another period or filter is refused rather than run at this one.
    """
    if not isinstance(doc, dict) or "axes" not in doc:
        raise ConfigError(f"{source}: a gains file is a mapping with an 'axes' list "
                          "(write one with `robot-emu gains --all --write FILE`)")
    unknown = sorted(set(doc) - set(GAINS_FILE_KEYS), key=str)
    if unknown:
        raise ConfigError(f"{source}: unknown keys {', '.join(map(value_text, unknown))}; "
                          f"known: {list(GAINS_FILE_KEYS)}")
    version = doc.get("version", GAINS_FILE_VERSION)
    if isinstance(version, bool) or not isinstance(version, int) or version != GAINS_FILE_VERSION:
        raise ConfigError(f"{source}: version {value_text(version)}, this program reads "
                          f"version {GAINS_FILE_VERSION}")
    for key in ("robot", "design"):
        if key in doc and not isinstance(doc[key], str):
            raise ConfigError(f"{source}: {key} = {value_text(doc[key])}: must be a string")
    axes = doc["axes"]
    if not isinstance(axes, list) or len(axes) != model.n_joints:
        raise ConfigError(f"{source}: 'axes' must list {model.n_joints} entries "
                          f"({', '.join(model.joint_names)}), got "
                          f"{len(axes) if isinstance(axes, list) else type(axes).__name__}")
    file_period_s = _number(doc.get("period_s", period_s), f"{source}: period_s", positive=True)
    if not _same_time(file_period_s, period_s):
        raise ConfigError(
            f"{source}: period_s = {file_period_s:g} s, but the joints run every {period_s:g} s; "
            f"gains are only stable at the period they were designed and validated for: design "
            f"gains for {period_s * 1e3:g} ms with `robot-emu gains --all --write FILE`, or set "
            f"period_s: {period_s:g} to have these validated at {period_s * 1e3:g} ms")
    file_filter_s = _number(doc.get("derivative_filter_s", derivative_filter_s),
                            f"{source}: derivative_filter_s")
    if not _same_time(file_filter_s, derivative_filter_s):
        raise ConfigError(
            f"{source}: derivative_filter_s = {file_filter_s:g} s, but the joints filter "
            f"velocities with {derivative_filter_s:g} s; gains are only stable with the filter "
            f"they were validated with: design them again with `robot-emu gains --all --write "
            f"FILE`, or set derivative_filter_s: {derivative_filter_s:g} to have these validated "
            f"with it")
    gains, bandwidths = [], []
    for i, (entry, name) in enumerate(zip(axes, model.joint_names)):
        where = f"{source}: axes[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: must be a mapping of gains")
        if entry.get("name", name) != name:
            raise ConfigError(f"{where}: name {value_text(entry.get('name'))} but the robot's "
                              f"axis {i + 1} is {name!r}")
        values = {k: v for k, v in entry.items() if k not in ("name", "bandwidth_hz")}
        for key in GAIN_KEYS:
            if key in values:
                _gain(values[key], f"{where}: {key}")
        try:
            g = gains_from_dict(values, where)
        except RobotControllerError as exc:
            raise ConfigError(str(exc)) from exc
        if validate:
            try:
                validate_gains(joint_plant_linear(model, i), g, strict_passivity=strict_passivity,
                               period_s=period_s, derivative_filter_s=derivative_filter_s)
            except JointDspError as exc:
                raise ConfigError(f"{where} ({name}): {exc}") from exc
        gains.append(g)
        bandwidths.append(_number(entry["bandwidth_hz"], f"{where}: bandwidth_hz", positive=True)
                          if "bandwidth_hz" in entry else math.nan)
    if validate:
        arm = checked_whole_arm(model, gains, period_s=period_s,
                                derivative_filter_s=derivative_filter_s)
        if not arm.stable:
            raise ConfigError(f"{source}: gains {arm.instability()}; design them with the arm "
                              "in view: `robot-emu gains --all --write FILE`")
    return GainsFile(tuple(gains), tuple(bandwidths), doc.get("design", "unknown"),
                     period_s, derivative_filter_s, source)


def load_gains(path: str | None, model: RobotModel, *, period_s: float = PERIOD_S,
               derivative_filter_s: float = DERIVATIVE_FILTER_S, strict_passivity: bool = False,
               validate: bool = True) -> GainsFile:
    """The gains file at ``path``, or the shipped default for the shipped robot.

    ``period_s`` and ``derivative_filter_s`` are the run's: the gains are
    validated at them, and a file designed for other ones is refused.
    """
    timing = dict(period_s=period_s, derivative_filter_s=derivative_filter_s,
                  strict_passivity=strict_passivity, validate=validate)
    if path is None:
        if model.name != "lwr7":
            raise ConfigError(f"no default gains for robot {model.name!r}: design them with "
                              "`robot-emu gains --all --write GAINS.yaml` and pass --gains GAINS.yaml")
        ref = resources.files("robot_emu") / "data" / DEFAULT_GAINS_RESOURCE
        return parse_gains_file(load_yaml(ref.read_text()), model,
                                f"<default {DEFAULT_GAINS_RESOURCE}>", **timing)
    return parse_gains_file(read_yaml(path, "gains file"), model, str(path), **timing)


def check_gain_schedule(model: RobotModel, axis: int, schedule: GainSchedule, where: str, *,
                        period_s: float = PERIOD_S,
                        derivative_filter_s: float = DERIVATIVE_FILTER_S) -> None:
    """Each of ``schedule``'s gain sets validated where it runs: over its inertia interval,
    clipped to axis ``axis``'s (0-based) own range, as the joint checks it at the commit.
    ConfigError naming the set; an interval outside the range is one too."""
    own = joint_plant_linear(model, axis)
    for i, gains in enumerate(schedule.gains):
        plant = own.within(schedule.edges_kgm2[i], schedule.edges_kgm2[i + 1])
        name = f"{where} of axis {axis + 1}, gains[{i}]"
        if plant is None:
            raise ConfigError(f"{name}: its interval [{schedule.edges_kgm2[i]:.4g}, "
                              f"{schedule.edges_kgm2[i + 1]:.4g}] kg m^2 lies outside the axis's "
                              f"m_ii range [{own.link_inertia_min_kgm2:.4g}, "
                              f"{own.link_inertia_max_kgm2:.4g}] kg m^2")
        try:
            validate_gains(plant, gains, period_s=period_s, derivative_filter_s=derivative_filter_s)
        except JointDspError as exc:
            raise ConfigError(f"{name} (m_ii in [{plant.link_inertia_min_kgm2:.4g}, "
                              f"{plant.link_inertia_max_kgm2:.4g}] kg m^2): {exc}") from exc


def scenario_schedules(model: RobotModel, scenario: "Scenario", *, validate: bool = True,
                       period_s: float = PERIOD_S,
                       derivative_filter_s: float = DERIVATIVE_FILTER_S) -> dict:
    """The scenario's gain schedules by 0-based axis, each set checked over its interval
    (``check_gain_schedule``) unless ``validate`` is off."""
    if validate:
        for axis, schedule in scenario.gain_schedules:
            check_gain_schedule(model, axis - 1, schedule,
                                f"{scenario.source or 'scenario'}: gain_schedules",
                                period_s=period_s, derivative_filter_s=derivative_filter_s)
    return {axis - 1: schedule for axis, schedule in scenario.gain_schedules}


def check_feedforward_torque(trajectory, model, period_s: float) -> None:
    """With feed-forward COMMAND carries the planned motion's inverse dynamics; a move
    that needs more than the field holds (or than the motor gives) is refused before
    anything starts, naming where, rather than faulting the run when it gets there."""
    from robot_bus.frames import BUS_TORQUE_RANGE_NM
    central = CentralTerms(model)
    lo, hi = BUS_TORQUE_RANGE_NM
    limit = np.array([d.motor_torque_limit_nm for d in model.drives])
    for i, move in enumerate(trajectory.moves):
        if move.kind == "step":
            continue
        n = int(math.ceil(move.duration_s / period_s))
        first = int(math.floor(move.start_s / period_s))
        for k in range(first, first + n + 1):
            _q, torque, _v = central.setpoint(trajectory, k * period_s, True)
            over = np.nonzero((np.abs(torque) > limit) | (torque < lo) | (torque > hi))[0]
            if over.size:
                a = int(over[0])
                raise ConfigError(
                    f"moves[{i}] ({move.kind}, axis {a + 1}): at {k * period_s:.3f} s the "
                    f"planned motion needs {torque[a]:.1f} N m on axis {a + 1} (inverse "
                    f"dynamics), beyond its motor's {limit[a]:g} N m; move more slowly "
                    f"(a longer duration_s) or set feedforward: false for the paper's "
                    f"set-point law")


def _number(value: Any, where: str, *, positive: bool = False, minimum: float | None = None,
            maximum: float | None = None) -> float:
    x = finite_number(value)
    if x is None:
        raise ConfigError(f"{where} = {value_text(value)}: must be a finite number")
    if positive and x <= 0:
        raise ConfigError(f"{where} = {value_text(value)}: must be > 0")
    if minimum is not None and x < minimum:
        raise ConfigError(f"{where} = {value_text(value)}: must be >= {minimum:g}")
    if maximum is not None and x > maximum:
        raise ConfigError(f"{where} = {value_text(value)}: must be <= {maximum:g}")
    return x


def _gain(value: Any, where: str) -> float:
    return _number(value, where, minimum=-MAX_GAIN, maximum=MAX_GAIN)


def check_duration(value: Any, where: str) -> float:
    """A run's duration: at least one period, at most MAX_DURATION_S.

    ``where`` names it with its value, e.g. 's.yaml: duration_s = 5' or '--duration-s 5'.
    """
    x = finite_number(value)
    if x is None or not PERIOD_S <= x <= MAX_DURATION_S:
        raise ConfigError(
            f"{where}: must be a number of seconds from {PERIOD_S:g} (one {PERIOD_S * 1e3:g} ms "
            f"period) to {MAX_DURATION_S:g} ({MAX_DURATION_S / 60:g} min, a trace of about "
            f"0.5 GB, which is held in memory); to run longer, `robot-emu launch --hold` holds "
            f"until Ctrl-C and records nothing")
    return x


def _axis_list(value: Any, n: int, where: str) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: axes must be a list of axis numbers 1..{n}")
    for a in value:
        if isinstance(a, bool) or not isinstance(a, int) or not 1 <= a <= n:
            raise ConfigError(f"{where}: axis {value_text(a)} does not exist; axes are numbered "
                              f"1..{n}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where}: axes {value} list an axis twice; list each axis once")
    return tuple(a - 1 for a in value)


def _exact_degrees(x_rad: float) -> float:
    """The degrees that parse back (math.radians) to exactly ``x_rad``, where a double
    does; else the nearest: a scenario written out and read back is the same scenario."""
    d = math.degrees(x_rad)
    for candidate in (d, math.nextafter(d, math.inf), math.nextafter(d, -math.inf)):
        if math.radians(candidate) == x_rad:
            return candidate
    return d


@dataclass(frozen=True)
class GainChange:
    """New gains for one axis, uploaded by the robot controller over SDO at ``at_s``."""

    at_s: float
    axis: int                  # 1-based, as on the bus
    gains: JointGains


COMMAND_MODES = ("track", "hold")                          # COMMAND's mode byte
NMT_COMMANDS = ("start", "stop", "pre_operational")       # to one joint, while running


@dataclass(frozen=True)
class TimelineCommand:
    """What the robot controller does at ``at_s`` besides its set-points: COMMAND's
    mode from then on (``mode``), or an NMT command to one joint (``nmt`` and ``axis``)."""

    at_s: float
    mode: str | None = None          # COMMAND_MODES
    nmt: str | None = None           # NMT_COMMANDS
    axis: int | None = None          # 1-based: the joint the NMT command is for

    def to_doc(self) -> dict:
        if self.mode is not None:
            return {"at_s": self.at_s, "mode": self.mode}
        return {"at_s": self.at_s, "nmt": self.nmt, "node": f"joint-{self.axis}"}


@dataclass(frozen=True)
class Scenario:
    """What a run does: set-points, duration and loop options.

    ``to_doc`` writes the mapping ``parse_scenario`` reads, exactly: a scenario handed
    to another process as JSON is bit for bit the one this process runs."""

    initial_q2_rad: tuple[float, ...]
    moves: tuple[Move, ...]
    duration_s: float = 3.0
    variant: str = "fixed"
    friction: bool = True
    friction_compensation: bool = True
    sensor_noise: bool = False
    seed: int = 0
    # COMMAND carries the planned velocity and the model's inverse dynamics (off: the
    # paper's set-point law, g(q2d) only)
    feedforward: bool = True
    gain_changes: tuple[GainChange, ...] = ()
    commands: tuple[TimelineCommand, ...] = ()
    # gains scheduled on m_ii(q2d) (Fig. 7): (1-based axis, its schedule)
    gain_schedules: tuple[tuple[int, GainSchedule], ...] = ()
    source: str = field(default="", compare=False)   # the file it came from, for messages

    def __post_init__(self):
        object.__setattr__(self, "initial_q2_rad", tuple(float(v) for v in self.initial_q2_rad))
        object.__setattr__(self, "moves", tuple(self.moves))
        object.__setattr__(self, "gain_changes", tuple(self.gain_changes))
        object.__setattr__(self, "commands", tuple(self.commands))
        object.__setattr__(self, "gain_schedules", tuple(self.gain_schedules))

    def trajectory(self, model: RobotModel) -> Trajectory:
        try:
            return Trajectory(self.initial_q2_rad, self.moves, model.position_limits_rad)
        except TrajectoryError as exc:
            raise ConfigError(f"{self.source}: {exc}" if self.source else str(exc)) from exc

    def to_doc(self) -> dict:
        """The scenario as the YAML/JSON mapping parse_scenario reads."""
        return {"initial_q2_deg": [_exact_degrees(v) for v in self.initial_q2_rad],
                "moves": [{"kind": m.kind, "axes": [a + 1 for a in m.axes],
                           "target_deg": [_exact_degrees(t) for t in m.target_rad],
                           "start_s": m.start_s, "duration_s": m.duration_s} for m in self.moves],
                "duration_s": self.duration_s, "variant": self.variant, "friction": self.friction,
                "friction_compensation": self.friction_compensation,
                "sensor_noise": self.sensor_noise, "seed": self.seed,
                "feedforward": self.feedforward,
                "gain_changes": [{"at_s": ch.at_s, "axis": ch.axis, **asdict(ch.gains)}
                                 for ch in self.gain_changes],
                "commands": [c.to_doc() for c in self.commands],
                "gain_schedules": [{"axis": axis, "edges_kgm2": list(sch.edges_kgm2),
                                    "gains": [gains_to_dict(g) for g in sch.gains]}
                                   for axis, sch in self.gain_schedules]}


SCENARIO_KEYS = {"initial_q2_deg", "moves", "duration_s", "variant", "friction",
                 "friction_compensation", "sensor_noise", "seed", "gain_changes", "commands",
                 "gain_schedules", "feedforward"}
GAIN_SCHEDULE_KEYS = {"axis", "edges_kgm2", "gains"}
GAIN_CHANGE_KEYS = {"at_s", "axis", "kp_nm_per_rad", "kd_nms_per_rad", "kt_nm_per_rad",
                    "ks_nms_per_rad"}
MOVE_KEYS = {"kind", "axes", "target_deg", "start_s", "duration_s"}


def _list(doc: dict, key: str, where: str, what: str) -> list:
    value = doc.get(key)
    if value is None:
        return []
    if not isinstance(value, list):
        raise ConfigError(f"{where}: {key} = {value_text(value)}: must be a list of {what}")
    return value


def _time(value: Any, where: str) -> float:
    """A time within a run: from 0 to MAX_DURATION_S seconds."""
    return _number(value, where, minimum=0.0, maximum=MAX_DURATION_S)


def parse_scenario(doc: Any, n_axes: int, source: str) -> Scenario:
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: a scenario is a mapping with keys {sorted(SCENARIO_KEYS)}")
    unknown = sorted(set(doc) - SCENARIO_KEYS, key=str)
    if unknown:
        raise ConfigError(f"{source}: unknown keys {', '.join(map(value_text, unknown))}; "
                          f"known: {sorted(SCENARIO_KEYS)}")
    initial = doc.get("initial_q2_deg", [0.0] * n_axes)
    if not isinstance(initial, list) or len(initial) != n_axes:
        raise ConfigError(f"{source}: initial_q2_deg = {value_text(initial)}: must list {n_axes} "
                          "angles in degrees")
    initial_rad = tuple(math.radians(_number(v, f"{source}: initial_q2_deg[{i}]"))
                        for i, v in enumerate(initial))
    moves = []
    for i, m in enumerate(_list(doc, "moves", source, f"moves (mappings with keys {sorted(MOVE_KEYS)})")):
        where = f"{source}: moves[{i}]"
        if not isinstance(m, dict) or set(m) - MOVE_KEYS:
            raise ConfigError(f"{where}: a move is a mapping with keys {sorted(MOVE_KEYS)}")
        kind = m.get("kind", "quintic")
        if not isinstance(kind, str) or kind not in MOVE_KINDS:
            raise ConfigError(f"{where}: kind = {value_text(kind)}: must be one of {MOVE_KINDS}")
        axes = _axis_list(m.get("axes"), n_axes, where)
        targets = m.get("target_deg")
        if isinstance(targets, (int, float)) and not isinstance(targets, bool):
            targets = [targets] * len(axes)
        if not isinstance(targets, list) or len(targets) != len(axes):
            raise ConfigError(f"{where}: target_deg = {value_text(targets)}: needs one angle in "
                              f"degrees per axis ({len(axes)})")
        try:
            moves.append(Move(kind=kind, axes=axes,
                              target_rad=tuple(math.radians(_number(t, f"{where}: target_deg[{j}]"))
                                               for j, t in enumerate(targets)),
                              start_s=_time(m.get("start_s", 0.0), f"{where}: start_s"),
                              duration_s=_time(m.get("duration_s", 0.0), f"{where}: duration_s")))
        except TrajectoryError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
    variant = doc.get("variant", "fixed")
    if not isinstance(variant, str) or variant not in ("fixed", "float"):
        raise ConfigError(f"{source}: variant {value_text(variant)}: must be 'fixed' or 'float'")
    flags = {}
    for key in ("friction", "friction_compensation", "sensor_noise", "feedforward"):
        if key in doc and not isinstance(doc[key], bool):
            raise ConfigError(f"{source}: {key} = {value_text(doc[key])}: must be true or false")
        flags[key] = doc.get(key, Scenario.__dataclass_fields__[key].default)
    changes = []
    for i, ch in enumerate(_list(doc, "gain_changes", source, "gain changes")):
        where = f"{source}: gain_changes[{i}]"
        if not isinstance(ch, dict) or set(ch) != GAIN_CHANGE_KEYS:
            raise ConfigError(f"{where}: a gain change is a mapping with exactly the keys "
                              f"{sorted(GAIN_CHANGE_KEYS)} (the robot controller uploads it "
                              f"over SDO at at_s)")
        axis = _axis_list([ch["axis"]], n_axes, where)[0]
        changes.append(GainChange(
            _time(ch["at_s"], f"{where}: at_s"), axis + 1,
            JointGains(**{k: _gain(ch[k], f"{where}: {k}") for k in sorted(GAIN_CHANGE_KEYS)
                          if k.endswith("_per_rad")})))
    commands = [_timeline_command(c, f"{source}: commands[{i}]", n_axes)
                for i, c in enumerate(_list(doc, "commands", source, "commands ({at_s, mode} "
                                            "or {at_s, nmt, node})"))]
    schedules = [_gain_schedule(sch, f"{source}: gain_schedules[{i}]", n_axes)
                 for i, sch in enumerate(_list(doc, "gain_schedules", source,
                                               "gain schedules ({axis, edges_kgm2, gains})"))]
    axes = [a for a, _ in schedules]
    if len(set(axes)) != len(axes):
        raise ConfigError(f"{source}: gain_schedules: axis {max(axes, key=axes.count)} has "
                          "two schedules; one per axis")
    duration = doc.get("duration_s", 3.0)
    seed = doc.get("seed", 0)
    return Scenario(initial_q2_rad=initial_rad, moves=moves, gain_changes=changes,
                    gain_schedules=schedules,
                    commands=sorted(commands, key=lambda c: c.at_s),
                    duration_s=check_duration(duration, f"{source}: duration_s = {value_text(duration)}"),
                    variant=variant, seed=check_seed(seed, f"{source}: seed = {value_text(seed)}"),
                    source=source, **flags)


def _gain_schedule(doc: Any, where: str, n_axes: int) -> tuple[int, GainSchedule]:
    """{axis, edges_kgm2: [e0 < e1 < ...], gains: [one set per interval]}."""
    if not isinstance(doc, dict) or set(doc) != GAIN_SCHEDULE_KEYS:
        raise ConfigError(f"{where}: a gain schedule is a mapping with exactly the keys "
                          f"{sorted(GAIN_SCHEDULE_KEYS)}: gains[i] runs while m_ii(q2d) is in "
                          "[edges_kgm2[i], edges_kgm2[i + 1]] (write one with tools/paper_figures.py)")
    axis = _axis_list([doc["axis"]], n_axes, where)[0] + 1
    edges, gains = doc["edges_kgm2"], doc["gains"]
    if not isinstance(edges, list) or not isinstance(gains, list) \
            or len(edges) != len(gains) + 1 or not gains:
        raise ConfigError(f"{where}: edges_kgm2 must list one more inertia than gains lists "
                          f"gain sets (got {value_text(edges)} and "
                          f"{len(gains) if isinstance(gains, list) else value_text(gains)})")
    values = [_number(e, f"{where}: edges_kgm2[{i}]", positive=True) for i, e in enumerate(edges)]
    sets = []
    for i, g in enumerate(gains):
        if not isinstance(g, dict):
            raise ConfigError(f"{where}: gains[{i}] must be a mapping of gains")
        for key in GAIN_KEYS:
            if key in g:
                _gain(g[key], f"{where}: gains[{i}]: {key}")
        try:
            sets.append(gains_from_dict(g, f"{where}: gains[{i}]"))
        except RobotControllerError as exc:
            raise ConfigError(str(exc)) from exc
    try:
        return axis, GainSchedule(tuple(values), tuple(sets))
    except RobotControllerError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _timeline_command(doc: Any, where: str, n_axes: int) -> TimelineCommand:
    """{at_s, mode: track|hold} or {at_s, nmt: start|stop|pre_operational, node: joint-N}."""
    if not isinstance(doc, dict) or ("mode" in doc) == ("nmt" in doc) \
            or set(doc) - {"at_s", "mode", "nmt", "node"} or "at_s" not in doc:
        raise ConfigError(f"{where}: a command is {{at_s, mode: {' | '.join(COMMAND_MODES)}}} "
                          f"or {{at_s, nmt: {' | '.join(NMT_COMMANDS)}, node: joint-N}}")
    at_s = _time(doc["at_s"], f"{where}: at_s")
    if "mode" in doc:
        if doc["mode"] not in COMMAND_MODES or "node" in doc:
            raise ConfigError(f"{where}: mode = {value_text(doc['mode'])}: must be one of "
                              f"{', '.join(COMMAND_MODES)} (for every joint, no node)")
        return TimelineCommand(at_s, mode=doc["mode"])
    if doc["nmt"] not in NMT_COMMANDS:
        raise ConfigError(f"{where}: nmt = {value_text(doc['nmt'])}: must be one of "
                          f"{', '.join(NMT_COMMANDS)} (a reset would lose the joint's gains "
                          f"mid-run)")
    node = doc.get("node")
    names = [f"joint-{a}" for a in range(1, n_axes + 1)]
    if node not in names:
        raise ConfigError(f"{where}: node = {value_text(node)}: must be one of "
                          f"{', '.join(names)} (NMT to the plant or the controller ends the run)")
    return TimelineCommand(at_s, nmt=doc["nmt"], axis=int(node.split("-")[1]))


def check_seed(value: Any, where: str) -> int:
    """A noise seed: an integer 0 .. 2^64 - 1 (numpy's SeedSequence takes no negative one)."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise ConfigError(f"{where}: must be an integer from 0 to {MAX_SEED}")
    return value


def default_scenario(n_axes: int) -> Scenario:
    """The main job: every axis moves by a quintic point-to-point move, then holds."""
    home_deg = [0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0][:n_axes] + [0.0] * max(0, n_axes - 7)
    delta_deg = [30.0, 20.0, 30.0, 25.0, 40.0, -30.0, 45.0][:n_axes] + [10.0] * max(0, n_axes - 7)
    target = tuple(math.radians(h + d) for h, d in zip(home_deg, delta_deg))
    return Scenario(initial_q2_rad=tuple(math.radians(d) for d in home_deg),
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

