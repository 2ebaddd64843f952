"""What a check compares: the plan (roles, joints, which COB-IDs are answers), the
capture's frames per bus and what a first pass over them finds."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Iterator, Sequence

from robot_bus import protocol as p
from robot_bus.capture import META_CAPTURE, CaptureError, CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.frames import PLANT_NAME, cob_ids_sent_by, node_name

from .fields import FieldDifference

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


@dataclass(frozen=True)
class Plan:
    """Which recorded frames are played (inputs) and which are compared (answers)."""

    roles: frozenset
    joints: tuple[int, ...]           # live joints
    live_names: tuple[str, ...]
    inputs: frozenset                 # COB-IDs played from the capture
    answers: frozenset                # COB-IDs compared
    compare_boot_up: bool = True
    booted: frozenset = frozenset()   # nodes whose boot-up heartbeat the capture has

    @classmethod
    def make(cls, roles: frozenset, joints: Sequence[int], compare_boot_up: bool = True) -> "Plan":
        # from the frame table: who sends which frame
        controller = set(cob_ids_sent_by(p.CONTROLLER_NODE_ID, joints))
        answers = set().union(*(cob_ids_sent_by(j) for j in joints))
        names = [node_name(j) for j in joints]
        plant = cob_ids_sent_by(p.PLANT_NODE_ID, joints)
        if PLANT_NAME in roles:
            controller |= plant - cob_ids_sent_by(p.PLANT_NODE_ID)    # the live joints' SENSORS
        else:
            answers |= plant
            names = [PLANT_NAME] + names
        return cls(roles, tuple(joints), tuple(names), frozenset(controller),
                   frozenset(answers), compare_boot_up)

    def describe(self) -> str:
        played = "the recorded robot controller's frames"
        if PLANT_NAME in self.roles:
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
    sensors_seen = {j: False for j in plan.joints} if PLANT_NAME in plan.roles else {}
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
