"""Regression replay: a capture's recorded robot-controller frames into live nodes.

``robot-emu replay IN.mcap --as robot-controller --check`` plays only what the
recorded robot controller sent (NMT, SYNC, COMMAND, SDO requests, its
heartbeat and EMCY) into live joint DSPs and a live plant, and compares their
answers (STATUS, SENSORS, MOTOR_TORQUE, SDO responses, EMCY, the deterministic
heartbeats) with the recorded ones.  ``--joint N`` (``--as
robot-controller,plant``) also plays the recorded SENSORS of axis N into one
live joint DSP and compares its MOTOR_TORQUE, STATUS and SDO responses.

Lockstep: a recorded controller frame is sent only when the live answers
recorded before it have arrived (or ``--answer-timeout-s`` passed: they are
missing), as the recorded controller itself waited for them; so cycle k's
frames go out when cycle k-1's answers are in, and each start-up SDO request
after the previous answer of its node.  Answers are matched by COB-ID and
cycle (cyclic frames carry theirs) or by their order per COB-ID (SDO, EMCY,
heartbeats), never by arrival time, so the interleaving of the two buses does
not matter.  With the fixed-point kernel in lockstep the answers are
bit-identical; a difference is reported with its cycle, frame and the field
(decoded with ``robot_bus.protocol.decode``), both values raw and in units.

Live nodes: by default built from the capture's ``run_config.json`` and run
in this process over python-can ``virtual`` buses (deterministic and fast);
with ``--interface udp_multicast|socketcan`` they are started as processes
(``robot_emu.launcher``), or, with ``--no-launch``, they are yours on that bus.
"""
from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import can

from robot_bus.frames import CONTROLLER_NAME, PLANT_NAME, node_name
from robot_bus import protocol as p
from robot_bus.capture import ATTACHMENT_RUN_CONFIG, META_CAPTURE, CaptureError, CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.transport import BusConfig, bus_config, open_bus
from robot_emu.config import ConfigError
from robot_emu.wiring import Built, RunConfig, build_node, open_node_buses, prepare

EXIT_IDENTICAL = 0
EXIT_DIFFERENT = 1
CONTROLLER, PLANT = CONTROLLER_NAME, PLANT_NAME
ROLE_ALIASES = {"controller": CONTROLLER, "rc": CONTROLLER, CONTROLLER: CONTROLLER,
                PLANT: PLANT}
DEFAULT_MAX_LISTED = 10
SETTLE_S = 0.3                   # processes: how long to listen for extra answers at the end
GIVE_UP_AFTER_TIMEOUTS = 3       # waits in a row that timed out: stop waiting, just compare
NODE_START_TIMEOUT_S = 60.0      # launched processes: imports and kernel build take a while
CYCLIC = ("STATUS", "SENSORS", "MOTOR_TORQUE")


# --- command line --------------------------------------------------------------------

class _ImpliesCheck(argparse.Action):
    """--as and --joint only mean something for a check: giving them asks for one."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.check = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The regression-check flags of `robot-emu replay` (bus flags come from the caller)."""
    g = parser.add_argument_group(
        "regression check",
        "--check plays only the recorded robot controller's frames into live nodes and "
        "compares their answers with the recorded ones, bit for bit (a lockstep capture). "
        "Exit status 0: identical, 1: a difference (the first cycle, frame and field are "
        "named), 2: bad input. Live nodes come from the capture's run_config.json and run "
        "in this process over virtual buses, unless --interface udp_multicast|socketcan "
        "starts them as processes (or --no-launch: yours, already on that bus).")
    g.add_argument("--check", action="store_true",
                   help="regression check instead of a plain replay")
    g.add_argument("--as", dest="as_roles", metavar="ROLES", action=_ImpliesCheck,
                   help="recorded roles to play (implies --check): 'robot-controller' (live "
                        "joints and plant answer; the default) or 'robot-controller,plant' "
                        "(the recorded SENSORS too; live joints only, see --joint)")
    g.add_argument("--joint", type=int, metavar="N", action=_ImpliesCheck,
                   help="one live joint DSP N (1..7) fed with the recorded COMMAND, SDO, NMT "
                        "and SENSORS of axis N; its MOTOR_TORQUE, STATUS and SDO responses are "
                        "compared (implies --check and --as robot-controller,plant)")
    g.add_argument("--run-config", dest="check_run_config", metavar="RUN.json",
                   help="run configuration of the live nodes (default: the capture's "
                        "run_config.json attachment; needed for a capture converted from a "
                        "candump log, which has none)")
    g.add_argument("--no-launch", action="store_true",
                   help="with --interface udp_multicast|socketcan: start no live nodes; "
                        "yours (or hardware) answer on the bus, freshly booted")
    g.add_argument("--answer-timeout-s", type=float, metavar="S",
                   help="how long to wait for the live answers of one step before they count "
                        "as missing (default: the run configuration's timeout_s + 1 s)")
    g.add_argument("--max-differences", type=int, default=DEFAULT_MAX_LISTED, metavar="N",
                   help="differences listed in detail (all are counted)")
    g.add_argument("--report-json", metavar="PATH",
                   help="write the check's report as JSON to PATH")


def parse_roles(as_roles: str | None, joint: int | None) -> tuple[frozenset, list[int]]:
    """(recorded roles to play, live joints) from --as / --joint."""
    if as_roles is None:
        roles = {CONTROLLER, PLANT} if joint is not None else {CONTROLLER}
    else:
        roles = set()
        for item in (t.strip() for t in as_roles.split(",") if t.strip()):
            if item not in ROLE_ALIASES:
                raise ConfigError(f"--as {as_roles}: {item!r} is not a recorded role that can "
                                  f"be played; use 'robot-controller' or "
                                  f"'robot-controller,plant'")
            roles.add(ROLE_ALIASES[item])
    if CONTROLLER not in roles:
        raise ConfigError(f"--as {as_roles}: the check always plays the recorded robot "
                          f"controller (the bus master); use 'robot-controller' or "
                          f"'robot-controller,plant'")
    if joint is not None:
        if joint not in p.JOINT_NODE_IDS:
            raise ConfigError(f"--joint {joint}: joints are 1..{p.N_AXES}")
        if PLANT not in roles:
            raise ConfigError(f"--joint {joint} feeds the joint the recorded SENSORS: use "
                              f"--as robot-controller,plant --joint {joint} (or just "
                              f"--joint {joint})")
        return frozenset(roles), [joint]
    return frozenset(roles), list(p.JOINT_NODE_IDS)


def run(args) -> int:
    """`robot-emu replay IN.mcap --check ...`: print the report; 0 identical, 1 not."""
    # the plain replay's selection and timing flags mean nothing here: refuse, never ignore
    for flag, dest, default, why in (
            ("--start-s", "start_s", None, "a check replays from the start (the live nodes boot "
                                            "and are configured by the recorded start-up)"),
            ("--end-s", "end_s", None, "a check replays the whole capture"),
            ("--ids", "ids", None, "--check chooses the frames itself (see --as, --joint)"),
            ("--nodes", "nodes", None, "--check chooses the frames itself (see --as, --joint)"),
            ("--channels", "channels", None, "--check reads the robot and plant bus"),
            ("--remap", "remap", [], "--check sends to the live nodes' buses"),
            ("--speed", "speed", 1.0, "a check runs in lockstep: each frame goes once the live "
                                       "answers before it are in"),
            ("--loop", "loop", 1, "a check plays the capture once"),
            ("--skip-gaps-s", "skip_gaps_s", None, "a check runs in lockstep, not on the "
                                                   "recorded timing"),
            ("--timing-csv", "timing_csv", None, "a check has no send schedule to time")):
        value = getattr(args, dest, default)
        if value is not None and value != default:
            raise ConfigError(f"{flag} {value}: {why}; drop {flag} with --check")
    roles, joints = parse_roles(args.as_roles, args.joint)
    run_config = None
    if args.check_run_config:
        run_config = read_run_config(args.check_run_config)
    interface = getattr(args, "interface", None)
    bus = None
    if interface not in (None, "virtual"):
        bus = bus_config(interface, getattr(args, "channel", None),
                         getattr(args, "plant_channel", None), robot_port=getattr(args, "port", None))
    elif args.no_launch:
        raise ConfigError("--no-launch expects live nodes on a real bus: give --interface "
                          "udp_multicast or socketcan (and --channel/--port)")
    if args.max_differences < 0:
        raise ConfigError(f"--max-differences {args.max_differences}: must be >= 0")
    if args.answer_timeout_s is not None and not args.answer_timeout_s > 0:
        raise ConfigError(f"--answer-timeout-s {args.answer_timeout_s}: must be > 0 s")
    report = check_capture(args.capture, roles=roles, joints=joints, run_config=run_config,
                           bus=bus, launch=not args.no_launch,
                           answer_timeout_s=args.answer_timeout_s,
                           max_listed=args.max_differences,
                           progress=lambda text: print(text, file=sys.stderr, flush=True))
    print(report.text())
    if args.report_json:
        Path(args.report_json).write_text(json.dumps(report.to_dict(), indent=1) + "\n")
    return EXIT_IDENTICAL if report.identical else EXIT_DIFFERENT


def read_run_config(path: str | Path) -> RunConfig:
    try:
        return RunConfig.from_json(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"--run-config {path}: {exc.strerror or exc}") from exc
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"--run-config {path}: not a run configuration (a launch's "
                          f"logs/run_config.json or RunConfig.to_json()): {exc}") from exc


# --- frame fields --------------------------------------------------------------------

@dataclass(frozen=True)
class FieldDifference:
    field: str
    recorded_raw: object
    recorded: str
    live_raw: object
    live: str

    def text(self) -> str:
        return (f"field {self.field}: recorded raw {self.recorded_raw} ({self.recorded}), "
                f"live raw {self.live_raw} ({self.live})")


def _table_fields(layout, v, data: bytes) -> dict[str, tuple[object, str]]:
    """The fields of a frame whose codec is compiled from the table, by its row."""
    out: dict[str, tuple[object, str]] = {}
    offset = 0
    for f in layout.fields:
        if f.reserved:
            raw = int.from_bytes(data[offset:offset + f.size], "little")
            out[f.name] = (raw, f"0x{raw:02x}")
        elif f.role:
            name = p.si_name(f)
            out[name] = (getattr(v, p.member_name(f)), f"{getattr(v, name):.9g} {f.unit}")
        elif f.choices is not None:
            value = getattr(v, f.name)
            out[f.name] = (int(value), value.name)
        elif f.bits:
            raw = int(getattr(v, f.name))
            names = ", ".join(b.name.replace("_", " ") for b in f.bits if raw >> b.bit & 1)
            out[f.name] = (raw, f"0x{raw:02x}" + (f" {names}" if names else ""))
        elif f.name == "cycle16":
            out[f.name] = (v.cycle16, str(v.cycle16))
        else:
            raw = getattr(v, f.name)
            out[f.name] = (raw, f"0x{raw:02x}")
        offset += f.size
    return out


def frame_fields(arbitration_id: int, data: bytes) -> dict[str, tuple[object, str]]:
    """Every field of a frame: name -> (raw wire value, value in units).

    Raises ``ProtocolError`` for a frame the codec refuses.
    """
    kind, v = p.decode(arbitration_id, data)
    n = kind.name
    if n in p.COMPILED_FRAMES:
        return _table_fields(p.LAYOUTS[n], v, data)
    if n in ("SDO_RESPONSE", "SDO_REQUEST"):
        out = {"command": (v.command, f"0x{v.command:02x}"),
               "index": (v.index, f"0x{v.index:04x}"), "subindex": (v.subindex, str(v.subindex))}
        raw = int.from_bytes(v.data, "little")
        obj = p.JOINT_OBJECT_BY_KEY.get((v.index, v.subindex))
        if v.is_abort:
            out["data"] = (f"0x{raw:08x}", p.abort_name(v.abort_code))
        elif obj is not None and v.size is not None:
            out["data"] = (f"0x{raw:08x}", f"{obj.name} = {p.unpack_value(obj, v.data)!r} {obj.unit}")
        else:
            out["data"] = (f"0x{raw:08x}", v.data.hex())
        return out
    if n == "EMCY":
        return {"code": (int(v.code), f"0x{int(v.code):04x} {v.code.name}"),
                "error_register": (v.error_register, f"0x{v.error_register:02x}"),
                "node_state": (v.node_state, str(v.node_state)),
                "cycle16": (v.cycle16, str(v.cycle16)), "detail": (v.detail, str(v.detail))}
    if n == "HEARTBEAT":
        return {"state": (int(v), v.name)}
    if n == "SYNC":
        return {"cycle": (v, str(v))}
    if n == "NMT":
        command, node = v
        return {"command": (int(command), command.name), "node": (node, str(node))}
    if n == "COMMAND":
        out = {"cycle16": (v.cycle16, str(v.cycle16)), "mode": (int(v.mode), v.mode.name),
               "enable_mask": (v.enable_mask, f"0x{v.enable_mask:02x}")}
        for a in range(p.N_AXES):
            out[f"q2d_rad[{a + 1}]"] = (v.q2d_raw[a], f"{v.q2d_rad[a]:.9g} rad")
            out[f"gravity_nm[{a + 1}]"] = (v.gravity_raw[a], f"{v.gravity_nm[a]:.9g} N m")
        return out
    raise AssertionError(n)   # every kind of protocol.classify is listed above


def frame_decodes(frame: CapturedFrame) -> bool:
    try:
        p.decode(frame.arbitration_id, frame.data)
    except p.ProtocolError:
        return False
    return True


def field_differences(recorded: CapturedFrame, live: CapturedFrame) -> list[FieldDifference]:
    """What differs between two frames of one COB-ID, field by field ([] if identical)."""
    out = []
    if recorded.is_fd != live.is_fd:
        fmt = {True: "CAN FD", False: "classic CAN"}
        out.append(FieldDifference("frame format", int(recorded.is_fd), fmt[recorded.is_fd],
                                   int(live.is_fd), fmt[live.is_fd]))
    if recorded.data == live.data:
        return out
    try:
        a = frame_fields(recorded.arbitration_id, recorded.data)
        b = frame_fields(live.arbitration_id, live.data)
    except p.ProtocolError as exc:
        return out + [FieldDifference("data bytes", recorded.data.hex(), f"{len(recorded.data)} B",
                                      live.data.hex(), f"{len(live.data)} B; {exc}")]
    for name, (raw_a, text_a) in a.items():
        raw_b, text_b = b[name]
        if raw_a != raw_b:
            out.append(FieldDifference(name, raw_a, text_a, raw_b, text_b))
    if len(out) == 0 or all(d.field == "frame format" for d in out):
        # equal fields, unequal bytes: bits the decoder does not look at
        out.append(FieldDifference("data bytes", recorded.data.hex(), "undecoded bits",
                                   live.data.hex(), "undecoded bits"))
    return out


# --- what is compared ----------------------------------------------------------------

@dataclass(frozen=True)
class Difference:
    kind: str                       # "differs", "missing" (recorded, not live), "unexpected"
    cycle: int | None               # None: start-up, before SYNC(0)
    frame: str                      # STATUS, SENSORS, ...
    arbitration_id: int
    node: int | None
    position: int                   # index of the recorded frame (sort order within a cycle)
    fields: tuple[FieldDifference, ...] = ()
    recorded: str | None = None     # frame as candump text
    live: str | None = None

    @property
    def sort_key(self) -> tuple[int, int]:
        return (-1 if self.cycle is None else self.cycle, self.position)

    def where(self) -> str:
        return "start-up (before SYNC 0)" if self.cycle is None else f"cycle {self.cycle}"

    def what(self) -> str:
        who = f" of {node_name(self.node)}" if self.node is not None else ""
        return f"{self.frame}{who} (COB-ID 0x{self.arbitration_id:03X})"

    def text(self) -> str:
        if self.kind == "missing":
            return f"{self.where()}: {self.what()} recorded, no live answer: {self.recorded}"
        if self.kind == "unexpected":
            return f"{self.where()}: {self.what()} answered live, not recorded: {self.live}"
        first = self.fields[0].text()
        more = f" (and {len(self.fields) - 1} more fields)" if len(self.fields) > 1 else ""
        return f"{self.where()}: {self.what()}, {first}{more}"

    def to_dict(self) -> dict:
        return {"kind": self.kind, "cycle": self.cycle, "frame": self.frame,
                "cob_id": self.arbitration_id, "node": self.node,
                "fields": [vars(f) for f in self.fields], "recorded": self.recorded,
                "live": self.live}


@dataclass
class Plan:
    """Which recorded frames are played (inputs) and which are compared (answers)."""

    roles: frozenset
    joints: list[int]                 # live joints
    live_names: list[str]
    inputs: frozenset                 # COB-IDs played from the capture
    answers: frozenset                # COB-IDs compared
    compare_boot_up: bool = True
    booted: frozenset = frozenset()   # nodes whose boot-up heartbeat the capture has

    @classmethod
    def make(cls, roles: frozenset, joints: Sequence[int], compare_boot_up: bool = True) -> "Plan":
        controller = {p.NMT_ID, p.SYNC_ID, p.COMMAND_ID, p.HEARTBEAT_BASE + p.CONTROLLER_NODE_ID,
                      p.EMCY_BASE + p.CONTROLLER_NODE_ID}
        controller |= {p.SDO_REQUEST_BASE + j for j in joints}
        answers = set()
        for j in joints:
            answers |= {p.STATUS_BASE + j, p.MOTOR_TORQUE_BASE + j, p.SDO_RESPONSE_BASE + j,
                        p.EMCY_BASE + j, p.HEARTBEAT_BASE + j}
        names = [f"joint-{j}" for j in joints]
        if PLANT in roles:
            controller |= {p.SENSORS_BASE + j for j in joints}
        else:
            answers |= {p.SENSORS_BASE + j for j in joints}
            answers |= {p.EMCY_BASE + p.PLANT_NODE_ID, p.HEARTBEAT_BASE + p.PLANT_NODE_ID}
            names = [PLANT] + names
        return cls(roles, list(joints), names, frozenset(controller), frozenset(answers),
                   compare_boot_up)

    def describe(self) -> str:
        played = "the recorded robot controller's frames"
        if PLANT in self.roles:
            played += " and the recorded SENSORS"
        return f"{played} into live {', '.join(self.live_names)}"


def _channel_roles(capture: Capture) -> dict[str, str] | None:
    """Capture channel -> role (robot, plant, robot+plant) from the metadata, if any."""
    meta = capture.metadata.get(META_CAPTURE, {})
    if "channels" not in meta:
        return None
    try:
        channels = json.loads(meta["channels"])
        return {name: str(info["role"]) for name, info in channels.items()}
    except (ValueError, TypeError, KeyError) as exc:
        raise CaptureError(f"{capture.path}: metadata {META_CAPTURE} 'channels' is not "
                           f"{{name: {{role, ...}}}} JSON: {exc}") from exc


def _bus_frames(capture: Capture, roles: dict[str, str] | None
                ) -> Iterator[tuple[int, CapturedFrame, p.FrameKind]]:
    """(position, frame, kind) of the protocol's frames, from the buses they belong on.

    Without channel metadata (a converted candump log) every channel counts and the
    COB-ID says which bus a frame is of (robot_bus.protocol.classify).  A capture with
    a damaged chunk ends where that chunk begins: everything before it is whole.
    """
    channels = None if roles is None else [n for n, r in roles.items()
                                            if r in ("robot", "plant", "robot+plant")]
    frames = capture.frames(channels=channels, end_ns=capture.intact_until_ns)
    for position, frame in enumerate(frames):
        if frame.is_error or frame.is_remote or frame.is_extended:
            continue
        try:
            kind = p.classify(frame.arbitration_id)
        except p.UnknownFrameError:
            continue
        if roles is not None:
            role = roles.get(frame.channel, "")
            plant_kind = kind.name in ("SENSORS", "MOTOR_TORQUE")
            if role == "robot" and plant_kind or role == "plant" and not plant_kind:
                continue
        yield position, frame, kind


@dataclass
class Prescan:
    booted: set = field(default_factory=set)    # node ids whose boot-up heartbeat is recorded
    nmt_start: bool = False
    first_sync: int | None = None


def prescan(capture: Capture, roles, plan: Plan) -> Prescan:
    """The start of the capture: is there a whole start-up to replay?"""
    scan = Prescan()
    sensors_seen = {j: False for j in plan.joints} if PLANT in plan.roles else {}
    cycles_after_sync = 0
    for _pos, frame, kind in _bus_frames(capture, roles):
        if kind.name == "HEARTBEAT" and scan.first_sync is None and frame.data[:1] == b"\0":
            scan.booted.add(kind.node_id)
        elif kind.name == "NMT" and scan.first_sync is None:
            try:
                command, _node = p.decode_nmt(frame.data)
            except p.ProtocolError:
                continue
            scan.nmt_start |= command == p.NmtCommand.START
        elif kind.name == "SYNC":
            if scan.first_sync is None:
                try:
                    scan.first_sync = p.decode_sync(frame.data)
                except p.ProtocolError:
                    continue
            cycles_after_sync += 1
        elif kind.name == "SENSORS" and kind.node_id in sensors_seen:
            sensors_seen[kind.node_id] = True
        if scan.first_sync is not None and (all(sensors_seen.values()) or cycles_after_sync > 3):
            break
    # with a damaged chunk only what precedes it is read: say so
    first_loss = capture.first_loss
    damaged = ("" if first_loss is None else
               f" before its first damaged chunk ({first_loss.what})")
    if scan.first_sync is None:
        raise CaptureError(f"{capture.path}: no robot controller frames (no SYNC, COB-ID 0x080) "
                           f"on its robot bus{damaged}: nothing to replay into live nodes")
    if not scan.nmt_start:
        raise CaptureError(f"{capture.path}: no NMT START{damaged} before the first SYNC (cycle "
                           f"{scan.first_sync}): the capture starts in the middle of a run, so "
                           f"live nodes would never get their configuration; record from "
                           f"before the nodes start")
    missing = [j for j, seen in sensors_seen.items() if not seen]
    if missing:
        raise CaptureError(f"{capture.path}: no recorded SENSORS of joint "
                           f"{', '.join(map(str, missing))} (COB-ID "
                           f"{', '.join(f'0x{p.SENSORS_BASE + j:03X}' for j in missing)}) in its "
                           f"first cycles: --as robot-controller,plant needs the plant bus "
                           f"recorded")
    return scan


# --- live nodes ----------------------------------------------------------------------

class InProcessLive:
    """Live nodes in this thread over python-can virtual buses (deterministic)."""

    where = "in this process over python-can virtual buses"

    def __init__(self, config: RunConfig, names: Sequence[str]):
        from robot_bus.node import InProcessRunner
        tag = f"regression-{os.getpid()}-{time.monotonic_ns()}"
        self.bus = bus_config("virtual", f"{tag}-robot", f"{tag}-plant")
        config.bus = self.bus.to_dict()
        built = Built(config)
        self.nodes = [build_node(n, built) for n in names]
        self.buses = {n.name: open_node_buses(n, self.bus) for n in self.nodes}
        self.tap = {role: open_bus(self.bus.endpoint(role), fd=self.bus.fd) for role in ("robot", "plant")}
        self._runner = InProcessRunner(self.nodes, self.buses)
        self._runner.start()

    def send(self, role: str, frame: CapturedFrame) -> None:
        self.tap[role].send(frame.to_message())

    def _pump(self) -> bool:
        """Every live node takes its frames and timers once; True if anything moved."""
        progressed = False
        for node in self.nodes:
            if not node.done:
                progressed |= self._runner.pump(node)
        return progressed

    def receive(self, timeout_s: float) -> list[tuple[str, can.Message]]:
        """Run the nodes until they are idle (or ``timeout_s``); what they answered."""
        t_end = time.monotonic() + timeout_s
        out: list[tuple[str, can.Message]] = []
        while True:
            progressed = self._pump()
            for role, bus in self.tap.items():
                while (msg := bus.recv(0.0)) is not None:
                    out.append((role, msg))
            if progressed:
                continue         # a frame makes the next node speak: always run until idle
            if out or time.monotonic() >= t_end:
                return out
            time.sleep(0.0005)   # idle: only a timer can make a node speak now

    def finish(self, nodes_end: bool = True) -> list[str]:
        for buses in self.buses.values():
            for b in set(buses.values()):
                b.shutdown()
        for b in self.tap.values():
            b.shutdown()
        return []


class BusLive:
    """Live nodes on a real bus: started as processes (Launcher) or already there (HIL)."""

    def __init__(self, config: RunConfig, names: Sequence[str], bus: BusConfig, launch: bool):
        self.bus = bus
        config.bus = bus.to_dict()
        self.tap = {"robot": open_bus(bus.robot, fd=bus.fd)}
        self.tap["plant"] = (self.tap["robot"] if bus.plant.same_bus(bus.robot)
                             else open_bus(bus.plant, fd=bus.fd))
        self.launcher = None
        self.where = f"on {bus.describe()}, " + ("started as processes" if launch else
                                                 "your nodes (--no-launch)")
        if launch:
            from robot_emu.launcher import Launcher
            self.run_dir = Path(tempfile.mkdtemp(prefix="robot-emu-check-"))
            self.launcher = Launcher(config, names, run_dir=self.run_dir)
            self.launcher.start()
        self._fds = {}
        for role, b in self.tap.items():
            self._fds.setdefault(b.fileno(), (role, b))

    def send(self, role: str, frame: CapturedFrame) -> None:
        self.tap[role].send(frame.to_message())

    def receive(self, timeout_s: float) -> list[tuple[str, can.Message]]:
        out: list[tuple[str, can.Message]] = []
        t_end = time.monotonic() + timeout_s
        while True:
            remaining = max(0.0, t_end - time.monotonic())
            try:
                ready, _, _ = select.select(list(self._fds), [], [], remaining if not out else 0.0)
            except InterruptedError:
                ready = []
            for fd in ready:
                role, b = self._fds[fd]
                while (msg := b.recv(0.0)) is not None:
                    out.append((role, msg))
            if out and not ready or time.monotonic() >= t_end:
                return out

    def finish(self, nodes_end: bool = True) -> list[str]:
        """Let the launched nodes end (after a replayed NMT STOP), then make sure they have."""
        notes = []
        try:
            if self.launcher is not None and nodes_end:
                result = self.launcher.wait(max_wall_s=10.0)
                if result.failures:
                    notes += [f"live node: {f}" for f in result.failures]
                    notes.append(f"the live nodes' logs: {self.run_dir}")
                else:
                    shutil.rmtree(self.run_dir, ignore_errors=True)
        finally:
            if self.launcher is not None:
                self.launcher.terminate()
            for b in {id(b): b for b in self.tap.values()}.values():
                b.shutdown()
        return notes


# --- the check -----------------------------------------------------------------------

@dataclass
class CheckReport:
    capture: str
    setup: str
    variant: str
    pacing: str
    identical: bool = True
    cycles: int = 0
    replayed: int = 0
    compared: Counter = field(default_factory=Counter)       # frame kind -> answers compared
    counts: dict = field(default_factory=dict)               # frame kind -> Counter(kind)
    listed: list = field(default_factory=list)               # first differences, in order
    not_compared: Counter = field(default_factory=Counter)   # what was left out, and why
    notes: list = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def first(self) -> Difference | None:
        return self.listed[0] if self.listed else None

    @property
    def total_differences(self) -> int:
        return sum(sum(c.values()) for c in self.counts.values())

    def text(self) -> str:
        lines = [f"regression check of {self.capture}: {self.setup}",
                 f"lockstep, {self.variant}-point kernel" if self.variant == "fixed" else
                 f"lockstep, {self.variant} kernel",
                 f"replayed {self.replayed} frames (start-up and {self.cycles} cycles) in "
                 f"{self.wall_s:.1f} s; compared {sum(self.compared.values())} answers: "
                 + ", ".join(f"{k} {n}" for k, n in sorted(self.compared.items()))]
        for what, n in sorted(self.not_compared.items()):
            lines.append(f"not compared: {n} {what}")
        lines += [f"note: {n}" for n in self.notes]
        if self.identical:
            lines.append("result: bit-identical" + (
                "" if self.variant == "fixed" else
                f" (the {self.variant} kernel on this host and build; floating point is not "
                f"guaranteed to match across compilers or CPUs)"))
            return "\n".join(lines)
        total = self.total_differences
        lines.append(f"result: {total} differing frame{'s' if total != 1 else ''}")
        lines.append(f"first difference: {self.first.text()}")
        per = []
        for frame, c in sorted(self.counts.items()):
            parts = ", ".join(f"{n} {k}" for k, n in sorted(c.items()))
            per.append(f"{frame} {sum(c.values())} ({parts})")
        lines.append("differing frames by kind: " + "; ".join(per))
        if len(self.listed) > 1:
            lines.append(f"first {len(self.listed)} differences:")
            lines += [f"  {d.text()}" for d in self.listed]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"capture": self.capture, "setup": self.setup, "variant": self.variant,
                "pacing": self.pacing, "identical": self.identical, "cycles": self.cycles,
                "replayed_frames": self.replayed, "compared": dict(self.compared),
                "differences": {k: dict(c) for k, c in self.counts.items()},
                "total_differences": self.total_differences,
                "first_difference": None if self.first is None else self.first.to_dict(),
                "listed": [d.to_dict() for d in self.listed],
                "not_compared": dict(self.not_compared), "notes": list(self.notes),
                "wall_s": self.wall_s}


def _config_for(capture: Capture, run_config: RunConfig | None) -> tuple[RunConfig, str]:
    if run_config is not None:
        source = "--run-config"
    else:
        text = capture.attachment(ATTACHMENT_RUN_CONFIG)
        damaged = [d for d in capture.damage   # by name, or unnamed (its record unreadable)
                   if d.lost in (f"attachment {ATTACHMENT_RUN_CONFIG}", "an attachment")]
        if text is None and damaged:
            raise CaptureError(f"{damaged[0].path}: its {ATTACHMENT_RUN_CONFIG} attachment is "
                               f"damaged ({damaged[0].what}): give the run configuration with "
                               f"--run-config RUN.json (launch writes it to its log directory)")
        if text is None:
            raise CaptureError(f"{capture.path} has no {ATTACHMENT_RUN_CONFIG} attachment (a "
                               f"capture converted from a candump log has none): give the live "
                               f"nodes' run configuration with --run-config RUN.json (launch "
                               f"writes it to its log directory)")
        try:
            run_config = RunConfig.from_json(text.decode())
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            raise CaptureError(f"{capture.path}: its {ATTACHMENT_RUN_CONFIG} attachment is not "
                               f"a run configuration: {exc}") from exc
        source = f"the capture's {ATTACHMENT_RUN_CONFIG}"
    if run_config.pacing != "lockstep":
        raise CaptureError(
            f"{capture.path} was recorded with {run_config.pacing} pacing ({source}): a check "
            f"compares answers bit for bit, which only lockstep guarantees; in real time a late "
            f"frame changes what a node computes (a held set-point, a held torque), so the "
            f"answers depend on that run's timing. Record the run with --pacing lockstep")
    config = RunConfig.from_json(run_config.to_json())
    # the live nodes write no traces into the recorded run's directory and end with the capture
    config.trace_dir = None
    config.hold_forever = False
    if config.derived is None:
        config = prepare(config)
    return config, source


class _Check:
    def __init__(self, plan: Plan, live, report: CheckReport, answer_timeout_s: float,
                 max_listed: int):
        self.plan = plan
        self.live = live
        self.report = report
        self.answer_timeout_s = answer_timeout_s
        self.max_listed = max_listed
        self._first: list[Difference] = []       # the earliest differences (sort_key order)
        self.pending: dict[tuple, tuple[int, CapturedFrame, p.FrameKind, int | None]] = {}
        self.unmatched_live: dict[tuple, tuple[CapturedFrame, int | None, int, int]] = {}
        self.recorded_cycle: int | None = None   # last SYNC read from the capture
        self.sent_cycle: int | None = None       # last SYNC sent to the live nodes
        self.rec_count: Counter = Counter()
        self.live_count: Counter = Counter()
        self.position = 0
        self.waits = 0
        self.timeouts_in_a_row = 0
        self.waiting = True
        self.gave_up_at: int | None = None
        self.stop_sent = False                   # NMT STOP replayed: live nodes end

    # keys: cyclic frames by (COB-ID, cycle, n-th of that cycle); the rest by order per COB-ID
    def _key(self, counts: Counter, frame: CapturedFrame, kind: p.FrameKind,
             reference: int | None) -> tuple[tuple, int | None]:
        cob = frame.arbitration_id
        if kind.name in CYCLIC and len(frame.data) >= 2:
            c16 = int.from_bytes(frame.data[:2], "little")
            cycle = p.unwrap_cycle16(c16, reference if reference is not None else 0)
            counts[(cob, cycle)] += 1
            return (cob, cycle, counts[(cob, cycle)]), cycle
        counts[cob] += 1
        return (cob, counts[cob]), reference

    def compared_heartbeat(self, frame: CapturedFrame) -> bool:
        """Only boot-up heartbeats are compared: the others come by the wall clock, so
        their number varies, even in the stopped state (a joint sends one on NMT STOP,
        and a stopping node's timer may or may not fire once more)."""
        if frame.data != bytes((p.NmtState.BOOT_UP,)):
            return False
        # a recorder started after a node booted has no boot-up of it to compare
        node = frame.arbitration_id - p.HEARTBEAT_BASE
        return self.plan.compare_boot_up and node in self.plan.booted

    def _differ(self, diff: Difference) -> None:
        self.report.identical = False
        self.report.counts.setdefault(diff.frame, Counter())[diff.kind] += 1
        self._first.append(diff)
        if len(self._first) > 4 * self.max_listed + 64:   # keep the earliest few only
            self._first = self.first_differences()

    def first_differences(self) -> list[Difference]:
        return sorted(self._first, key=lambda d: d.sort_key)[:max(1, self.max_listed)]

    def _compare(self, position: int, rec: CapturedFrame, kind: p.FrameKind,
                 cycle: int | None, live: CapturedFrame) -> None:
        self.report.compared[kind.name] += 1
        fields = field_differences(rec, live)
        if fields:
            self._differ(Difference("differs", cycle, kind.name, rec.arbitration_id, kind.node_id,
                                    position, tuple(fields), rec.describe(), live.describe()))

    # --- the recorded side ---------------------------------------------------------
    def expect(self, position: int, frame: CapturedFrame, kind: p.FrameKind) -> None:
        key, cycle = self._key(self.rec_count, frame, kind, self.recorded_cycle)
        live = self.unmatched_live.pop(key, None)
        if live is not None:
            self._compare(position, frame, kind, cycle, live[0])
        else:
            self.pending[key] = (position, frame, kind, cycle)

    def play(self, role: str, frame: CapturedFrame, kind: p.FrameKind) -> None:
        if self.pending:
            self.wait()
        self.live.send(role, frame)
        self.report.replayed += 1
        if kind.name == "SYNC":
            self.sent_cycle = p.decode_sync(frame.data)
            self.report.cycles += 1
        elif kind.name == "NMT" and frame.data[:1] == bytes((p.NmtCommand.STOP,)):
            self.stop_sent = True

    # --- the live side -------------------------------------------------------------
    def _on_live(self, role: str, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        if cob in self.plan.inputs or cob not in self.plan.answers:
            return    # our own frames looped back (udp_multicast), or nobody we compare
        try:
            kind = p.classify(cob)
        except p.UnknownFrameError:
            return
        frame = CapturedFrame.from_message(msg, f"{role}_bus")
        if kind.name == "HEARTBEAT" and not self.compared_heartbeat(frame):
            return
        key, cycle = self._key(self.live_count, frame, kind, self.sent_cycle)
        rec = self.pending.pop(key, None)
        if rec is not None:
            position, rec_frame, rec_kind, rec_cycle = rec
            self._compare(position, rec_frame, rec_kind, rec_cycle, frame)
        else:
            self.unmatched_live[key] = (frame, cycle, self.position, self.waits)

    def wait(self, final: bool = False) -> None:
        """Until every pending recorded answer has its live one (or the timeout)."""
        self.waits += 1
        timeout = self.answer_timeout_s if self.waiting else 0.0
        t_end = time.monotonic() + timeout
        while self.pending:
            remaining = t_end - time.monotonic()
            for role, msg in self.live.receive(max(0.0, min(remaining, 0.25))):
                self._on_live(role, msg)
            if remaining <= 0:
                break
        if self.pending and self.waiting:
            self.timeouts_in_a_row += 1
            if self.timeouts_in_a_row >= GIVE_UP_AFTER_TIMEOUTS:
                self.waiting = False
                self.gave_up_at = self.sent_cycle
        elif not self.pending:
            self.timeouts_in_a_row = 0
        for key, (position, frame, kind, cycle) in self.pending.items():
            self.report.compared[kind.name] += 1
            self._differ(Difference("missing", cycle, kind.name, frame.arbitration_id,
                                    kind.node_id, position, recorded=frame.describe()))
        self.pending.clear()
        self._expire_unmatched(final)

    def _expire_unmatched(self, final: bool) -> None:
        """Live answers the recording never gets to: unexpected.

        A cyclic one once the capture is two cycles further on; any other (SDO, EMCY) only
        at the end: with nodes as processes a recorder may have written an answer after
        several later requests to other nodes, while the live one came at once.
        """
        for key in list(self.unmatched_live):
            frame, cycle, position, _waits = self.unmatched_live[key]
            kind = p.classify(frame.arbitration_id)
            old = (kind.name in CYCLIC and self.recorded_cycle is not None
                   and cycle is not None and self.recorded_cycle > cycle + 2)
            if final or old:
                del self.unmatched_live[key]
                self._differ(Difference("unexpected", cycle, kind.name, frame.arbitration_id,
                                        kind.node_id, position, live=frame.describe()))


FOREIGN_INPUT = ("frames on the robot controller's COB-IDs that it did not send (the codec "
                 "refuses them, or a second COMMAND of a cycle or one of another cycle: "
                 "cansend, a fault injector); not replayed")
# a complaint goes out in its node's EMCY slot, up to EMCY_SLOTS cycles later, and its
# cycle stamp can be one off (when the frame arrived against the other bus)
FOREIGN_REACTION_CYCLES = p.EMCY_SLOTS + 2
FOREIGN_REACTION = (f"EMCYs complaining about a frame within {FOREIGN_REACTION_CYCLES} cycles "
                    f"after such a foreign one (sent in each node's EMCY slot; their cycle stamp "
                    f"depends on when it arrived against the other bus)")
COMPLAINTS = (p.EmcyCode.FRAME_LENGTH, p.EmcyCode.FRAME_RANGE, p.EmcyCode.FRAME_STALE,
              p.EmcyCode.FRAME_CONFLICT, p.EmcyCode.SETPOINT_OUT_OF_RANGE,
              p.EmcyCode.SETPOINT_JUMP)


def _foreign(frame: CapturedFrame, kind: p.FrameKind, cycle: int | None,
             command_seen: bool) -> bool:
    """A frame on an input COB-ID that the recorded node cannot have sent.

    The controller sends only frames its codec decodes, and one COMMAND per cycle,
    stamped with that cycle.  Replaying somebody else's frames would make the live
    nodes' reactions depend on when they arrive against frames on the other bus,
    which lockstep does not fix (seen in the QEMU guest: EMCYs one cycle apart).
    """
    if not frame_decodes(frame):
        return True
    if kind.name == "COMMAND" and cycle is not None:
        return command_seen or int.from_bytes(frame.data[:2], "little") != p.cycle16(cycle)
    return False


def _complaint(frame: CapturedFrame) -> bool:
    try:
        return p.decode_emcy(frame.data).code in COMPLAINTS
    except p.ProtocolError:
        return False


def check_capture(path: str | Path, *, roles: Iterable[str] = (CONTROLLER,),
                  joints: Sequence[int] | None = None, run_config: RunConfig | None = None,
                  bus: BusConfig | None = None, launch: bool = True,
                  answer_timeout_s: float | None = None, max_listed: int = DEFAULT_MAX_LISTED,
                  progress=None) -> CheckReport:
    """Replay ``path``'s recorded controller (and plant) frames into live nodes; compare.

    ``bus`` None: live nodes in this process over virtual buses.  Otherwise they
    are started as processes on ``bus`` (``launch``) or expected there.
    Raises CaptureError / ConfigError for bad input.
    """
    t0 = time.monotonic()
    roles = frozenset(ROLE_ALIASES.get(r, r) for r in roles)
    joints = list(joints) if joints is not None else list(p.JOINT_NODE_IDS)
    capture = Capture(path)
    config, config_source = _config_for(capture, run_config)
    plan = Plan.make(roles, joints, compare_boot_up=bus is None or launch)
    channel_roles = _channel_roles(capture)
    scan = prescan(capture, channel_roles, plan)
    plan.booted = frozenset(scan.booted)
    variant = str(config.scenario.get("variant", "fixed"))
    if answer_timeout_s is None:
        answer_timeout_s = config.timeout_s + 1.0
    live = InProcessLive(config, plan.live_names) if bus is None else \
        BusLive(config, plan.live_names, bus, launch)
    report = CheckReport(str(path), f"{plan.describe()}, {live.where}; run configuration "
                                    f"from {config_source}", variant, config.pacing)
    if channel_roles is None:
        report.notes.append("no robot_emu.capture metadata: frames assigned to the robot and "
                            "plant bus by COB-ID")
    if capture.truncated:
        report.notes.append("the capture is truncated (its recorder was killed): compared up "
                            "to its last whole chunk; live answers after its end are not counted")
    report.notes += capture.warnings()
    cut_short = capture.truncated or capture.intact_until_ns is not None
    if capture.intact_until_ns is not None:
        start = capture.start_ns if capture.start_ns is not None else capture.intact_until_ns
        report.notes.append(f"the capture is damaged: compared up to its first damaged chunk "
                            f"({max(0, capture.intact_until_ns - start) / 1e9:.3f} s after its "
                            f"first frame); live answers after that are not counted")
    check = _Check(plan, live, report, answer_timeout_s, max_listed)
    nodes_end = False
    try:
        _await_live_nodes(live, plan, bus is not None, check)
        command_seen = False          # the recorded cycle's COMMAND was played
        foreign_at: int | None = None  # recorded cycle of the last frame not replayed as foreign
        for position, frame, kind in _bus_frames(capture, channel_roles):
            check.position = position
            cob = frame.arbitration_id
            if kind.name == "SYNC":
                try:
                    check.recorded_cycle = p.decode_sync(frame.data)
                    command_seen = False
                except p.ProtocolError:
                    pass
            if cob in plan.inputs:
                if _foreign(frame, kind, check.recorded_cycle, command_seen):
                    # not the recorded controller's: somebody else's on its COB-ID
                    report.not_compared[FOREIGN_INPUT] += 1
                    foreign_at = check.recorded_cycle
                    continue
                command_seen |= kind.name == "COMMAND"
                check.play("plant" if kind.name == "SENSORS" else "robot", frame, kind)
            elif cob in plan.answers:
                if (kind.name == "EMCY" and foreign_at is not None
                        and check.recorded_cycle is not None
                        and check.recorded_cycle - foreign_at <= FOREIGN_REACTION_CYCLES
                        and _complaint(frame)):
                    report.not_compared[FOREIGN_REACTION] += 1
                    continue
                if not frame_decodes(frame):
                    # no node of this protocol sends a frame its codec refuses: somebody
                    # else's on the bus (cansend, a fault injector), not an answer
                    report.not_compared["recorded frames on an answer's COB-ID that the codec "
                                        "refuses (not sent by a node: injected?)"] += 1
                    continue
                if kind.name == "HEARTBEAT":
                    if not check.compared_heartbeat(frame):
                        report.not_compared["heartbeats after boot-up (their number follows "
                                            "the wall clock)"] += 1
                        continue
                check.expect(position, frame, kind)
            if progress is not None and kind.name == "SYNC" and check.sent_cycle is not None \
                    and check.sent_cycle % 1000 == 0 and check.sent_cycle:
                progress(f"check: cycle {check.sent_cycle}, "
                         f"{report.total_differences} differences so far")
        if cut_short:
            check.wait()
            check.unmatched_live.clear()
        else:
            check.wait(final=False)
            # answers to the last frames (after NMT STOP: the joints' brake requests), extras
            for role, msg in live.receive(SETTLE_S if bus is not None else 0.0):
                check._on_live(role, msg)
            check.wait(final=True)
        nodes_end = check.stop_sent
    finally:
        report.notes += live.finish(nodes_end)
    if check.gave_up_at is not None:
        report.notes.append(f"the live nodes stopped answering at cycle {check.gave_up_at} "
                            f"({GIVE_UP_AFTER_TIMEOUTS} waits of {answer_timeout_s} s in a "
                            f"row); the rest was compared without waiting")
    report.listed = check.first_differences() if not report.identical else []
    report.wall_s = time.monotonic() - t0
    return report


def _await_live_nodes(live, plan: Plan, on_bus: bool, check: _Check) -> None:
    """Before the start-up: a heartbeat from every live node (as the controller waits)."""
    need = {p.HEARTBEAT_BASE + (p.PLANT_NODE_ID if n == PLANT else int(n.split("-")[1]))
            for n in plan.live_names}
    timeout = NODE_START_TIMEOUT_S if on_bus else check.answer_timeout_s
    t_end = time.monotonic() + timeout
    held: list = []
    while need and time.monotonic() < t_end:
        for role, msg in live.receive(min(0.25, max(0.0, t_end - time.monotonic()))):
            need.discard(msg.arbitration_id)
            held.append((role, msg))
    if need:
        missing = ", ".join(node_name(c - p.HEARTBEAT_BASE) for c in sorted(need))
        hint = ""
        if getattr(live, "launcher", None) is not None:
            hint = f"; their logs are in {live.run_dir}"
        raise CaptureError(f"no heartbeat from {missing} within {timeout:.0f} s: the live "
                           f"nodes are not on {getattr(live, 'bus', None) and live.bus.describe()}"
                           f"{hint}")
    for role, msg in held:        # boot-up heartbeats are answers too
        check._on_live(role, msg)
