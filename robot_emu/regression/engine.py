"""The check itself: recorded controller frames into the live nodes in lockstep,
answers matched by COB-ID and cycle, differences reported."""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

import can

from robot_bus import protocol as p
from robot_bus.capture import ATTACHMENT_RUN_CONFIG, CaptureError, CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.capture.replay import NODE_IDS_BY_NAME
from robot_bus.frames import CONTROLLER_NAME, PLANT_NAME, node_name
from robot_bus.transport import BusConfig
from robot_emu.wiring import RunConfig, prepare

from .fields import field_differences, frame_decodes
from .plan import Difference, Plan, _bus_frames, _channel_roles, prescan
from .live import BusLive, InProcessLive

CYCLIC = ("STATUS", "SENSORS", "MOTOR_TORQUE")
NODE_START_TIMEOUT_S = 60.0      # launched processes: imports and kernel build take a while
GIVE_UP_AFTER_TIMEOUTS = 3       # waits in a row that timed out: stop waiting, just compare
SETTLE_S = 0.3                   # processes: how long to listen for extra answers at the end
DEFAULT_MAX_LISTED = 10
# --as names a role by a node's name or alias (replay's --nodes spelling)
ROLE_ALIASES = {alias: node_name(node_id) for alias, node_id in NODE_IDS_BY_NAME.items()
                if node_id in (p.CONTROLLER_NODE_ID, p.PLANT_NODE_ID)}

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
    tolerance: dict = field(default_factory=dict)            # unit -> accepted |difference|
    tolerated: dict = field(default_factory=dict)            # field -> [frames, largest, unit]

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
        if self.identical and self.tolerated:
            within = "; ".join(f"{name} in {n} frames, at most {largest:.3g} {unit}"
                               for name, (n, largest, unit) in sorted(self.tolerated.items()))
            limits = ", ".join(f"{v:g} {u}" for u, v in sorted(self.tolerance.items()))
            lines.append(f"result: within tolerance ({limits}): {within}")
            return "\n".join(lines)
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
                "tolerance": dict(self.tolerance),
                "tolerated": {k: {"frames": n, "largest": m, "unit": u}
                              for k, (n, m, u) in self.tolerated.items()},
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
    # the live nodes write no traces into the recorded run's directory and end with the capture
    config = replace(RunConfig.from_json(run_config.to_json()), trace_dir=None, hold_forever=False)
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
        fields = field_differences(rec, live, self.report.tolerance, self.report.tolerated)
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


def check_capture(path: str | Path, *, roles: Iterable[str] = (CONTROLLER_NAME,),
                  joints: Sequence[int] | None = None, run_config: RunConfig | None = None,
                  bus: BusConfig | None = None, launch: bool = True,
                  answer_timeout_s: float | None = None, max_listed: int = DEFAULT_MAX_LISTED,
                  progress=None, tolerance: dict[str, float] | None = None) -> CheckReport:
    """Replay ``path``'s recorded controller (and plant) frames into live nodes; compare.

    ``bus`` None: live nodes in this process over virtual buses.  Otherwise they
    are started as processes on ``bus`` (``launch``) or expected there.
    ``tolerance`` (unit -> largest |difference|, e.g. {"N m": 0.05, "rad": 1e-5}): a
    float or foreign joint's quantities within it count as equal.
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
    plan = replace(plan, booted=frozenset(scan.booted))
    variant = config.scenario.variant
    if answer_timeout_s is None:
        answer_timeout_s = config.timeout_s + 1.0
    live = InProcessLive(config, plan.live_names) if bus is None else \
        BusLive(config, plan.live_names, bus, launch)
    report = CheckReport(str(path), f"{plan.describe()}, {live.where}; run configuration "
                                    f"from {config_source}", variant, config.pacing,
                         tolerance=dict(tolerance or {}))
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
    need = {p.HEARTBEAT_BASE + (p.PLANT_NODE_ID if n == PLANT_NAME else int(n.split("-")[1]))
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
