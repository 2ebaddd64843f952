"""Decoded channels of a capture: per-cycle joint states, set-points, bus statistics.

``CycleDecoder`` turns raw frames, in the order one bus delivered them, into
ROS 2 messages (dicts for ``ros2.encoder_for``) that Foxglove plots.  The
recorder calls ``feed`` for every frame it writes and ``finish`` at the end;
``robot-emu capture plot`` runs it over a capture's raw frames when the file
has no decoded topics.

Cycles
------
Every channel (bus) is cut into cycles on its own, by arrival order:

- a cycle k starts at SYNC(k) (any SYNC with another counter starts a new
  cycle, also one going backwards: a restarted controller);
- on a bus without SYNC (the plant bus) it starts at the first frame whose
  16-bit cycle field is newer than the open cycle.  On a bus that has carried
  SYNC, only a frame of exactly the next cycle may open it (so a dropped SYNC
  costs that SYNC, not the cycle, and a garbled counter cannot jump ahead).

The 16-bit counters are unwrapped against the channel's open cycle
(``protocol.unwrap_cycle16``).  Arrival statistics (frames, payload, bus time,
undecodable) belong to the cycle in whose window the frame arrived.  Slot
contents (SENSORS of axis 3, COMMAND ...) belong to the cycle their counter
names: a frame of an earlier cycle that arrives late still fills its slot,
because a cycle is emitted only ``late_cycles`` (8) cycles after the next one
began (or at ``finish``); older or repeated ones are counted as stale.  Frames before a
channel's first cycle (start-up: heartbeats, SDO) belong to no cycle.

Per cycle and channel the decoder emits (message time: the receive time of
the frame that opened the cycle, SYNC on the robot bus, normally SENSORS of
axis 1 on the plant bus):

- ``/robot_emu/joint_states``: link position q2 (SENSORS, Q7.24 rad) and joint
  torque tau (SENSORS, Q15.16 N m) as position / effort; velocity is empty;
- ``/robot_emu/motor_states``: motor position q1 (SENSORS) and the motor
  torque command tau_m (MOTOR_TORQUE, Q15.16 N m);
- ``/robot_emu/joint_status``: q2 and tau as the joints reported them in STATUS
  (Q7.24 rad, 0.01 N m);
- ``/robot_emu/set_points``: the controller's COMMAND (only for a cycle that
  has one);
- ``/robot_emu/bus_stats``: one BusCycleStats per channel.

An axis whose frame is missing from a cycle is NaN in that slot, so plots
show a gap.  Values are the wire values exactly (raw integer x LSB, as the
codec computes them).  Bad frames never raise: wrong length, an enumeration
or reserved bit the codec would refuse, an unknown COB-ID, extended, remote
or error frames all count as undecodable.
"""
from __future__ import annotations

import math
from typing import Mapping

from .. import protocol as p
from ..frames import CYCLE_PERIOD_S, LAYOUTS
from ..bustime import BusBudgetError, BusTiming, frame_time_s
from . import ros2
from .frames import FD_LENGTHS, CaptureError, CapturedFrame

JOINT_STATES_TOPIC = "/robot_emu/joint_states"
MOTOR_STATES_TOPIC = "/robot_emu/motor_states"
JOINT_STATUS_TOPIC = "/robot_emu/joint_status"
SET_POINTS_TOPIC = "/robot_emu/set_points"
BUS_STATS_TOPIC = "/robot_emu/bus_stats"
DECODED_TOPICS = (JOINT_STATES_TOPIC, MOTOR_STATES_TOPIC, JOINT_STATUS_TOPIC, SET_POINTS_TOPIC,
                  BUS_STATS_TOPIC)
TOPIC_TYPES = {JOINT_STATES_TOPIC: ros2.JOINT_STATE_TYPE, MOTOR_STATES_TOPIC: ros2.JOINT_STATE_TYPE,
               JOINT_STATUS_TOPIC: ros2.JOINT_STATE_TYPE, SET_POINTS_TOPIC: ros2.SET_POINTS_TYPE,
               BUS_STATS_TOPIC: ros2.BUS_CYCLE_STATS_TYPE}

JOINT_NAMES = tuple(f"joint_{a}" for a in p.JOINT_NODE_IDS)
ROLES = ("robot", "plant", "robot+plant")
DEFAULT_PERIOD_S = CYCLE_PERIOD_S     # the protocol's nominal cycle (docs/protocol.md, "The cycle")
# A real-time run on a loaded host answers a few cycles late; 8 cycles = 8 ms at 1 kHz.
LATE_CYCLES = 8

N = p.N_AXES
NAN = math.nan
# frame kinds the decoder looks at (small ints: the hot path compares them); the
# per-axis kinds come first and double as the index of their slots in a _Cycle
K_STATUS, K_SENSORS, K_MOTOR, K_SYNC, K_COMMAND, K_SERVICE = range(6)
_KIND_NAME = {K_SYNC: "SYNC", K_COMMAND: "COMMAND", K_STATUS: "STATUS", K_SENSORS: "SENSORS",
              K_MOTOR: "MOTOR_TORQUE"}
# frames expected per cycle, from the protocol's own cycle tables
_EXPECTED = {name: count for name, _l, _fd, count in p.ROBOT_BUS_CYCLE + p.PLANT_BUS_CYCLE}
_ROBOT_KINDS = (K_SYNC, K_COMMAND, K_STATUS)
_PLANT_KINDS = (K_SENSORS, K_MOTOR)
_ROLE_KINDS = {"robot": _ROBOT_KINDS, "plant": _PLANT_KINDS,
               "robot+plant": _ROBOT_KINDS + _PLANT_KINDS}


_JOINT_STATE_MAX = int(max(p.JointState))
_SENSOR_BITS = int(p.SensorStatus.BRAKE_ENGAGED | p.SensorStatus.TORQUE_HELD)
_MOTOR_BITS = int(p.MotorControl.BRAKE)


def _id_table() -> dict[int, tuple]:
    """COB-ID -> (kind, axis index 0..6, length, byte, forbidden bits, highest value) for
    every standard id of the protocol: what the codec checks besides the length is
    that one byte (SENSORS status, MOTOR_TORQUE control, STATUS state) has no
    forbidden bits and is at most the highest value (COMMAND: ``_command_ok``)."""
    table = {p.SYNC_ID: (K_SYNC, 0, p.SYNC_LENGTH, 0, 0, 255),
             p.COMMAND_ID: (K_COMMAND, 0, p.COMMAND_LENGTH, 0, 0, 255)}
    for a in range(N):
        table[p.STATUS_BASE + a + 1] = (K_STATUS, a, p.STATUS_LENGTH, 2, 0, _JOINT_STATE_MAX)
        table[p.SENSORS_BASE + a + 1] = (K_SENSORS, a, p.SENSORS_LENGTH, 2,
                                         0xFF & ~_SENSOR_BITS, 255)
        table[p.MOTOR_TORQUE_BASE + a + 1] = (K_MOTOR, a, p.MOTOR_TORQUE_LENGTH, 3,
                                              0xFF & ~_MOTOR_BITS, 255)
    for i in range(0x800):
        if i not in table:
            try:
                p.classify(i)
            except p.UnknownFrameError:
                continue
            table[i] = (K_SERVICE, 0, 0, 0, 0, 255)
    return table


_IDS = _id_table()
_SYNC = LAYOUTS["SYNC"].struct
_COMMAND = LAYOUTS["COMMAND"].struct
_STATUS = LAYOUTS["STATUS"].struct
_SENSORS = LAYOUTS["SENSORS"].struct
_MOTOR = LAYOUTS["MOTOR_TORQUE"].struct
_MODES = {m.value: m.name for m in p.CommandMode}
QPOS = p.POSITION_LSB_RAD
QTAU = p.PLANT_TORQUE_LSB_NM
BTAU = p.BUS_TORQUE_LSB_NM
QVEL = p.VELOCITY_LSB_RAD_PER_S
# the wire's invalid marker (a reading that is none) reads as NaN; inline in the hot path
_INVALID32 = p.INVALID_INT32
_INVALID16 = p.INVALID_INT16


class _Cycle:
    """One cycle of one channel: arrival counters and the frames' payloads by slot."""

    __slots__ = ("cycle", "c16", "start_ns", "next_start_ns", "frames", "payload_bytes",
                 "bus_time_s", "undecodable", "stale", "late", "sync", "command", "status",
                 "sensors", "motor", "slots")

    def __init__(self, cycle: int, start_ns: int):
        self.cycle = cycle
        self.c16 = cycle & 0xFFFF
        self.start_ns = start_ns
        self.next_start_ns = None
        self.frames = self.payload_bytes = self.undecodable = self.stale = self.late = 0
        self.bus_time_s = 0.0
        self.sync = False
        self.command = None
        self.status = [None] * N
        self.sensors = [None] * N
        self.motor = [None] * N
        self.slots = (self.status, self.sensors, self.motor)   # indexed by K_STATUS ..


class _Channel:
    __slots__ = ("name", "role", "kinds", "kinds_seen", "has_sync", "cur", "older", "pre_cycle")

    def __init__(self, name: str, role: str | None):
        self.name = name
        self.role = role
        self.kinds = _ROLE_KINDS.get(role) if role is not None else None
        self.kinds_seen = set()
        self.has_sync = False
        self.cur: _Cycle | None = None
        self.older: list[_Cycle] = []   # still open for late frames, oldest first
        self.pre_cycle = 0          # frames before the first cycle


class CycleDecoder:
    """Raw frames in, per-cycle decoded messages out (see the module docstring).

    ``roles``: capture channel name -> "robot", "plant" or "robot+plant" (what
    the channel carries, for the frames expected per cycle).  A channel not
    named there expects the cyclic frame kinds it has carried so far.
    ``period_s``: the nominal cycle period the bus load is taken against.
    ``timing``: bit rates for the bus time (``robot_bus.bustime``; default
    CAN FD 1 / 5 Mbit/s).  FD frames with BRS count at the data rate, FD
    frames without BRS and classic frames at the nominal rate.
    ``late_cycles``: how many cycles a cycle stays open for late frames after
    the next one began (its messages come that much later).
    """

    def __init__(self, roles: Mapping[str, str], *, period_s: float = DEFAULT_PERIOD_S,
                 timing: BusTiming = BusTiming(), late_cycles: int = LATE_CYCLES):
        for name, role in roles.items():
            if role not in ROLES:
                raise CaptureError(f"channel {name!r}: role {role!r} is not one of "
                                   f"{', '.join(ROLES)}")
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise CaptureError(f"period_s = {period_s!r}: must be a number of seconds > 0")
        if isinstance(late_cycles, bool) or not isinstance(late_cycles, int) or late_cycles < 0:
            raise CaptureError(f"late_cycles = {late_cycles!r}: must be a whole number >= 0")
        self.roles = dict(roles)
        self.late_cycles = late_cycles
        self.period_s = float(period_s)
        self.timing = timing
        self._channels: dict[str, _Channel] = {}
        self._first_cycle: int | None = None     # unwrap reference for a channel's first frame
        # bus time by data length: classic, FD without BRS, FD with BRS (None: no such
        # length).  FD frames are timed as FD even if ``timing`` is a classic bus.
        self._fd_timing = BusTiming(timing.nominal_bitrate_bps, timing.data_bitrate_bps)
        self._no_brs_timing = BusTiming(timing.nominal_bitrate_bps, timing.data_bitrate_bps,
                                        brs=False)
        self._time_classic = [self._frame_time(n, timing, False) for n in range(65)]
        self._time_fd = [self._frame_time(n, self._no_brs_timing, True) for n in range(65)]
        self._time_brs = [self._frame_time(n, self._fd_timing, True) for n in range(65)]
        self.frames = 0                  # every frame fed
        self.undecodable = 0             # of which undecodable (also before any cycle)
        self.cycles_emitted = 0

    @staticmethod
    def _frame_time(n: int, timing: BusTiming, fd: bool) -> float | None:
        try:
            return frame_time_s(n, timing, fd=fd)
        except BusBudgetError:
            return None

    def _bus_time(self, n: int, is_fd: bool, brs: bool, extended: bool) -> float:
        """The rare path: extended ids, and lengths no controller sends (rounded up)."""
        if is_fd:
            n = next((x for x in FD_LENGTHS if x >= n), 64)
            timing = self._fd_timing if brs else self._no_brs_timing
        else:
            n, timing = min(n, 8), self._fd_timing
        return frame_time_s(n, timing, fd=is_fd, extended=extended)

    def _channel(self, name: str) -> _Channel:
        ch = _Channel(name, self.roles.get(name))
        self._channels[name] = ch
        return ch

    # --- the hot path ---------------------------------------------------------------

    def feed(self, frame: CapturedFrame) -> list:
        """Take one frame; returns the messages of the cycles it completed
        ``[(topic, type_name, time_ns, msg_dict)]`` (an empty tuple when none)."""
        t_ns, chname, ident, data, is_fd, ext, brs, _esi, err, rtr, _rx, _dlc = frame
        self.frames += 1
        ch = self._channels.get(chname) or self._channel(chname)
        n = len(data)
        entry = None if ext or err or rtr else _IDS.get(ident)   # the protocol sends none of these
        if n <= 64 and not ext:
            bt = ((self._time_brs if brs else self._time_fd) if is_fd else self._time_classic)[n]
            if bt is None:
                bt = self._bus_time(n, is_fd, brs, ext)
        else:
            bt = self._bus_time(n, is_fd, brs, ext)
        if entry is None:
            return self._undecodable(ch, n, bt)
        kind, axis, length, byte, forbidden, highest = entry
        if kind == K_SERVICE:
            if not _service_ok(ident, data):
                return self._undecodable(ch, n, bt)
            self._count(ch, n, bt)
            return _EMPTY
        # a cyclic frame: what the codec checks (length, enumerations, undefined bits)
        if n != length:
            return self._undecodable(ch, n, bt)
        b = data[byte]
        if b & forbidden or b > highest or (kind == K_COMMAND and not _command_ok(data)):
            return self._undecodable(ch, n, bt)
        if ch.kinds is None:
            ch.kinds_seen.add(kind)
        cur = ch.cur
        out = _EMPTY
        late = False
        if kind == K_SYNC:
            k = _SYNC.unpack(data)[0]
            ch.has_sync = True
            if cur is not None and k == cur.cycle:
                target = cur
            else:
                target = next((c for c in reversed(ch.older) if c.cycle == k), None)
                if target is not None:
                    late = True
                else:
                    out = self._open(ch, k, t_ns)
                    cur = target = ch.cur
        else:
            c16 = data[0] | data[1] << 8
            if cur is not None and c16 == cur.c16:
                target = cur
            elif ch.older and (target := next((c for c in reversed(ch.older) if c.c16 == c16),
                                              None)) is not None:
                late = True
            else:
                ref = cur.cycle if cur is not None else (self._first_cycle
                                                         if self._first_cycle is not None else c16)
                k = p.unwrap_cycle16(c16, ref)
                ahead = k - cur.cycle if cur is not None else 1
                if ahead > 0 and (not ch.has_sync or ahead == 1):
                    out = self._open(ch, k, t_ns)
                    cur = target = ch.cur
                else:
                    target = None
        cur.frames += 1
        cur.payload_bytes += n
        cur.bus_time_s += bt
        if target is None:
            cur.stale += 1
        elif kind <= K_MOTOR:
            slots = target.slots[kind]
            if slots[axis] is None:
                slots[axis] = data
                target.late += late
            else:
                cur.stale += 1    # a repeated frame (e.g. a joint's brake frame after NMT STOP)
        elif kind == K_COMMAND:
            if target.command is None:
                target.command = data
                target.late += late
            else:
                cur.stale += 1
        elif target.sync:         # SYNC
            cur.stale += 1
        else:
            target.sync = True
            target.late += late
        return out

    @staticmethod
    def _count(ch: _Channel, n: int, bt: float):
        """A frame in the channel's open cycle (or before the first): its cycle, or None."""
        cyc = ch.cur
        if cyc is None:
            ch.pre_cycle += 1
        else:
            cyc.frames += 1
            cyc.payload_bytes += n
            cyc.bus_time_s += bt
        return cyc

    def _undecodable(self, ch: _Channel, n: int, bt: float) -> tuple:
        self.undecodable += 1
        cyc = self._count(ch, n, bt)
        if cyc is not None:
            cyc.undecodable += 1
        return _EMPTY

    def _open(self, ch: _Channel, k: int, t_ns: int) -> list:
        """Cycle k begins on ch: emit what is now too old to receive late frames."""
        out = []
        cur, older = ch.cur, ch.older
        if self._first_cycle is None:
            self._first_cycle = k
        if cur is not None:
            cur.next_start_ns = t_ns
            older.append(cur)
        if cur is not None and k < cur.cycle:   # counter went back (restart): flush all
            for c in older:
                out += self._emit(ch, c)
            older.clear()
        else:
            while older and older[0].cycle < k - self.late_cycles:
                out += self._emit(ch, older.pop(0))
        ch.cur = _Cycle(k, t_ns)
        return out

    def finish(self) -> list:
        """The messages of every cycle still open (the last few of each channel)."""
        out = []
        for ch in self._channels.values():
            for cyc in ch.older + ([ch.cur] if ch.cur is not None else []):
                out += self._emit(ch, cyc)
            ch.older, ch.cur = [], None
        return out

    # --- per cycle ------------------------------------------------------------------

    def _expected(self, ch: _Channel) -> tuple:
        return ch.kinds if ch.kinds is not None else tuple(sorted(ch.kinds_seen))

    def _emit(self, ch: _Channel, c: _Cycle) -> list:
        self.cycles_emitted += 1
        t = c.start_ns
        head = {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000},
                "frame_id": ""}
        out = []
        kinds = self._expected(ch)
        expected = missing = 0
        for kind in kinds:
            count = _EXPECTED[_KIND_NAME[kind]]
            expected += count
            if kind == K_SYNC:
                missing += 0 if c.sync else 1
            elif kind == K_COMMAND:
                missing += 0 if c.command is not None else 1
            else:
                missing += c.slots[kind].count(None)
        sensors, motor, status = c.sensors, c.motor, c.status
        any_sensors = sensors.count(None) < N
        any_motor = motor.count(None) < N
        if any_sensors or K_SENSORS in kinds:
            q1, q2, tau = [NAN] * N, [NAN] * N, [NAN] * N
            for a, d in enumerate(sensors):
                if d is not None:
                    _c, _s, _r, r1, r2, rt = _SENSORS.unpack(d)
                    q1[a] = NAN if r1 == _INVALID32 else r1 * QPOS
                    q2[a] = NAN if r2 == _INVALID32 else r2 * QPOS
                    tau[a] = NAN if rt == _INVALID32 else rt * QTAU
            out.append((JOINT_STATES_TOPIC, TOPIC_TYPES[JOINT_STATES_TOPIC], t,
                        {"header": head, "name": list(JOINT_NAMES), "position": q2,
                         "velocity": [], "effort": tau}))
        else:
            q1 = None
        if any_sensors or any_motor or K_MOTOR in kinds:
            tau_m = [NAN] * N
            for a, d in enumerate(motor):
                if d is not None:
                    rm = _MOTOR.unpack(d)[3]
                    tau_m[a] = NAN if rm == _INVALID32 else rm * QTAU
            out.append((MOTOR_STATES_TOPIC, TOPIC_TYPES[MOTOR_STATES_TOPIC], t,
                        {"header": head, "name": list(JOINT_NAMES),
                         "position": q1 if q1 is not None else [NAN] * N,
                         "velocity": [], "effort": tau_m}))
        if status.count(None) < N or K_STATUS in kinds:
            sq2, stau = [NAN] * N, [NAN] * N
            for a, d in enumerate(status):
                if d is not None:
                    _c, _st, _f, r2, rt, _rm = _STATUS.unpack(d)
                    sq2[a] = NAN if r2 == _INVALID32 else r2 * QPOS
                    stau[a] = NAN if rt == _INVALID16 else rt * BTAU
            out.append((JOINT_STATUS_TOPIC, TOPIC_TYPES[JOINT_STATUS_TOPIC], t,
                        {"header": head, "name": list(JOINT_NAMES), "position": sq2,
                         "velocity": [], "effort": stau}))
        if c.command is not None:
            v = _COMMAND.unpack(c.command)
            out.append((SET_POINTS_TOPIC, TOPIC_TYPES[SET_POINTS_TOPIC], t,
                        {"header": head, "cycle": c.cycle & 0xFFFFFFFF, "mode": _MODES[v[1]],
                         "enable_mask": v[2],
                         "q2d_rad": [NAN if r == _INVALID32 else r * QPOS
                                     for r in v[3:3 + 3 * N:3]],
                         "gravity_nm": [NAN if r == _INVALID16 else r * BTAU
                                        for r in v[4:4 + 3 * N:3]],
                         "q2d_dot_rad_per_s": [NAN if r == _INVALID16 else r * QVEL
                                               for r in v[5:5 + 3 * N:3]]}))
        measured = (NAN if c.next_start_ns is None
                    else (c.next_start_ns - c.start_ns) / 1e3)
        out.append((BUS_STATS_TOPIC, TOPIC_TYPES[BUS_STATS_TOPIC], t,
                    {"header": {"stamp": head["stamp"], "frame_id": ch.name},
                     "channel": ch.name, "cycle": c.cycle & 0xFFFFFFFF, "frames": c.frames,
                     "payload_bytes": c.payload_bytes, "bus_time_us": c.bus_time_s * 1e6,
                     "period_us": self.period_s * 1e6, "load": c.bus_time_s / self.period_s,
                     "measured_period_us": measured, "expected_frames": expected,
                     "missing_frames": missing, "undecodable_frames": c.undecodable,
                     "late_frames": c.late, "stale_frames": c.stale}))
        return out


_EMPTY: tuple = ()


def _command_ok(data: bytes) -> bool:
    """COMMAND's mode is a CommandMode, its enable mask has no bit beyond axis 7."""
    return data[2] in _MODES and data[3] < 1 << N


def _service_ok(ident: int, data: bytes) -> bool:
    """Service frames are rare: the codec itself decides."""
    try:
        p.decode(ident, data)
    except p.ProtocolError:
        return False
    return True
