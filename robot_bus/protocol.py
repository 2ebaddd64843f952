"""The robot-bus protocol: pure encode/decode of every frame (no I/O).

Layout (CANopen-like COB-IDs, node id n: joints 1..7, robot controller 0x10,
plant 0x20).  Cyclic frames are CAN FD with bit-rate switch; service frames
(NMT, EMCY, SDO, heartbeat) are classic 8-byte CANopen frames.  All fields are
little-endian (CANopen byte order).

=================  ===========  ====  =======  ====================================
frame              COB-ID       len   kind     sender -> receiver
=================  ===========  ====  =======  ====================================
NMT                0x000        2     classic  controller -> all
SYNC               0x080        4     FD+BRS   controller -> all (cycle k, uint32)
EMCY               0x080 + n    8     classic  node n -> all
STATUS             0x180 + n    12    FD+BRS   joint n -> controller
COMMAND            0x200        48    FD+BRS   controller -> joints (all 7 axes)
SENSORS            0x280 + n    16    FD+BRS   plant -> joint n   (plant bus)
MOTOR_TORQUE       0x300 + n    8     FD+BRS   joint n -> plant   (plant bus)
SDO response       0x580 + n    8     classic  node n -> controller
SDO request        0x600 + n    8     classic  controller -> node n
HEARTBEAT          0x700 + n    1     classic  node n -> all
=================  ===========  ====  =======  ====================================

Wire scales (fixed point; encoders round half to even and saturate, never wrap):

- position: int32, LSB 2**-24 rad (the kernel's Q7.24), range +-128 rad
- plant-bus torque: int32, LSB 2**-16 N m (the kernel's Q15.16), range +-32768 N m
- robot-bus torque: int16, LSB 0.01 N m, range +-327.67 N m
- cycle: uint32 in SYNC; the low 16 bits in every other cyclic frame, so a
  receiver detects stale, repeated and reordered frames (``cycle_delta``).

Every decoder checks the length and the enumerations and raises
``FrameLengthError`` / ``FrameValueError`` (both ``ProtocolError``) naming the
frame, what was wrong and what is expected.  docs/protocol.md has every byte.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Sequence

PROTOCOL_VERSION = "1.0"
N_AXES = 7

# --- node ids and COB-IDs -----------------------------------------------------------
CONTROLLER_NODE_ID = 0x10
PLANT_NODE_ID = 0x20
JOINT_NODE_IDS = tuple(range(1, N_AXES + 1))

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
STATUS_BASE = 0x180
COMMAND_ID = 0x200
SENSORS_BASE = 0x280
MOTOR_TORQUE_BASE = 0x300
SDO_RESPONSE_BASE = 0x580
SDO_REQUEST_BASE = 0x600
HEARTBEAT_BASE = 0x700

# --- wire scales --------------------------------------------------------------------
POSITION_LSB_RAD = 2.0 ** -24
PLANT_TORQUE_LSB_NM = 2.0 ** -16
BUS_TORQUE_LSB_NM = 0.01
INT16 = (-2 ** 15, 2 ** 15 - 1)
INT32 = (-2 ** 31, 2 ** 31 - 1)
POSITION_RANGE_RAD = (INT32[0] * POSITION_LSB_RAD, INT32[1] * POSITION_LSB_RAD)
PLANT_TORQUE_RANGE_NM = (INT32[0] * PLANT_TORQUE_LSB_NM, INT32[1] * PLANT_TORQUE_LSB_NM)
BUS_TORQUE_RANGE_NM = (INT16[0] * BUS_TORQUE_LSB_NM, INT16[1] * BUS_TORQUE_LSB_NM)
CYCLE16_MODULO = 1 << 16


class RobotBusError(Exception):
    """Root exception of robot_bus."""


class ProtocolError(RobotBusError):
    """A frame that does not follow the protocol."""


class FrameLengthError(ProtocolError):
    pass


class FrameValueError(ProtocolError):
    pass


class UnknownFrameError(ProtocolError):
    pass


class JointState(IntEnum):
    """State byte of STATUS and EMCY (what the joint DSP is doing)."""

    BOOT = 0
    PRE_OPERATIONAL = 1   # configured or waiting for gains; brake engaged
    OPERATIONAL = 2       # tracking COMMAND's set-point with the law (eq. 6)
    HOLD = 3              # safe state: law running, set-point frozen at the last valid one
    BRAKED = 4            # safe state: no torque, brake requested from the plant
    STOPPED = 5           # NMT stop: brake, no cyclic frames


class CommandMode(IntEnum):
    TRACK = 1   # follow q2d
    HOLD = 2    # hold the last tracked set-point (safe state requested by the master)


class MotorControl(IntFlag):
    """Control byte of MOTOR_TORQUE."""

    BRAKE = 0x01   # engage the axis brake; the plant ignores tau_m


class SensorStatus(IntFlag):
    """Status byte of SENSORS."""

    BRAKE_ENGAGED = 0x01
    TORQUE_HELD = 0x02    # the last cycle integrated with a held (late/missing) motor torque


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81


class NmtState(IntEnum):
    """Heartbeat states (CiA 301)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class EmcyCode(IntEnum):
    """EMCY error codes (CiA 301 classes; the low byte is this protocol's)."""

    NO_ERROR = 0x0000
    INVALID_SENSOR_INPUT = 0x5010      # kernel reported non-finite / invalid input
    SOFTWARE_INTERNAL = 0x6100
    PARAMETER_REFUSED = 0x6320         # gains/limits refused (detail: which condition)
    COMMUNICATION_TIMEOUT = 0x8130     # a node fell silent (detail: node id)
    FRAME_LENGTH = 0x8210              # cyclic frame with the wrong length (detail: COB-ID)
    FRAME_RANGE = 0x8250               # value out of range (detail: axis)
    FRAME_STALE = 0x8260               # stale / reordered cycle counter (detail: COB-ID)
    FRAME_CONFLICT = 0x8270            # two different frames for one cycle: a second sender (detail: COB-ID)
    SETPOINT_OUT_OF_RANGE = 0x8611     # set-point outside the joint's position limits
    SETPOINT_JUMP = 0x8612             # set-point step beyond the axis's velocity limit (detail: axis)
    TORQUE_SATURATED = 0x8311          # motor torque beyond the drive's peak, saturated (detail: axis)


class SdoAbort(IntEnum):
    """SDO abort codes (CiA 301)."""

    COMMAND_INVALID = 0x05040001
    READ_ONLY = 0x06010002
    WRITE_ONLY = 0x06010001
    NO_OBJECT = 0x06020000
    LENGTH_MISMATCH = 0x06070010
    NO_SUBINDEX = 0x06090011
    VALUE_RANGE = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    MAX_LESS_THAN_MIN = 0x06090036
    DEVICE_STATE = 0x08000022
    NO_DATA = 0x08000024
    GENERAL = 0x08000000


# --- helpers ------------------------------------------------------------------------

def saturating_round(value: float, lsb: float, limits: tuple[int, int]) -> tuple[int, bool]:
    """round(value / lsb) half to even, saturated to ``limits``; (raw, saturated).

    NaN saturates to 0 and counts as saturated (it has no wire value).
    """
    if value != value:  # NaN
        return 0, True
    scaled = value / lsb
    lo, hi = limits
    if scaled >= hi:
        return hi, scaled > hi + 0.5
    if scaled <= lo:
        return lo, scaled < lo - 0.5
    raw = round(scaled)
    if raw > hi:
        return hi, True
    if raw < lo:
        return lo, True
    return raw, False


def position_to_wire(q_rad: float) -> int:
    return saturating_round(q_rad, POSITION_LSB_RAD, INT32)[0]


def plant_torque_to_wire(tau_nm: float) -> int:
    return saturating_round(tau_nm, PLANT_TORQUE_LSB_NM, INT32)[0]


def bus_torque_to_wire(tau_nm: float) -> int:
    return saturating_round(tau_nm, BUS_TORQUE_LSB_NM, INT16)[0]


def cycle16(cycle: int) -> int:
    return cycle & 0xFFFF


def cycle_delta(received16: int, expected: int) -> int:
    """Signed distance of a 16-bit cycle counter from the full ``expected`` cycle.

    0: the expected cycle; < 0: stale (older); > 0: from the future (reordered or
    the receiver fell behind).  Valid while |delta| < 32768 cycles.
    """
    d = (received16 - expected) & 0xFFFF
    return d - CYCLE16_MODULO if d >= CYCLE16_MODULO // 2 else d


def unwrap_cycle16(received16: int, reference: int) -> int:
    """The full cycle number nearest ``reference`` whose low 16 bits are ``received16``."""
    return reference + cycle_delta(received16, reference)


def _check_length(name: str, data: bytes | bytearray | memoryview, expected: int) -> None:
    if len(data) != expected:
        raise FrameLengthError(f"{name}: {len(data)} data bytes, expected {expected}")


def _enum(enum_cls, name: str, field: str, raw: int):
    try:
        return enum_cls(raw)
    except ValueError:
        allowed = ", ".join(f"{e.value} ({e.name})" for e in enum_cls)
        raise FrameValueError(f"{name}: {field} = {raw} is not one of {allowed}") from None


def _check_axis_node(name: str, node_id: int) -> None:
    if node_id not in JOINT_NODE_IDS:
        raise FrameValueError(f"{name}: node id {node_id} is not a joint (1..{N_AXES})")


# --- SYNC ---------------------------------------------------------------------------
_SYNC = struct.Struct("<I")
SYNC_LENGTH = _SYNC.size


def encode_sync(cycle: int) -> bytes:
    if not 0 <= cycle <= 0xFFFFFFFF:
        raise FrameValueError(f"SYNC: cycle {cycle} is outside 0..4294967295")
    return _SYNC.pack(cycle)


def decode_sync(data) -> int:
    _check_length("SYNC", data, SYNC_LENGTH)
    return _SYNC.unpack(data)[0]


# --- COMMAND ------------------------------------------------------------------------
# cycle u16, mode u8, enable mask u8, 7 x (q2d int32, g int16), reserved u16
_COMMAND = struct.Struct("<HBB" + "ih" * N_AXES + "H")
COMMAND_LENGTH = _COMMAND.size
assert COMMAND_LENGTH == 48


@dataclass(frozen=True)
class Command:
    """Set-points of all axes for one cycle (what the joints see, after the wire)."""

    cycle16: int
    mode: CommandMode
    enable_mask: int                 # bit a-1: axis a enabled (released brake, law active)
    q2d_rad: tuple[float, ...]       # desired link positions
    gravity_nm: tuple[float, ...]    # g(q2d), the feed-forward of eq. (6)
    q2d_raw: tuple[int, ...]
    gravity_raw: tuple[int, ...]

    def enabled(self, axis: int) -> bool:
        """axis: 1-based."""
        return bool(self.enable_mask >> (axis - 1) & 1)


def encode_command(cycle: int, mode: CommandMode, enable_mask: int,
                   q2d_rad: Sequence[float], gravity_nm: Sequence[float]) -> tuple[bytes, bool]:
    """(payload, saturated): ``saturated`` if any value hit its wire range."""
    if len(q2d_rad) != N_AXES or len(gravity_nm) != N_AXES:
        raise FrameValueError(f"COMMAND: need {N_AXES} set-points and {N_AXES} gravity "
                              f"torques, got {len(q2d_rad)} and {len(gravity_nm)}")
    if not 0 <= enable_mask < 1 << N_AXES:
        raise FrameValueError(f"COMMAND: enable mask 0x{enable_mask:x} has bits beyond "
                              f"axis {N_AXES}")
    fields: list[int] = []
    saturated = False
    for q, g in zip(q2d_rad, gravity_nm):
        qr, s1 = saturating_round(float(q), POSITION_LSB_RAD, INT32)
        gr, s2 = saturating_round(float(g), BUS_TORQUE_LSB_NM, INT16)
        fields += (qr, gr)
        saturated |= s1 or s2
    return _COMMAND.pack(cycle16(cycle), int(mode), enable_mask, *fields, 0), saturated


def decode_command(data) -> Command:
    _check_length("COMMAND", data, COMMAND_LENGTH)
    values = _COMMAND.unpack(data)
    cyc, mode_raw, mask = values[0], values[1], values[2]
    mode = _enum(CommandMode, "COMMAND", "mode", mode_raw)
    if mask >= 1 << N_AXES:
        raise FrameValueError(f"COMMAND: enable mask 0x{mask:02x} has bits beyond axis {N_AXES}")
    q_raw = values[3:3 + 2 * N_AXES:2]
    g_raw = values[4:4 + 2 * N_AXES:2]
    return Command(cyc, mode, mask,
                   tuple(r * POSITION_LSB_RAD for r in q_raw),
                   tuple(r * BUS_TORQUE_LSB_NM for r in g_raw), q_raw, g_raw)


# --- STATUS -------------------------------------------------------------------------
# cycle u16, state u8, kernel flags u8, q2 int32, tau int16, tau_m int16
_STATUS = struct.Struct("<HBBihh")
STATUS_LENGTH = _STATUS.size
assert STATUS_LENGTH == 12


@dataclass(frozen=True)
class Status:
    cycle16: int
    state: JointState
    flags: int            # joint_law.h JL_FLAG_* of this cycle
    q2_rad: float         # measured link position the law used
    tau_nm: float         # measured joint torque
    tau_m_nm: float       # motor torque command


def encode_status(cycle: int, state: JointState, flags: int, q2_rad: float, tau_nm: float,
                  tau_m_nm: float) -> bytes:
    return _STATUS.pack(cycle16(cycle), int(state), flags & 0xFF, position_to_wire(q2_rad),
                        bus_torque_to_wire(tau_nm), bus_torque_to_wire(tau_m_nm))


def decode_status(data) -> Status:
    _check_length("STATUS", data, STATUS_LENGTH)
    cyc, state, flags, q2, tau, tau_m = _STATUS.unpack(data)
    return Status(cyc, _enum(JointState, "STATUS", "state", state), flags,
                  q2 * POSITION_LSB_RAD, tau * BUS_TORQUE_LSB_NM, tau_m * BUS_TORQUE_LSB_NM)


# --- SENSORS (plant bus) ------------------------------------------------------------
# cycle u16, status u8, reserved u8, q1 int32, q2 int32, tau int32 (Q15.16)
_SENSORS = struct.Struct("<HBBiii")
SENSORS_LENGTH = _SENSORS.size
assert SENSORS_LENGTH == 16


@dataclass(frozen=True)
class SensorsFrame:
    cycle16: int
    status: SensorStatus
    q1_raw: int
    q2_raw: int
    tau_raw: int

    @property
    def q1_rad(self) -> float:
        return self.q1_raw * POSITION_LSB_RAD

    @property
    def q2_rad(self) -> float:
        return self.q2_raw * POSITION_LSB_RAD

    @property
    def tau_nm(self) -> float:
        return self.tau_raw * PLANT_TORQUE_LSB_NM


def encode_sensors(cycle: int, status: int, q1_rad: float, q2_rad: float, tau_nm: float) -> bytes:
    return _SENSORS.pack(cycle16(cycle), int(status) & 0xFF, 0, position_to_wire(q1_rad),
                         position_to_wire(q2_rad), plant_torque_to_wire(tau_nm))


def decode_sensors(data) -> SensorsFrame:
    _check_length("SENSORS", data, SENSORS_LENGTH)
    cyc, status, _reserved, q1, q2, tau = _SENSORS.unpack(data)
    if status & ~int(SensorStatus.BRAKE_ENGAGED | SensorStatus.TORQUE_HELD):
        raise FrameValueError(f"SENSORS: status 0x{status:02x} has undefined bits "
                              f"(defined: 0x01 brake engaged, 0x02 torque held)")
    return SensorsFrame(cyc, SensorStatus(status), q1, q2, tau)


# --- MOTOR_TORQUE (plant bus) -------------------------------------------------------
# cycle u16, kernel flags u8, control u8, tau_m int32 (Q15.16)
_MOTOR = struct.Struct("<HBBi")
MOTOR_TORQUE_LENGTH = _MOTOR.size
assert MOTOR_TORQUE_LENGTH == 8


@dataclass(frozen=True)
class MotorTorque:
    cycle16: int
    flags: int
    control: MotorControl
    tau_m_raw: int

    @property
    def tau_m_nm(self) -> float:
        return self.tau_m_raw * PLANT_TORQUE_LSB_NM

    @property
    def brake(self) -> bool:
        return bool(self.control & MotorControl.BRAKE)


def encode_motor_torque(cycle: int, flags: int, control: int, tau_m_nm: float) -> bytes:
    return _MOTOR.pack(cycle16(cycle), flags & 0xFF, int(control) & 0xFF,
                       plant_torque_to_wire(tau_m_nm))


def decode_motor_torque(data) -> MotorTorque:
    _check_length("MOTOR_TORQUE", data, MOTOR_TORQUE_LENGTH)
    cyc, flags, control, tau = _MOTOR.unpack(data)
    if control & ~int(MotorControl.BRAKE):
        raise FrameValueError(f"MOTOR_TORQUE: control 0x{control:02x} has undefined bits "
                              f"(defined: 0x01 brake)")
    return MotorTorque(cyc, flags, MotorControl(control), tau)


# --- NMT, heartbeat, EMCY -----------------------------------------------------------
_NMT = struct.Struct("<BB")
NMT_LENGTH = _NMT.size


def encode_nmt(command: NmtCommand, node_id: int = 0) -> bytes:
    """node_id 0: every node."""
    return _NMT.pack(int(command), node_id)


def decode_nmt(data) -> tuple[NmtCommand, int]:
    _check_length("NMT", data, NMT_LENGTH)
    cmd, node = _NMT.unpack(data)
    return _enum(NmtCommand, "NMT", "command", cmd), node


def encode_heartbeat(state: NmtState) -> bytes:
    return bytes((int(state),))


def decode_heartbeat(data) -> NmtState:
    _check_length("HEARTBEAT", data, 1)
    return _enum(NmtState, "HEARTBEAT", "state", data[0])


# error code u16, error register u8, node state u8, cycle u16, detail u16
_EMCY = struct.Struct("<HBBHH")
EMCY_LENGTH = _EMCY.size


@dataclass(frozen=True)
class Emergency:
    code: EmcyCode
    error_register: int
    node_state: int
    cycle16: int
    detail: int


def encode_emcy(code: EmcyCode, node_state: int, cycle: int, detail: int = 0) -> bytes:
    # error register (CiA 301 object 0x1001): bit0 generic, bit4 communication
    register = 0 if code == EmcyCode.NO_ERROR else 0x01 | (0x10 if code >> 12 == 8 else 0)
    return _EMCY.pack(int(code), register, int(node_state), cycle16(cycle), detail & 0xFFFF)


def decode_emcy(data) -> Emergency:
    _check_length("EMCY", data, EMCY_LENGTH)
    code, register, state, cyc, detail = _EMCY.unpack(data)
    return Emergency(_enum(EmcyCode, "EMCY", "error code", code), register, state, cyc, detail)


# --- SDO (expedited, CiA 301) -------------------------------------------------------
SDO_LENGTH = 8
_SDO = struct.Struct("<BHB4s")
SDO_UPLOAD_REQUEST = 0x40
SDO_DOWNLOAD_RESPONSE = 0x60
SDO_ABORT = 0x80
# download request / upload response command specifiers by data size
_SDO_DOWNLOAD = {4: 0x23, 2: 0x2B, 1: 0x2F}
_SDO_UPLOAD = {4: 0x43, 2: 0x4B, 1: 0x4F}
_SIZE_OF = {**{cmd: size for size, cmd in _SDO_DOWNLOAD.items()},
            **{cmd: size for size, cmd in _SDO_UPLOAD.items()}}


@dataclass(frozen=True)
class SdoObject:
    """One entry of a node's object dictionary."""

    index: int
    subindex: int
    name: str
    kind: str          # struct code: 'f' float32, 'B' u8, 'H' u16, 'I' u32, 'i' i32
    unit: str
    access: str        # 'rw', 'ro', 'wo'
    description: str

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.kind)


# The joint DSP's object dictionary.  Gains are staged by writes to 0x2000 and
# become active only on a write of 1 to 0x2001 (commit), after validation, so a
# half-written gain set is never run.
JOINT_OBJECTS: tuple[SdoObject, ...] = (
    SdoObject(0x1017, 0, "heartbeat_period_ms", "H", "ms", "rw", "heartbeat producer time"),
    SdoObject(0x2000, 1, "kp_nm_per_rad", "f", "N m/rad", "rw", "staged K_P of eq. (6)"),
    SdoObject(0x2000, 2, "kd_nms_per_rad", "f", "N m s/rad", "rw", "staged K_D"),
    SdoObject(0x2000, 3, "kt_nm_per_rad", "f", "N m/rad", "rw", "staged K_T"),
    SdoObject(0x2000, 4, "ks_nms_per_rad", "f", "N m s/rad", "rw", "staged K_S"),
    SdoObject(0x2001, 0, "commit_gains", "B", "-", "wo",
              "write 1: validate the staged gains (stability conditions) and apply them"),
    SdoObject(0x2010, 0, "control_mode", "B", "-", "rw",
              "1: state feedback (eq. 6), 2: PD (K_T = K_S = 0, for comparison)"),
    SdoObject(0x2020, 1, "motor_torque_limit_nm", "f", "N m", "rw",
              "|tau_m| limit, 0 < value <= the drive's rating"),
    SdoObject(0x2020, 2, "position_min_rad", "f", "rad", "rw", "lowest accepted q2d"),
    SdoObject(0x2020, 3, "position_max_rad", "f", "rad", "rw", "highest accepted q2d"),
    SdoObject(0x2100, 1, "cycles_run", "I", "-", "ro", "law evaluations"),
    SdoObject(0x2100, 2, "late_frames", "I", "-", "ro", "COMMAND/SENSORS that came after the deadline"),
    SdoObject(0x2100, 3, "missed_cycles", "I", "-", "ro", "cycles without the law running"),
    SdoObject(0x2100, 4, "rejected_frames", "I", "-", "ro", "malformed, stale or out-of-range frames"),
    SdoObject(0x2100, 5, "success_rate_percent", "B", "%", "ro", "on-time cycles of the last 100"),
)
JOINT_OBJECT_BY_KEY = {(o.index, o.subindex): o for o in JOINT_OBJECTS}
JOINT_OBJECT_BY_NAME = {o.name: o for o in JOINT_OBJECTS}
CONTROL_MODE_STATE_FEEDBACK = 1
CONTROL_MODE_PD = 2


@dataclass(frozen=True)
class SdoFrame:
    """A decoded SDO request or response."""

    command: int
    index: int
    subindex: int
    data: bytes        # 4 bytes as on the wire
    size: int | None   # data bytes in use (1, 2, 4) for downloads/uploads, None otherwise

    @property
    def is_abort(self) -> bool:
        return self.command == SDO_ABORT

    @property
    def abort_code(self) -> int:
        return struct.unpack("<I", self.data)[0]


def _pack_value(obj: SdoObject, value) -> bytes:
    if obj.kind == "f":
        f = float(value)
        if not math.isfinite(f):
            raise FrameValueError(f"SDO {obj.name}: {value!r} is not a finite number")
        raw = struct.pack("<f", f)
    else:
        try:
            raw = struct.pack("<" + obj.kind, int(value))
        except struct.error:
            raise FrameValueError(f"SDO {obj.name}: {value!r} does not fit {obj.kind}") from None
    return raw.ljust(4, b"\0")


def unpack_value(obj: SdoObject, data: bytes):
    return struct.unpack("<" + obj.kind, data[:obj.size])[0]


def float32(value: float) -> float:
    """``value`` as the float32 the parameter service carries."""
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


def encode_sdo_download(obj: SdoObject, value) -> bytes:
    return _SDO.pack(_SDO_DOWNLOAD[obj.size], obj.index, obj.subindex, _pack_value(obj, value))


def encode_sdo_upload_request(obj: SdoObject) -> bytes:
    return _SDO.pack(SDO_UPLOAD_REQUEST, obj.index, obj.subindex, b"\0" * 4)


def encode_sdo_upload_response(obj: SdoObject, value) -> bytes:
    return _SDO.pack(_SDO_UPLOAD[obj.size], obj.index, obj.subindex, _pack_value(obj, value))


def encode_sdo_download_response(index: int, subindex: int) -> bytes:
    return _SDO.pack(SDO_DOWNLOAD_RESPONSE, index, subindex, b"\0" * 4)


def encode_sdo_abort(index: int, subindex: int, code: int) -> bytes:
    return _SDO.pack(SDO_ABORT, index, subindex, struct.pack("<I", int(code)))


def decode_sdo(data) -> SdoFrame:
    _check_length("SDO", data, SDO_LENGTH)
    cmd, index, sub, payload = _SDO.unpack(bytes(data))
    if cmd not in _SIZE_OF and cmd not in (SDO_UPLOAD_REQUEST, SDO_DOWNLOAD_RESPONSE, SDO_ABORT):
        raise FrameValueError(f"SDO: command specifier 0x{cmd:02x} is not an expedited "
                              f"transfer (0x23/0x2b/0x2f, 0x40, 0x43/0x4b/0x4f, 0x60, 0x80)")
    return SdoFrame(cmd, index, sub, payload, _SIZE_OF.get(cmd))


def abort_name(code: int) -> str:
    try:
        return SdoAbort(code).name.lower().replace("_", " ")
    except ValueError:
        return f"abort 0x{code:08x}"


# --- frame kinds by COB-ID ----------------------------------------------------------

@dataclass(frozen=True)
class FrameKind:
    name: str
    length: int
    fd: bool
    node_id: int | None   # None for broadcast frames (SYNC, COMMAND, NMT)


def classify(arbitration_id: int) -> FrameKind:
    """What frame this COB-ID carries; ``UnknownFrameError`` if none."""
    i = arbitration_id
    if not 0 <= i <= 0x7FF:   # the masks below would otherwise alias e.g. 0x981 to STATUS 1
        raise UnknownFrameError(f"COB-ID {i:#x} is not an 11-bit identifier, so not a frame "
                                f"of this protocol (docs/protocol.md lists them)")
    if i == NMT_ID:
        return FrameKind("NMT", NMT_LENGTH, False, None)
    if i == SYNC_ID:
        return FrameKind("SYNC", SYNC_LENGTH, True, None)
    if i == COMMAND_ID:
        return FrameKind("COMMAND", COMMAND_LENGTH, True, None)
    base, node = i & 0x780, i & 0x7F
    if node in JOINT_NODE_IDS:
        if base == STATUS_BASE:
            return FrameKind("STATUS", STATUS_LENGTH, True, node)
        if base == SENSORS_BASE:
            return FrameKind("SENSORS", SENSORS_LENGTH, True, node)
        if base == MOTOR_TORQUE_BASE:
            return FrameKind("MOTOR_TORQUE", MOTOR_TORQUE_LENGTH, True, node)
    if node in JOINT_NODE_IDS or node in (CONTROLLER_NODE_ID, PLANT_NODE_ID):
        if base == EMCY_BASE:
            return FrameKind("EMCY", EMCY_LENGTH, False, node)
        if base == HEARTBEAT_BASE:
            return FrameKind("HEARTBEAT", 1, False, node)
        if base == SDO_RESPONSE_BASE:
            return FrameKind("SDO_RESPONSE", SDO_LENGTH, False, node)
        if base == SDO_REQUEST_BASE:
            return FrameKind("SDO_REQUEST", SDO_LENGTH, False, node)
    raise UnknownFrameError(f"COB-ID 0x{i:03x} is not a frame of this protocol "
                            f"(docs/protocol.md lists them)")


def decode(arbitration_id: int, data):
    """Decode any frame: (FrameKind, decoded value)."""
    kind = classify(arbitration_id)
    decoder = _DECODERS[kind.name]
    return kind, decoder(data)


_DECODERS = {
    "NMT": decode_nmt, "SYNC": decode_sync, "COMMAND": decode_command, "STATUS": decode_status,
    "SENSORS": decode_sensors, "MOTOR_TORQUE": decode_motor_torque, "EMCY": decode_emcy,
    "HEARTBEAT": decode_heartbeat, "SDO_RESPONSE": decode_sdo, "SDO_REQUEST": decode_sdo,
}

# Frames of one cycle on the robot bus (for the bus-time model): (name, length, fd, count)
ROBOT_BUS_CYCLE = (("SYNC", SYNC_LENGTH, True, 1), ("COMMAND", COMMAND_LENGTH, True, 1),
                   ("STATUS", STATUS_LENGTH, True, N_AXES))
PLANT_BUS_CYCLE = (("SENSORS", SENSORS_LENGTH, True, N_AXES),
                   ("MOTOR_TORQUE", MOTOR_TORQUE_LENGTH, True, N_AXES))
