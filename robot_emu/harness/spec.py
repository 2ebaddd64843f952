"""Test scenario files: what a harness run does and what it must show.

A test scenario is a YAML mapping with the keys

- ``name`` (optional; the file's stem by default) and ``description``;
- ``setup``: ``pacing`` (``lockstep``, or ``realtime`` on the simulated CAN FD
  buses of ``robot_bus.simulation``), ``gains`` (a gains file, relative to the
  scenario file), ``timeout_ms`` (the nodes' silence timeout);
- ``scenario``: what `robot-emu simulate --config` reads (moves, duration, ...);
- ``faults``: a timeline of faults, each at ``at_s`` or ``at_cycle``;
- ``expect``: the criteria (``CRITERIA`` in robot_emu.harness.criteria).

``load_spec`` validates all of it; a bad file raises one ConfigError naming the
file, the line, the key and what is allowed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from robot_bus import protocol as p
from robot_bus.frames import NODE_NAMES
from robot_emu.config import Scenario, parse_scenario, read_text
from robot_emu.errors import ConfigError
from robot_model.errors import value_text
from robot_model.yaml_loader import Loader, load_yaml, yaml_error_text

from .criteria import CRITERIA, Criterion, parse_criterion

SPEC_KEYS = ("name", "description", "setup", "scenario", "faults", "expect")
SETUP_KEYS = ("pacing", "gains", "timeout_ms", "interface", "channel", "plant_channel", "port",
              "external", "startup_timeout_s")
BUS_INTERFACES = ("socketcan", "udp_multicast")   # a run as processes on a real bus
PACINGS = ("lockstep", "realtime")
BUS_ROLES = ("robot", "plant")
# fault kind -> (what its value names, the keys it takes besides at_s / at_cycle)
FAULT_KINDS = {
    "kill": ("a node name", ()),
    "stall": ("a node name", ("duration_s",)),
    "drop": ("a list of COB-IDs", ("duration_s",)),
    "delay": ("a list of COB-IDs", ("duration_s", "by_ms")),
    "duplicate": ("a list of COB-IDs", ("duration_s",)),
    "corrupt": ("a list of COB-IDs", ("duration_s", "byte", "xor")),
    "silence": ("a bus: robot or plant", ("duration_s",)),
    "error_frames": ("a bus: robot or plant", ("count",)),     # SocketCAN runs only
}
# faults that are frames a real bus can carry, sent onto it by the harness; the others
# are made between the nodes on the simulated buses
REAL_BUS_FAULTS = ("error_frames",)


@dataclass(frozen=True)
class Fault:
    """One fault of the timeline, from ``at_s`` for ``duration_s`` (None: to the end)."""

    kind: str                          # a FAULT_KINDS key
    at_s: float
    target: Any                        # node name, bus role or tuple of COB-IDs
    duration_s: float | None = None
    by_ms: float = 0.0                 # delay
    byte: int = 0                      # corrupt: which payload byte, XORed with xor
    xor: int = 0xFF
    count: int = 0                     # error_frames: how many

    def describe(self) -> str:
        what = {"kill": f"{self.target} killed", "stall": f"{self.target} stopped (SIGSTOP)",
                "silence": f"the {self.target} bus silent",
                "error_frames": f"{self.count} error frames on the {self.target} bus"
                }.get(self.kind)
        if what is None:
            ids = ", ".join(f"0x{i:03X}" for i in self.target)
            what = {"drop": f"{ids} dropped", "delay": f"{ids} {self.by_ms:g} ms late",
                    "duplicate": f"{ids} duplicated",
                    "corrupt": f"{ids} byte {self.byte} XOR 0x{self.xor:02X}"}[self.kind]
        window = "" if self.duration_s is None else f" for {self.duration_s * 1e3:g} ms"
        return f"{what} at {self.at_s * 1e3:g} ms{window}"


@dataclass(frozen=True)
class TestSpec:
    """One parsed test scenario."""

    name: str
    path: Path | None
    scenario: Scenario
    pacing: str
    criteria: tuple[Criterion, ...]
    faults: tuple[Fault, ...] = ()
    gains: str | None = None
    timeout_s: float | None = None     # None: the launch command's default for the pacing
    startup_timeout_s: float | None = None   # None: the launch command's default
    description: str = ""
    bus: dict | None = None            # None: in this process; else interface, channel, port
    external: tuple[str, ...] = ()     # nodes on the bus that the harness does not start
    lines: dict = field(default_factory=dict, compare=False, repr=False)  # key path -> line

    def line_of(self, *path) -> int | None:
        return _line_of(self.lines, path)


# --- where in the file ------------------------------------------------------------------

def _key_lines(node, prefix=()) -> dict:
    """{key path: 1-based line} of a composed YAML node (paths of keys and list indices)."""
    out = {}
    if isinstance(node, yaml.MappingNode):
        for key, value in node.value:
            path = prefix + (key.value,)
            out[path] = key.start_mark.line + 1
            out.update(_key_lines(value, path))
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            out[prefix + (i,)] = item.start_mark.line + 1
            out.update(_key_lines(item, prefix + (i,)))
    return out


FROM_COMMAND_LINE = "command line"      # the line of a setup key the command line gave


def _line_of(lines: dict, path: tuple) -> int | str | None:
    while path:
        if path in lines:
            return lines[path]
        path = path[:-1]
    return None


class _Where:
    """Names a place in the file for an error: 'f.yaml:12: faults[1].at_s'."""

    def __init__(self, source: str, lines: dict):
        self.source = source
        self.lines = lines

    def __call__(self, *path) -> str:
        line = _line_of(self.lines, path)
        key = "".join(f"[{k}]" if isinstance(k, int) else (f".{k}" if i else str(k))
                      for i, k in enumerate(path))
        if line == FROM_COMMAND_LINE:
            return f"{self.source}: {key} (given on the command line)"
        return f"{self.source}{f':{line}' if line else ''}: {key}" if key else self.source

    def error(self, path: tuple, problem: str) -> ConfigError:
        return ConfigError(f"{self(*path)}: {problem}")


# --- parsing ----------------------------------------------------------------------------

def load_spec(path: str | Path, setup: dict | None = None) -> TestSpec:
    """The test scenario in ``path``; ConfigError naming file, line and key if it is bad.
    ``setup``: keys that replace the file's own setup keys (the command line's)."""
    path = Path(path)
    return parse_spec(read_text(path, "test scenario"), str(path), base_dir=path.parent,
                      default_name=path.stem, setup=setup)


def parse_spec(text: str, source: str, base_dir: Path | None = None,
               default_name: str = "scenario", setup: dict | None = None) -> TestSpec:
    try:
        doc = load_yaml(text)
        lines = _key_lines(yaml.compose(text, Loader=Loader))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {yaml_error_text(exc)}") from exc
    if setup and isinstance(doc, dict):
        own = doc.get("setup")
        doc = {**doc, "setup": {**(own if isinstance(own, dict) else {}), **setup}}
        lines.update({("setup", key): FROM_COMMAND_LINE for key in setup})
    return parse_spec_doc(doc, source, base_dir, default_name, lines)


def parse_spec_doc(doc, source: str, base_dir: Path | None = None,
                   default_name: str = "scenario", lines: dict | None = None,
                   criteria_required: bool = True) -> TestSpec:
    """A test scenario from its parsed mapping (what a file holds); ``lines``: where each
    key stands in the file, for the messages.  Without ``criteria_required`` (the robot
    fixture, which asserts afterwards) ``expect`` may be left out."""
    lines = lines or {}
    where = _Where(source, lines)
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: a test scenario is a mapping with the keys "
                          f"{', '.join(SPEC_KEYS)} ({value_text(doc)} is not)")
    _known_keys(doc, SPEC_KEYS, (), where)
    if "expect" not in doc and criteria_required:
        raise ConfigError(f"{source}: no 'expect' (the criteria); a test scenario states what "
                          f"it must show, e.g. expect: {{max_tracking_error_rad: 0.01}}; "
                          f"criteria: {', '.join(CRITERIA)}")
    name = doc.get("name", default_name)
    if not isinstance(name, str) or not name.strip():
        raise where.error(("name",), f"{value_text(name)} is not a name; expected text")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise where.error(("description",), f"{value_text(description)}; expected text")
    setup = _mapping(doc.get("setup", {}), ("setup",), where)
    _known_keys(setup, SETUP_KEYS, ("setup",), where)
    scenario_doc = _mapping(doc.get("scenario", {}), ("scenario",), where)
    try:
        scenario = parse_scenario(scenario_doc, p.N_AXES, where("scenario"))
    except ConfigError as exc:
        # the scenario parser names the key; find its line
        raise ConfigError(_with_scenario_line(str(exc), scenario_doc, where)) from exc
    faults = tuple(_fault(f, i, scenario.duration_s, where)
                   for i, f in enumerate(_sequence(doc.get("faults", []), ("faults",), where)))
    bus = None
    if "interface" in setup:
        if setup["interface"] not in BUS_INTERFACES:
            raise where.error(("setup", "interface"), f"{value_text(setup['interface'])}; "
                              f"expected {' or '.join(BUS_INTERFACES)} (or no interface: the "
                              f"run is made in this process)")
        bus = {"interface": setup["interface"]}
        for key in ("channel", "plant_channel"):
            if key in setup:
                if not isinstance(setup[key], str) or not setup[key]:
                    raise where.error(("setup", key), f"{value_text(setup[key])}; expected a "
                                      "channel name (vcan0; udp_multicast: a multicast group)")
                bus[key] = setup[key]
        if "port" in setup:
            port = setup["port"]
            if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65534:
                raise where.error(("setup", "port"), f"{value_text(port)}; expected a UDP port "
                                  "1..65534 (the plant bus takes port + 1)")
            bus["port"] = port
    else:
        for key in ("channel", "plant_channel", "port", "external"):
            if key in setup:
                raise where.error(("setup", key), "needs setup.interface (socketcan or "
                                  "udp_multicast): without one the run is made in this process")
    external = setup.get("external", [])
    external = [external] if isinstance(external, str) else external
    joint_names = [n for n in NODE_NAMES if n.startswith("joint-")]
    if not isinstance(external, list) or any(n not in joint_names for n in external):
        raise where.error(("setup", "external"), f"{value_text(external)}; expected a list of "
                          f"joints ({', '.join(joint_names)}): the run is judged from what the "
                          f"robot controller and the plant saw, so those two are started here")
    for i, f in enumerate(faults):
        if f.kind in REAL_BUS_FAULTS and (bus or {}).get("interface") != "socketcan":
            raise where.error(("faults", i), "error frames exist on SocketCAN only (setup."
                              "interface: socketcan); the simulated buses and udp_multicast "
                              "carry data frames")
        if f.kind not in REAL_BUS_FAULTS and bus is not None:
            raise where.error(("faults", i), "faults are injected between the nodes on the "
                              "simulated buses (no setup.interface); a run on a real bus "
                              "cannot take them (but error_frames on socketcan)")
    # real time where a deadline is the point: faults on the simulated buses, SocketCAN,
    # and a node the harness did not start (a board cannot be held in lockstep)
    default_pacing = "realtime" if (faults and bus is None) or external \
        or (bus or {}).get("interface") == "socketcan" else "lockstep"
    pacing = setup.get("pacing", default_pacing)
    if pacing not in PACINGS:
        raise where.error(("setup", "pacing"), f"{value_text(pacing)}; expected one of "
                          f"{', '.join(PACINGS)}")
    if any(f.kind not in REAL_BUS_FAULTS for f in faults) and pacing == "lockstep":
        raise where.error(("setup", "pacing"), "lockstep with faults: a lockstep cycle waits "
                          "for every frame, so a lost one stalls the run instead of testing "
                          "the reaction; use pacing: realtime (the simulated CAN FD buses)")
    gains = setup.get("gains")
    if gains is not None:
        if not isinstance(gains, str) or not gains:
            raise where.error(("setup", "gains"), f"{value_text(gains)}; expected the path "
                              "of a gains file (robot-emu gains --out writes one)")
        gains_path = Path(gains) if base_dir is None else base_dir / gains
        if not gains_path.is_file():
            raise where.error(("setup", "gains"), f"{gains_path} does not exist; expected a "
                              "gains file, relative to the scenario file")
        gains = str(gains_path)
    timeout_s = None
    if "timeout_ms" in setup:
        timeout_s = _number(setup["timeout_ms"], ("setup", "timeout_ms"), where, 1.0,
                            86_400_000.0, "milliseconds") / 1e3
    startup_timeout_s = None
    if "startup_timeout_s" in setup:
        startup_timeout_s = _number(setup["startup_timeout_s"], ("setup", "startup_timeout_s"),
                                    where, 1.0, 86_400.0, "seconds the robot controller waits "
                                    "for every node's boot-up")
    expect = _mapping(doc.get("expect"), ("expect",), where)
    if bus is not None and "max_deviation_rad" in expect:
        raise where.error(("expect", "max_deviation_rad"), "needs the same run without its "
                          "faults, made in this process; a run on a real bus has no faults")
    if not expect and criteria_required:
        raise where.error(("expect",), f"no criteria; expected some of {', '.join(CRITERIA)}")
    criteria = []
    for key, value in expect.items():
        if key not in CRITERIA:
            raise where.error(("expect", key), f"unknown criterion; known: "
                              f"{', '.join(CRITERIA)}")
        try:
            criteria.append(parse_criterion(key, value))
        except ValueError as exc:
            raise where.error(("expect", key), str(exc)) from exc
    return TestSpec(name=name.strip(), path=None if base_dir is None else Path(source),
                    scenario=scenario, pacing=pacing, criteria=tuple(criteria), faults=faults,
                    gains=gains, timeout_s=timeout_s, startup_timeout_s=startup_timeout_s,
                    description=description, lines=lines,
                    bus=bus, external=tuple(external))


def _with_scenario_line(message: str, doc: dict, where: _Where) -> str:
    """The scenario parser's message with the line of the first key it names."""
    prefix = where("scenario") + ": "
    rest = message[len(prefix):] if message.startswith(prefix) else message
    for key in sorted((k for k in doc if isinstance(k, str)), key=len, reverse=True):
        if rest.startswith(key) and rest[len(key):len(key) + 1] in (" ", ".", "[", ":", "="):
            return f"{where('scenario', key)}{rest[len(key):]}"
    return message


def _known_keys(doc: dict, known, path: tuple, where: _Where) -> None:
    for key in doc:
        if key not in known:
            raise where.error(path + (key,), f"unknown key; expected one of {', '.join(known)}")


def _mapping(value, path: tuple, where: _Where) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise where.error(path, f"{value_text(value)}; expected a mapping")
    return value


def _sequence(value, path: tuple, where: _Where) -> list:
    if value is None:
        return []
    if not isinstance(value, list):
        raise where.error(path, f"{value_text(value)}; expected a list")
    return value


def _number(value, path: tuple, where: _Where, lo: float, hi: float, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or not lo <= value <= hi:
        raise where.error(path, f"{value_text(value)}; expected {unit} from {lo:g} to {hi:g}")
    return float(value)


def _cob_ids(value, path: tuple, where: _Where) -> tuple[int, ...]:
    ids = value if isinstance(value, list) else [value]
    for i, cob in enumerate(ids):
        if isinstance(cob, bool) or not isinstance(cob, int) or not 0 <= cob <= 0x7FF:
            raise where.error(path, f"{value_text(cob)}; expected 11-bit COB-IDs (e.g. 0x200 "
                              f"for COMMAND, 0x284 for SENSORS of axis 4; docs/protocol.md)")
    if not ids:
        raise where.error(path, "no COB-IDs; expected at least one")
    return tuple(ids)


def _fault(doc, i: int, duration_s: float, where: _Where) -> Fault:
    here = ("faults", i)
    if not isinstance(doc, dict):
        raise where.error(here, f"{value_text(doc)}; expected a mapping such as "
                          "{at_s: 0.08, kill: joint-4}")
    kinds = [k for k in doc if k in FAULT_KINDS]
    if len(kinds) != 1:
        raise where.error(here, f"{'no' if not kinds else 'more than one'} fault kind; expected "
                          f"exactly one of {', '.join(FAULT_KINDS)}")
    kind = kinds[0]
    what, extra = FAULT_KINDS[kind]
    _known_keys(doc, (kind, "at_s", "at_cycle") + extra, here, where)
    if ("at_s" in doc) == ("at_cycle" in doc):
        raise where.error(here, "give the time as at_s or at_cycle (one of them)")
    last = int(round(duration_s / p.CYCLE_PERIOD_S)) - 1     # the run's last cycle
    if "at_s" in doc:
        at_s = _number(doc["at_s"], here + ("at_s",), where, 0.0, last * p.CYCLE_PERIOD_S,
                       "seconds (a cycle of the run)")
    else:
        cycle = doc["at_cycle"]
        if isinstance(cycle, bool) or not isinstance(cycle, int) or not 0 <= cycle <= last:
            raise where.error(here + ("at_cycle",), f"{value_text(cycle)}; expected a cycle "
                              f"0..{last}")
        at_s = cycle * p.CYCLE_PERIOD_S
    value = doc[kind]
    if kind in ("kill", "stall"):
        if value not in NODE_NAMES:
            raise where.error(here + (kind,), f"{value_text(value)}; expected {what}: "
                              f"{', '.join(NODE_NAMES)}")
        target = value
    elif kind in ("silence", "error_frames"):
        if value not in BUS_ROLES:
            raise where.error(here + (kind,), f"{value_text(value)}; expected {what}")
        target = value
    else:
        target = _cob_ids(value, here + (kind,), where)
    duration = None
    if "duration_s" in doc:
        duration = _number(doc["duration_s"], here + ("duration_s",), where, p.CYCLE_PERIOD_S,
                           duration_s, "seconds")
    elif kind == "stall":
        raise where.error(here, "a stall needs duration_s (how long the node is stopped)")
    elif kind in ("drop", "delay", "duplicate", "corrupt"):
        duration = p.CYCLE_PERIOD_S          # one cycle's frames
    by_ms = _number(doc.get("by_ms", 0.0), here + ("by_ms",), where, 0.0, 1000.0,
                    "milliseconds") if kind == "delay" else 0.0
    if kind == "delay" and by_ms == 0.0:
        raise where.error(here, "a delay needs by_ms > 0 (how late the frames come)")
    byte = doc.get("byte", 0)
    if isinstance(byte, bool) or not isinstance(byte, int) or not 0 <= byte <= 63:
        raise where.error(here + ("byte",), f"{value_text(byte)}; expected a payload byte 0..63")
    xor = doc.get("xor", 0xFF)
    if isinstance(xor, bool) or not isinstance(xor, int) or not 1 <= xor <= 0xFF:
        raise where.error(here + ("xor",), f"{value_text(xor)}; expected a mask 1..255")
    count = doc.get("count", 10)
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000:
        raise where.error(here + ("count",), f"{value_text(count)}; expected a number of "
                          "frames 1..1000")
    return Fault(kind, at_s, target, duration, by_ms, byte, xor,
                 count if kind == "error_frames" else 0)
