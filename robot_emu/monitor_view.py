"""What `robot-emu monitor` shows, without a bus: decode, keep statistics, render.

``BusMonitor.feed(timestamp, arbitration_id, data, is_fd)`` takes one frame as
a bus delivered it, decodes it with ``robot_bus.protocol.decode`` and keeps:

- the per-axis view: from COMMAND the set-point q2d, from STATUS q2, tau,
  tau_m, the joint state and the kernel flags, and the tracking error q2d - q2
  of the *same* cycle (STATUS(k) against COMMAND(k), as the robot controller
  computes it); from the plant bus SENSORS (q1, q2, tau) and MOTOR_TORQUE
  (tau_m, brake);
- per COB-ID frame counts and rates, and the bus load: the worst-case bus
  time (``robot_bus.bustime.frame_time_s``) of the frames actually seen,
  per second of the frames' own timestamps, per bus;
- SYNC cycle numbers (gaps and repeats), heartbeat states per node, the last
  EMCYs decoded to names, and the frames that did not decode (unknown COB-ID,
  wrong length, a value outside the protocol) counted by reason.

Nothing here opens a bus or reads a clock: every time is a frame's timestamp
(or ``now`` passed in), so tests feed frames made by the codec and check the
numbers.  ``render`` turns the view into the text block the live monitor
redraws; ``FrameEvent.line`` is the one-line-per-frame form (``--lines``).
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Any

from robot_bus import protocol as p
from robot_bus.frames import bus_of
from robot_bus.frames import node_name as frame_node_name
from robot_bus.bustime import (CLASSIC_DATA_LENGTHS, FD_DATA_LENGTHS, BusBudgetError, BusTiming,
                               frame_time_s)

# joint_law.h JL_FLAG_* (the kernel flags byte of STATUS and MOTOR_TORQUE);
# tests/test_monitor.py checks these against joint_dsp.kernel.
KERNEL_FLAGS = ((0x01, "SATURATED"), (0x02, "INVALID_INPUT"), (0x04, "NOT_PRIMED"),
                (0x08, "INTERNAL_SAT"), (0x10, "INPUT_CLIPPED"))
SENSOR_STATUS_FLAGS = ((0x01, "BRAKE_ENGAGED"), (0x02, "TORQUE_HELD"))
BUSES = ("robot", "plant")
PLANT_BUS_FRAMES = ("SENSORS", "MOTOR_TORQUE")
HEARTBEAT_SILENT_S = 1.0  # a heartbeat older than this is shown as silent (period: 0.1 s)
_COMMANDS_KEPT = 16        # COMMAND frames kept to match STATUS(k) with COMMAND(k)


def node_name(node_id: int | None) -> str:
    if node_id is None:
        return "all"
    return frame_node_name(node_id)


def flag_names(flags: int, table=KERNEL_FLAGS) -> list[str]:
    names = [name for bit, name in table if flags & bit]
    rest = flags & ~sum(bit for bit, _ in table)
    if rest:
        names.append(f"0x{rest:02x}")
    return names


def _flags_text(flags: int, table=KERNEL_FLAGS) -> str:
    return "|".join(flag_names(flags, table)) or "-"


@dataclass
class FrameEvent:
    """One frame as the monitor saw it (what ``--lines`` prints)."""

    t_s: float                 # since the first frame
    bus: str
    arbitration_id: int
    data: bytes
    is_fd: bool
    kind: p.FrameKind | None   # None: unknown COB-ID
    value: Any = None          # the decoded frame (None if it did not decode)
    error: str | None = None   # why it did not decode
    reason: str | None = None  # the counted reason ("unknown COB-ID", "STATUS length", ...)
    cycle: int | None = None   # full cycle number (16-bit counters unwrapped against SYNC)

    @property
    def ok(self) -> bool:
        return self.error is None

    def line(self) -> str:
        head = f"{self.t_s:10.6f} 0x{self.arbitration_id:03x}"
        if self.error is not None:
            name = self.kind.name if self.kind is not None else "?"
            return (f"{head} {name} UNDECODABLE ({self.reason}): {self.error} "
                    f"data={self.data.hex()}")
        return f"{head} {describe(self.kind, self.value, self.cycle)}"


def _cycle_text(cycle: int | None, value) -> str:
    return f"cycle={cycle if cycle is not None else value.cycle16}"


def describe(kind: p.FrameKind, value, cycle: int | None = None) -> str:
    """One decoded frame as text: name, sender, fields with units."""
    name = kind.name
    who = node_name(kind.node_id)
    if name == "SYNC":
        return f"SYNC cycle={value}"
    if name == "COMMAND":
        q = " ".join(f"{v:.4f}" for v in value.q2d_rad)
        g = " ".join(f"{v:.2f}" for v in value.gravity_nm)
        return (f"COMMAND {_cycle_text(cycle, value)} mode={value.mode.name} "
                f"enable=0x{value.enable_mask:02x} q2d=[{q}] rad g=[{g}] N m")
    if name == "STATUS":
        return (f"STATUS {who} {_cycle_text(cycle, value)} state={value.state.name} "
                f"flags={_flags_text(value.flags)} q2={value.q2_rad:.4f} rad "
                f"tau={value.tau_nm:.2f} N m tau_m={value.tau_m_nm:.2f} N m")
    if name == "SENSORS":
        return (f"SENSORS {who} {_cycle_text(cycle, value)} "
                f"status={_flags_text(int(value.status), SENSOR_STATUS_FLAGS)} "
                f"q1={value.q1_rad:.4f} rad q2={value.q2_rad:.4f} rad tau={value.tau_nm:.3f} N m")
    if name == "MOTOR_TORQUE":
        return (f"MOTOR_TORQUE {who} {_cycle_text(cycle, value)} flags={_flags_text(value.flags)} "
                f"tau_m={value.tau_m_nm:.3f} N m brake={'on' if value.brake else 'off'}")
    if name == "NMT":
        command, node = value
        return f"NMT {command.name} node={'all' if node == 0 else node_name(node)}"
    if name == "HEARTBEAT":
        return f"HEARTBEAT {who} state={value.name}"
    if name == "EMCY":
        return (f"EMCY {who} {value.code.name} (0x{int(value.code):04x}) "
                f"detail={value.detail} [{emcy_detail(value.code, value.detail)}] "
                f"register=0x{value.error_register:02x} node_state={value.node_state} "
                f"cycle16={value.cycle16}")
    if name in ("SDO_REQUEST", "SDO_RESPONSE"):
        return f"{name} {who} {describe_sdo(name, value)}"
    return f"{name} {who} {value!r}"


def emcy_detail(code: p.EmcyCode, detail: int) -> str:
    """The EMCY detail word in words (docs/protocol.md: what it carries per code)."""
    if code in (p.EmcyCode.FRAME_LENGTH, p.EmcyCode.FRAME_STALE):
        try:
            kind = p.classify(detail)
            who = f" {node_name(kind.node_id)}" if kind.node_id is not None else ""
            return f"COB-ID 0x{detail:03x} ({kind.name}{who})"
        except p.UnknownFrameError:
            return f"COB-ID 0x{detail:03x}"
    if code == p.EmcyCode.COMMUNICATION_TIMEOUT:
        return f"{node_name(detail)} silent"
    if code in (p.EmcyCode.FRAME_RANGE, p.EmcyCode.SETPOINT_OUT_OF_RANGE,
                p.EmcyCode.INVALID_SENSOR_INPUT, p.EmcyCode.TORQUE_SATURATED):
        return f"axis {detail}"
    if code == p.EmcyCode.PARAMETER_REFUSED:
        return {1: "gains make the sampled loop unstable", 0xFFFF: "NMT START without gains"}.get(
            detail, f"gains break condition ({detail})")
    return f"detail {detail}"


def describe_sdo(name: str, frame: p.SdoFrame) -> str:
    key = (frame.index, frame.subindex)
    where = f"0x{frame.index:04x}.{frame.subindex}"
    obj = p.JOINT_OBJECT_BY_KEY.get(key)
    label = f"{obj.name} ({where})" if obj else where
    if frame.is_abort:
        return f"abort {label}: {p.abort_name(frame.abort_code)} (0x{frame.abort_code:08x})"
    if frame.command == p.SDO_UPLOAD_REQUEST:
        return f"upload {label}"
    if frame.command == p.SDO_DOWNLOAD_RESPONSE:
        return f"download ok {label}"
    value = frame.data[:frame.size].hex() if frame.size else frame.data.hex()
    if obj is not None and frame.size == obj.size:
        v = p.unpack_value(obj, frame.data)
        value = f"{v:.6g}" if isinstance(v, float) else str(v)
    verb = "download" if name == "SDO_REQUEST" else "upload"
    return f"{verb} {label} = {value}"


@dataclass
class AxisView:
    """What the bus says about one axis (latest frames)."""

    axis: int
    q2d_rad: float | None = None           # from the latest COMMAND
    command_cycle: int | None = None
    status: p.Status | None = None
    status_cycle: int | None = None
    error_rad: float | None = None         # q2d(k) - q2(k) of the latest STATUS(k)
    max_abs_error_rad: float = 0.0
    sensors: p.SensorsFrame | None = None
    sensors_cycle: int | None = None
    motor: p.MotorTorque | None = None
    motor_cycle: int | None = None

    def to_dict(self) -> dict:
        s, se, m = self.status, self.sensors, self.motor

        def deg(v):
            return None if v is None else math.degrees(v)
        return {
            "axis": self.axis, "cycle": self.status_cycle,
            "q2d_deg": deg(self.q2d_rad), "command_cycle": self.command_cycle,
            "q2_deg": deg(s.q2_rad) if s else None,
            "error_mrad": None if self.error_rad is None else self.error_rad * 1e3,
            "max_abs_error_mrad": self.max_abs_error_rad * 1e3,
            "tau_nm": s.tau_nm if s else None, "tau_m_nm": s.tau_m_nm if s else None,
            "state": s.state.name if s else None, "flags": s.flags if s else None,
            "flag_names": flag_names(s.flags) if s else None,
            "sensors_cycle": self.sensors_cycle,
            "sensors_q1_deg": deg(se.q1_rad) if se else None,
            "sensors_q2_deg": deg(se.q2_rad) if se else None,
            "sensors_tau_nm": se.tau_nm if se else None,
            "sensors_status": flag_names(int(se.status), SENSOR_STATUS_FLAGS) if se else None,
            "motor_cycle": self.motor_cycle,
            "motor_tau_m_nm": m.tau_m_nm if m else None,
            "motor_brake": m.brake if m else None,
            "motor_flags": m.flags if m else None,
        }


@dataclass
class IdStats:
    bus: str
    arbitration_id: int
    name: str
    node: str
    count: int = 0
    bus_time_s: float = 0.0
    undecodable: int = 0


@dataclass
class _Recent:
    """Frames of the last ``window_s`` seconds: (t, key, bus time)."""

    window_s: float
    frames: collections.deque = field(default_factory=collections.deque)

    def add(self, t: float, key, bus_time_s: float) -> None:
        self.frames.append((t, key, bus_time_s))

    def prune(self, now: float) -> None:
        start = now - self.window_s
        while self.frames and self.frames[0][0] <= start:
            self.frames.popleft()


class BusMonitor:
    """Decodes frames and keeps the view and the statistics (no I/O, no clock).

    ``timing``: the bit timing bus load is computed with (default: CAN FD
    1 Mbit/s / 5 Mbit/s BRS, as the emulator's bus budget); ``window_s``: the
    window of the "recent" rates and loads; ``emcy_kept``: how many EMCYs the
    view keeps.
    """

    def __init__(self, timing: BusTiming = BusTiming(), *, window_s: float = 1.0,
                 emcy_kept: int = 8, errors_kept: int = 8):
        if not window_s > 0:
            raise ValueError(f"window_s = {window_s!r}: must be > 0 seconds")
        self.timing = timing
        self.window_s = window_s
        self.t0: float | None = None
        self.t_last: float | None = None
        self.frames = 0
        self.by_id: dict[tuple[str, int], IdStats] = {}
        self._recent = _Recent(window_s)
        self.bus_time_s = {b: 0.0 for b in BUSES}
        self.axes = {a: AxisView(a) for a in p.JOINT_NODE_IDS}
        self.sync_cycle: int | None = None     # the latest SYNC's cycle
        self.first_sync_cycle: int | None = None
        self.syncs = 0
        self.sync_gaps = 0                     # SYNC(k) after SYNC(j), k > j + 1
        self.sync_cycles_skipped = 0           # sum of k - j - 1 over the gaps
        self.sync_repeats = 0                  # SYNC(k) after SYNC(j), k <= j
        self._commands: collections.OrderedDict[int, p.Command] = collections.OrderedDict()
        self.last_command: p.Command | None = None
        self.command_cycle: int | None = None
        self.status_without_command = 0        # STATUS(k) whose COMMAND(k) was not seen
        self.heartbeats: dict[int, dict] = {}
        self.emcy: collections.deque = collections.deque(maxlen=emcy_kept)
        self.emcy_count = 0
        self.nmt: list[dict] = []
        self.sdo_frames = 0
        self.undecodable = 0
        self.undecodable_by_reason: collections.Counter = collections.Counter()
        self.undecodable_last: collections.deque = collections.deque(maxlen=errors_kept)
        self._frame_time_cache: dict[tuple[int, bool], float] = {}

    # --- input --------------------------------------------------------------------------
    def feed(self, timestamp: float, arbitration_id: int, data, is_fd: bool,
             bus: str | None = None) -> FrameEvent:
        """One frame: decode it, update the view; returns what was seen.

        ``bus``: which bus it came from ("robot", "plant"); None: by its COB-ID.
        """
        data = bytes(data)
        t = float(timestamp)
        if self.t0 is None:
            self.t0 = t
        self.t_last = t if self.t_last is None else max(self.t_last, t)
        bus = bus or bus_of(arbitration_id)
        self.frames += 1
        bus_time = self._frame_time(len(data), bool(is_fd))
        self.bus_time_s[bus] = self.bus_time_s.get(bus, 0.0) + bus_time
        key = (bus, arbitration_id)
        stats = self.by_id.get(key)
        kind = None
        try:
            kind = p.classify(arbitration_id)
        except p.UnknownFrameError:
            pass
        if stats is None:
            stats = self.by_id[key] = IdStats(bus, arbitration_id,
                                              kind.name if kind else "unknown",
                                              node_name(kind.node_id) if kind and
                                              kind.node_id is not None else "-")
        stats.count += 1
        stats.bus_time_s += bus_time
        self._recent.add(t, key, bus_time)
        self._recent.prune(self.t_last)
        event = FrameEvent(t - self.t0, bus, arbitration_id, data, bool(is_fd), kind)
        if kind is None:
            return self._undecodable(event, stats, "unknown COB-ID",
                                     f"COB-ID 0x{arbitration_id:03x} is not a frame of this "
                                     f"protocol")
        try:
            _, value = p.decode(arbitration_id, data)
        except p.FrameLengthError as exc:
            return self._undecodable(event, stats, f"{kind.name} length", str(exc))
        except p.ProtocolError as exc:
            return self._undecodable(event, stats, f"{kind.name} value", str(exc))
        event.value = value
        self._apply(event, t)
        return event

    def _frame_time(self, length: int, is_fd: bool) -> float:
        key = (length, is_fd)
        cached = self._frame_time_cache.get(key)
        if cached is not None:
            return cached
        fd = is_fd and self.timing.fd
        lengths = FD_DATA_LENGTHS if (fd or length > 8) else CLASSIC_DATA_LENGTHS
        # a length no CAN frame has (a malformed frame over UDP): the next one that exists
        valid = next((n for n in lengths if n >= length), lengths[-1])
        try:
            t = frame_time_s(valid, self.timing, fd=fd or valid > 8)
        except BusBudgetError:    # an FD-length frame on a classic bus
            t = frame_time_s(8, self.timing, fd=False) * math.ceil(valid / 8)
        self._frame_time_cache[key] = t
        return t

    def _undecodable(self, event: FrameEvent, stats: IdStats, reason: str,
                     message: str) -> FrameEvent:
        event.error, event.reason = message, reason
        stats.undecodable += 1
        self.undecodable += 1
        self.undecodable_by_reason[reason] += 1
        self.undecodable_last.append({"t_s": event.t_s, "cob_id": f"0x{event.arbitration_id:03x}",
                                      "reason": reason, "message": message,
                                      "data": event.data.hex()})
        return event

    def note_undecodable(self, reason: str, message: str) -> None:
        """A frame the transport could not even deliver as a CAN data frame."""
        self.undecodable += 1
        self.undecodable_by_reason[reason] += 1
        self.undecodable_last.append({"t_s": self.duration_s, "cob_id": "-", "reason": reason,
                                      "message": message, "data": ""})

    def _unwrap(self, cycle16: int) -> int | None:
        if self.sync_cycle is None:
            return None
        return p.unwrap_cycle16(cycle16, self.sync_cycle)

    def _apply(self, event: FrameEvent, t: float) -> None:
        kind, value = event.kind, event.value
        name = kind.name
        if name == "SYNC":
            k = value
            if self.sync_cycle is not None:
                if k > self.sync_cycle + 1:
                    self.sync_gaps += 1
                    self.sync_cycles_skipped += k - self.sync_cycle - 1
                elif k <= self.sync_cycle:
                    self.sync_repeats += 1
            if self.first_sync_cycle is None:
                self.first_sync_cycle = k
            self.sync_cycle = k
            self.syncs += 1
            event.cycle = k
        elif name == "COMMAND":
            event.cycle = self._unwrap(value.cycle16)
            self._commands[value.cycle16] = value
            self._commands.move_to_end(value.cycle16)
            while len(self._commands) > _COMMANDS_KEPT:
                self._commands.popitem(last=False)
            self.last_command = value
            self.command_cycle = event.cycle
            for a, view in self.axes.items():
                view.q2d_rad = value.q2d_rad[a - 1]
                view.command_cycle = event.cycle
        elif name == "STATUS":
            event.cycle = self._unwrap(value.cycle16)
            view = self.axes[kind.node_id]
            view.status, view.status_cycle = value, event.cycle
            command = self._commands.get(value.cycle16)
            if command is None:
                self.status_without_command += 1
                view.error_rad = None
            else:
                view.error_rad = command.q2d_rad[kind.node_id - 1] - value.q2_rad
                view.max_abs_error_rad = max(view.max_abs_error_rad, abs(view.error_rad))
        elif name == "SENSORS":
            event.cycle = self._unwrap(value.cycle16)
            view = self.axes[kind.node_id]
            view.sensors, view.sensors_cycle = value, event.cycle
        elif name == "MOTOR_TORQUE":
            event.cycle = self._unwrap(value.cycle16)
            view = self.axes[kind.node_id]
            view.motor, view.motor_cycle = value, event.cycle
        elif name == "HEARTBEAT":
            hb = self.heartbeats.setdefault(kind.node_id, {"count": 0})
            hb.update(state=value.name, t_s=t - self.t0)
            hb["count"] += 1
        elif name == "EMCY":
            self.emcy_count += 1
            self.emcy.append({"t_s": t - self.t0, "node": node_name(kind.node_id),
                              "code": f"0x{int(value.code):04x}", "name": value.code.name,
                              "detail": value.detail,
                              "detail_text": emcy_detail(value.code, value.detail),
                              "node_state": value.node_state,
                              "cycle16": value.cycle16, "cycle": self._unwrap(value.cycle16)})
        elif name == "NMT":
            command, node = value
            self.nmt.append({"t_s": t - self.t0, "command": command.name,
                             "node": "all" if node == 0 else node_name(node)})
        elif name in ("SDO_REQUEST", "SDO_RESPONSE"):
            self.sdo_frames += 1

    # --- output -------------------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        if self.t0 is None or self.t_last is None:
            return 0.0
        return self.t_last - self.t0

    def _span(self, now: float) -> float:
        """Length of the recent window at ``now`` (shorter at the start)."""
        if self.t0 is None:
            return 0.0
        return min(self.window_s, max(0.0, now - self.t0))

    def recent(self, now: float | None = None) -> tuple[dict, dict]:
        """({(bus, id): frames/s}, {bus: load fraction}) over the last ``window_s``
        before ``now`` (default: the latest frame's timestamp)."""
        now = self.t_last if now is None else now
        rates: dict = {key: 0.0 for key in self.by_id}
        loads = {b: 0.0 for b in self.bus_time_s}
        if now is None:
            return rates, loads
        self._recent.prune(now)
        span = self._span(now)
        counts: collections.Counter = collections.Counter()
        busy: collections.Counter = collections.Counter()
        for t, key, bus_time in self._recent.frames:
            if t <= now:
                counts[key] += 1
                busy[key[0]] += bus_time
        if span <= 0:
            return rates, loads
        for key, n in counts.items():
            rates[key] = n / span
        for b, s in busy.items():
            loads[b] = s / span
        return rates, loads

    def average_rates(self) -> dict:
        d = self.duration_s
        return {key: (s.count / d if d > 0 else 0.0) for key, s in self.by_id.items()}

    def average_load(self) -> dict:
        d = self.duration_s
        return {b: (s / d if d > 0 else 0.0) for b, s in self.bus_time_s.items()}

    def stats(self, now: float | None = None) -> dict:
        """Everything as JSON-ready data (``--json``)."""
        rates, loads = self.recent(now)
        averages = self.average_rates()
        avg_load = self.average_load()
        return {
            "duration_s": self.duration_s, "frames": self.frames,
            "timing": self.timing.describe(), "window_s": self.window_s,
            "by_cob_id": [{"bus": s.bus, "cob_id": f"0x{s.arbitration_id:03x}", "name": s.name,
                           "node": s.node, "count": s.count, "rate_hz": averages[key],
                           "recent_rate_hz": rates.get(key, 0.0), "undecodable": s.undecodable,
                           "bus_time_s": s.bus_time_s}
                          for key, s in sorted(self.by_id.items(),
                                               key=lambda kv: (kv[0][1], kv[0][0]))],
            "bus_load": {b: {"average": avg_load[b], "recent": loads.get(b, 0.0),
                             "bus_time_s": self.bus_time_s[b]}
                         for b in self.bus_time_s if self.bus_time_s[b] or b == "robot"},
            "sync": {"count": self.syncs, "first_cycle": self.first_sync_cycle,
                     "last_cycle": self.sync_cycle, "gaps": self.sync_gaps,
                     "cycles_skipped": self.sync_cycles_skipped, "repeats": self.sync_repeats},
            "command": None if self.last_command is None else {
                "cycle": self.command_cycle, "mode": self.last_command.mode.name,
                "enable_mask": self.last_command.enable_mask},
            "status_without_command": self.status_without_command,
            "axes": [v.to_dict() for v in self.axes.values()],
            "heartbeats": {node_name(n): dict(hb) for n, hb in sorted(self.heartbeats.items())},
            "emcy": {"count": self.emcy_count, "last": list(self.emcy)},
            "nmt": self.nmt[-8:], "sdo_frames": self.sdo_frames,
            "undecodable": {"count": self.undecodable,
                            "by_reason": dict(self.undecodable_by_reason),
                            "last": list(self.undecodable_last)},
        }


def _num(v: float | None, fmt: str, width: int) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:{width}{fmt}}"


def render(monitor: BusMonitor, *, now: float | None = None, plant: bool = False,
           title: str = "robot-emu monitor") -> str:
    """The live view as one text block (no ANSI codes: the caller redraws)."""
    m = monitor
    rates, loads = m.recent(now)
    lines = [f"{title}  t {m.duration_s:8.3f} s  frames {m.frames}  "
             f"undecodable {m.undecodable}  cycle "
             f"{m.sync_cycle if m.sync_cycle is not None else '-'}"
             + (f"  (SYNC gaps {m.sync_gaps}, repeats {m.sync_repeats})"
                if m.sync_gaps or m.sync_repeats else "")]
    if m.last_command is not None:
        lines.append(f"COMMAND cycle {m.command_cycle if m.command_cycle is not None else '-'}"
                     f" mode {m.last_command.mode.name} enable 0x{m.last_command.enable_mask:02x}")
    head = (f"{'axis':>4} {'cycle':>7} {'q2d_deg':>9} {'q2_deg':>9} {'err_mrad':>8} "
            f"{'tau_Nm':>8} {'tau_m_Nm':>8} {'state':<15} {'flags':<12}")
    if plant:
        head += (f" | {'q1_deg':>9} {'tau_s_Nm':>9} {'tau_m_cmd':>9} {'brake':<5}")
    lines += ["", head, "-" * len(head)]
    for a, v in m.axes.items():
        s = v.status
        q2d = None if v.q2d_rad is None else math.degrees(v.q2d_rad)
        row = (f"{a:>4} {v.status_cycle if v.status_cycle is not None else '-':>7} "
               f"{_num(q2d, '.3f', 9)} {_num(math.degrees(s.q2_rad) if s else None, '.3f', 9)} "
               f"{_num(None if v.error_rad is None else v.error_rad * 1e3, '.3f', 8)} "
               f"{_num(s.tau_nm if s else None, '.2f', 8)} "
               f"{_num(s.tau_m_nm if s else None, '.2f', 8)} "
               f"{(s.state.name if s else '-'):<15} {(_flags_text(s.flags) if s else '-'):<12}")
        if plant:
            se, mo = v.sensors, v.motor
            brake = '-' if mo is None else ('on' if mo.brake else 'off')
            row += (f" | {_num(math.degrees(se.q1_rad) if se else None, '.3f', 9)} "
                    f"{_num(se.tau_nm if se else None, '.2f', 9)} "
                    f"{_num(mo.tau_m_nm if mo else None, '.3f', 9)} {brake:<5}")
        lines.append(row)
    # bus load and frame rates
    lines.append("")
    for b in BUSES:
        if b == "plant" and not (plant or m.bus_time_s.get("plant")):
            continue
        avg = m.average_load().get(b, 0.0)
        lines.append(f"{b} bus load {100 * loads.get(b, 0.0):5.1f} % (last {m.window_s:g} s), "
                     f"{100 * avg:5.1f} % on average; {m.timing.describe()}, worst-case stuffing")
    lines.append(f"{'COB-ID':<6} {'frame':<13} {'node':<17} {'bus':<5} {'rate_hz':>9} "
                 f"{'count':>9} {'bad':>5}")
    for key, s in sorted(m.by_id.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        lines.append(f"0x{s.arbitration_id:03x}  {s.name:<13} {s.node:<17} {s.bus:<5} "
                     f"{rates.get(key, 0.0):9.1f} {s.count:9d} {s.undecodable:5d}")
    # heartbeats, EMCY, undecodable
    if m.heartbeats:
        t_now = (m.t_last if now is None else now) - (m.t0 or 0.0)

        def hb_text(n, h):
            silent = t_now - h["t_s"]
            return f"{node_name(n)}={h['state']}" + (
                f" (silent {silent:.1f} s)" if silent > HEARTBEAT_SILENT_S else "")
        hb = "  ".join(hb_text(n, h) for n, h in sorted(m.heartbeats.items()))
        lines += ["", f"heartbeats: {hb}"]
    if m.nmt:
        last = m.nmt[-1]
        lines.append(f"last NMT: {last['command']} to {last['node']} at {last['t_s']:.3f} s")
    lines.append("")
    lines.append(f"EMCY: {m.emcy_count}" + (" (latest last)" if m.emcy else ""))
    for e in m.emcy:
        lines.append(f"  {e['t_s']:9.3f} s {e['node']:<17} {e['name']} ({e['code']}) "
                     f"{e['detail_text']} (cycle {e['cycle'] if e['cycle'] is not None else e['cycle16']})")
    lines.append(f"undecodable frames: {m.undecodable}")
    for reason, n in sorted(m.undecodable_by_reason.items()):
        lines.append(f"  {n:7d}  {reason}")
    if m.undecodable_last:
        e = m.undecodable_last[-1]
        lines.append(f"  latest: {e['cob_id']} {e['message']}")
    return "\n".join(lines)
