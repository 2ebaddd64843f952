"""The frame table: every fact of the robot bus's frames, stated once.

COB-IDs, node ids, wire scales, enumerations and the field layout of every
frame (name, struct code, scale, unit, enumeration or bits, what encoders and
decoders do with it), which bus a frame travels on, who sends it and who
receives it.  Everything else derives from here: the codec's structs
(``robot_bus.protocol``), the DBC and the tables of docs/protocol.md
(``tools/make_dbc.py``), the capture decoders and the runners' bus rules.
No I/O, no codec: ``robot_bus.protocol`` encodes and decodes.

=================  ===========  ====  =======  ====================================
frame              COB-ID       len   kind     sender -> receiver
=================  ===========  ====  =======  ====================================
NMT                0x000        2     classic  controller -> all
SYNC               0x080        4     FD+BRS   controller -> all (cycle k, uint32)
EMCY               0x080 + n    8     classic  node n -> all
STATUS             0x180 + n    12    FD+BRS   joint n -> controller
COMMAND            0x200        64    FD+BRS   controller -> joints (all 7 axes)
SENSORS            0x280 + n    16    FD+BRS   plant -> joint n   (plant bus)
MOTOR_TORQUE       0x300 + n    8     FD+BRS   joint n -> plant   (plant bus)
SDO response       0x580 + n    8     classic  node n -> controller
SDO request        0x600 + n    8     classic  controller -> node n
HEARTBEAT          0x700 + n    1     classic  node n -> all
=================  ===========  ====  =======  ====================================

(A test checks this table against ``LAYOUTS``.)
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag

PROTOCOL_VERSION = "2.0"    # 2.0: COMMAND carries the velocity feed-forward (64 bytes)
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

# EMCY slots: node n sends an EMCY only in cycles k with k % EMCY_SLOTS == emcy_slot(n),
# at most one per cycle, so a frame that makes every node complain at once (a malformed
# broadcast) never crowds the cycle's own frames off a 1 ms bus (one classic EMCY is
# 135 us; the cycle leaves 362 us free)
EMCY_SLOTS = 9


def emcy_slot(node_id: int) -> int:
    """The cycle slot of ``node_id``'s EMCYs: controller 0, joints 1..7, plant 8."""
    if node_id == CONTROLLER_NODE_ID:
        return 0
    if node_id == PLANT_NODE_ID:
        return EMCY_SLOTS - 1
    return node_id % EMCY_SLOTS

# --- wire scales --------------------------------------------------------------------
POSITION_LSB_RAD = 2.0 ** -24
PLANT_TORQUE_LSB_NM = 2.0 ** -16
BUS_TORQUE_LSB_NM = 0.01
VELOCITY_LSB_RAD_PER_S = 2.0 ** -13   # COMMAND's velocity feed-forward: +-4 rad/s
INT16 = (-2 ** 15, 2 ** 15 - 1)      # the wire types' ranges
INT32 = (-2 ** 31, 2 ** 31 - 1)
# The minimum of a signed field is no value: in a measurement it marks an invalid
# reading (the kernel's JLQ_INVALID); commands never carry it.
INVALID_INT16 = INT16[0]
INVALID_INT32 = INT32[0]
VALID_INT16 = (-INT16[1], INT16[1])  # raw values: symmetric, saturation goes to +-MAX
VALID_INT32 = (-INT32[1], INT32[1])
POSITION_RANGE_RAD = (VALID_INT32[0] * POSITION_LSB_RAD, VALID_INT32[1] * POSITION_LSB_RAD)
PLANT_TORQUE_RANGE_NM = (VALID_INT32[0] * PLANT_TORQUE_LSB_NM, VALID_INT32[1] * PLANT_TORQUE_LSB_NM)
BUS_TORQUE_RANGE_NM = (VALID_INT16[0] * BUS_TORQUE_LSB_NM, VALID_INT16[1] * BUS_TORQUE_LSB_NM)
VELOCITY_RANGE_RAD_PER_S = (VALID_INT16[0] * VELOCITY_LSB_RAD_PER_S,
                            VALID_INT16[1] * VELOCITY_LSB_RAD_PER_S)
CYCLE_PERIOD_S = 1e-3                 # the nominal cycle: one SYNC, one law step per joint
CYCLE_MAX = 0xFFFFFFFF               # SYNC's uint32; every frame's cycle k is one
CYCLE16_MODULO = 1 << 16
NODE_ID_MAX = 127                    # CiA 301 node ids 1..127; 0 in NMT: every node
FLOAT32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]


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


# --- SDO (expedited, CiA 301) ---------------------------------------------------------
SDO_UPLOAD_REQUEST = 0x40
SDO_DOWNLOAD_RESPONSE = 0x60
SDO_ABORT = 0x80
# download request / upload response command specifiers by data size
SDO_DOWNLOAD = {4: 0x23, 2: 0x2B, 1: 0x2F}
SDO_UPLOAD = {4: 0x43, 2: 0x4B, 1: 0x4F}
SERVICE_NODE_IDS = JOINT_NODE_IDS + (CONTROLLER_NODE_ID, PLANT_NODE_ID)

# --- node names (the emulator's processes, logs, reports and flags) -------------------
CONTROLLER_NAME = "robot-controller"
PLANT_NAME = "plant"
NODE_NAME_BY_ID = {CONTROLLER_NODE_ID: CONTROLLER_NAME, PLANT_NODE_ID: PLANT_NAME,
                   **{a: f"joint-{a}" for a in JOINT_NODE_IDS}}
NODE_NAMES = tuple(NODE_NAME_BY_ID.values())        # controller, plant, joint-1..7


def node_name(node_id: int) -> str:
    """The emulator's name of a node id ('joint-3'; an id of no node: 'node 0x05')."""
    name = NODE_NAME_BY_ID.get(node_id)
    return name if name is not None else f"node 0x{node_id:02x}"

# --- the joint law's output flags (c_kernels/joint_law.h JL_FLAG_*; a test checks them) ---
KERNEL_FLAGS = (
    (1, "JL_FLAG_SATURATED", "tau_m clamped to +-tau_max"),
    (2, "JL_FLAG_INVALID_INPUT", "an input was non-finite / JLQ_INVALID"),
    (4, "JL_FLAG_NOT_PRIMED", "filter primed this cycle: derivatives 0"),
    (8, "JL_FLAG_INTERNAL_SAT", "jlq only: an intermediate saturated"),
    (16, "JL_FLAG_INPUT_CLIPPED", "set by the host, not the kernel: quantizing an input to its "
                                  "Q format saturated it"),
)
KERNEL_FLAGS_TEXT = ", ".join(f"{v} {name}" for v, name, _ in KERNEL_FLAGS)


# --- field layouts -------------------------------------------------------------------

@dataclass(frozen=True)
class Bit:
    bit: int
    name: str
    doc: str


def _flags(flag_type, docs: dict[str, str]) -> dict:
    """A bit field's Field arguments from its IntFlag: the type, and one one-bit signal
    per member (each documented in ``docs``)."""
    if set(docs) != {m.name for m in flag_type}:
        raise ValueError(f"{flag_type.__name__}: document every member, no other")
    return {"flag_type": flag_type,
            "bits": tuple(Bit(m.value.bit_length() - 1, m.name.lower(), docs[m.name])
                          for m in flag_type)}


@dataclass(frozen=True)
class Field:
    """One little-endian field; a DBC signal unless ``reserved``."""

    name: str
    code: str                        # struct code: B H I b h i, or 4s for the SDO data
    doc: str
    scale: float = 1
    unit: str = ""
    choices: type | None = None      # IntEnum of the accepted values (VAL_ table)
    bits: tuple[Bit, ...] = ()       # one-bit signals instead of one signal of the field
    reserved: bool = False           # sent as 0, ignored on receive: no DBC signal
    notes: str = ""                  # the document's "range / saturation" remark
    multiplexer: bool = False
    role: str = ""                   # "command" or "measurement": a signed value field
    flag_type: type | None = None    # the IntFlag whose members ``bits`` are

    @property
    def invalid_raw(self) -> int | None:
        """The raw value that marks an invalid reading (measurements only)."""
        return -(1 << 8 * self.size - 1) if self.role == "measurement" else None

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.code)

    @property
    def signed(self) -> bool:
        return self.code.islower() and self.code != "4s"

    def raw_limits(self) -> tuple[int, int]:
        """Every raw value that may be on the wire (a measurement's includes its marker)."""
        if self.choices is not None:
            values = [int(e) for e in self.choices]
            return min(values), max(values)
        lo, hi = self.value_limits()
        return (self.invalid_raw, hi) if self.invalid_raw is not None else (lo, hi)

    def value_limits(self) -> tuple[int, int]:
        """The raw values that are values (symmetric for command and measurement fields)."""
        bits = 8 * self.size
        hi = (1 << bits - 1) - 1 if self.signed else (1 << bits) - 1
        if self.role:
            return -hi, hi
        return (-hi - 1, hi) if self.signed else (0, hi)


def _notes(code: str, role: str) -> str:
    bits = 8 * struct.calcsize("<" + code)
    if role == "command":
        return (f"a command: encoders round half to even and refuse NaN, inf and values "
                f"beyond +-(2^{bits - 1} - 1) LSB; decoders refuse raw -2^{bits - 1}")
    return (f"a measurement: encoders round half to even and saturate at +-(2^{bits - 1} - 1) "
            f"LSB (never wrap); NaN and inf are sent as raw -2^{bits - 1}, the invalid "
            f"marker, which decoders give as NaN")


def _value(name: str, code: str, scale: float, doc: str, role: str, unit: str | None = None) -> Field:
    unit = unit or ("rad" if scale == POSITION_LSB_RAD else "N m")
    return Field(name, code, doc, scale, unit, notes=_notes(code, role), role=role)


def _velocity(name: str, doc: str, role: str) -> Field:
    return _value(name, "h", VELOCITY_LSB_RAD_PER_S, doc, role, unit="rad/s")


def _position(name: str, doc: str, role: str) -> Field:
    return _value(name, "i", POSITION_LSB_RAD, doc, role)


def _bus_torque(name: str, doc: str, role: str) -> Field:
    return _value(name, "h", BUS_TORQUE_LSB_NM, doc, role)


def _plant_torque(name: str, doc: str, role: str) -> Field:
    return _value(name, "i", PLANT_TORQUE_LSB_NM, doc, role)


CYCLE16 = Field("cycle16", "H", "low 16 bits of the SYNC cycle k",
                notes="wraps modulo 65536; receivers use cycle_delta / unwrap_cycle16; "
                      "encoders refuse a cycle k outside 0..2^32-1")
KERNEL_FLAGS_FIELD = Field("flags", "B", f"joint_law.h flags of this cycle ({KERNEL_FLAGS_TEXT})",
                           notes="passed through as the kernel set them; encoders refuse "
                                 "values outside 0..255")
ENUM_NOTES = "encoders and decoders refuse other values"


def _command_fields() -> tuple[Field, ...]:
    fields = [
        CYCLE16,
        Field("mode", "B", "command mode", choices=CommandMode, notes=ENUM_NOTES),
        Field("enable_mask", "B", "bit a-1: axis a enabled (brake released, law active)",
              bits=tuple(Bit(a - 1, f"enable_{a}", f"axis {a} enabled")
                         for a in JOINT_NODE_IDS),
              notes=f"bit {N_AXES} must be 0 (encoders and decoders refuse it)"),
    ]
    for a in JOINT_NODE_IDS:
        fields.append(_position(f"q2d_{a}", f"axis {a}: desired link position q2d", "command"))
        fields.append(_bus_torque(f"gravity_{a}", f"axis {a}: feed-forward link torque: g(q2d) of "
                                  "eq. (6), or with feed-forward on the model's inverse dynamics "
                                  "M q2d_dd + C q2d_dot + g", "command"))
        fields.append(_velocity(f"q2d_dot_{a}", f"axis {a}: velocity feed-forward q2d_dot (0: "
                                "the paper's set-point law)", "command"))
    fields.append(Field("reserved", "I", "reserved", reserved=True, notes="sent as 0, ignored"))
    return tuple(fields)


SDO_SPECIFIERS = (
    (SDO_DOWNLOAD[4], "DOWNLOAD_4", "download request, 4 data bytes"),
    (SDO_DOWNLOAD[2], "DOWNLOAD_2", "download request, 2 data bytes"),
    (SDO_DOWNLOAD[1], "DOWNLOAD_1", "download request, 1 data byte"),
    (SDO_UPLOAD_REQUEST, "UPLOAD_REQUEST", "upload request (no data)"),
    (SDO_UPLOAD[4], "UPLOAD_4", "upload response, 4 data bytes"),
    (SDO_UPLOAD[2], "UPLOAD_2", "upload response, 2 data bytes"),
    (SDO_UPLOAD[1], "UPLOAD_1", "upload response, 1 data byte"),
    (SDO_DOWNLOAD_RESPONSE, "DOWNLOAD_RESPONSE", "download confirmed (no data)"),
    (SDO_ABORT, "ABORT", "abort transfer: data = abort code"),
)
# data signals of the SDO frame, multiplexed on the command specifier
SDO_DATA = (
    (SDO_DOWNLOAD[4], Field("download_u32", "I", "download data, 4 bytes")),
    (SDO_DOWNLOAD[2], Field("download_u16", "H", "download data, 2 bytes")),
    (SDO_DOWNLOAD[1], Field("download_u8", "B", "download data, 1 byte")),
    (SDO_UPLOAD[4], Field("upload_u32", "I", "upload data, 4 bytes")),
    (SDO_UPLOAD[2], Field("upload_u16", "H", "upload data, 2 bytes")),
    (SDO_UPLOAD[1], Field("upload_u8", "B", "upload data, 1 byte")),
    (SDO_ABORT, Field("abort_code", "I", "SDO abort code", choices=SdoAbort)),
)
SDO_FIELDS = (
    Field("command", "B", "command specifier (CiA 301 expedited transfer)", multiplexer=True,
          notes="decoders refuse other specifiers"),
    Field("index", "H", "object index"),
    Field("subindex", "B", "object subindex"),
    Field("data", "4s", "value, little-endian, zero-padded (float32 objects: IEEE 754 "
          "bits); abort code for ABORT",
          notes="decoded by the object's type; encoders refuse values the type cannot hold "
                "(float32: NaN, inf, beyond +-3.4e38; integers: non-integers, beyond the type)"),
)


# --- frames -------------------------------------------------------------------------
# the two buses, and who sends a frame kind (SENT_BY_NODE: the node its COB-ID names)
ROBOT_BUS, PLANT_BUS = "robot", "plant"
SENT_BY_CONTROLLER, SENT_BY_PLANT, SENT_BY_NODE = "controller", "plant", "node"


@dataclass(frozen=True)
class Layout:
    """One frame kind: its fields, its bus, its COB-ID (``base`` + node id for a frame
    per node), whether it is a cyclic CAN FD frame with bit-rate switch."""

    kind: str
    fields: tuple[Field, ...]
    base: int
    node_ids: tuple[int, ...] | None = None      # None: one frame, COB-ID = base
    fd: bool = False
    bus: str = ROBOT_BUS
    sender: str = SENT_BY_NODE    # SENT_BY_CONTROLLER, SENT_BY_PLANT or SENT_BY_NODE (its own)
    struct: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "struct", struct.Struct(self.format))

    @property
    def format(self) -> str:
        return "<" + "".join(f.code for f in self.fields)

    @property
    def length(self) -> int:
        return struct.calcsize(self.format)

    def cob_ids(self) -> tuple[int, ...]:
        return (self.base,) if self.node_ids is None else tuple(self.base + n
                                                               for n in self.node_ids)


LAYOUTS: dict[str, Layout] = {l.kind: l for l in (
    Layout("NMT", (
        Field("command", "B", "NMT command", choices=NmtCommand, notes=ENUM_NOTES),
        Field("node_id", "B", "addressed node, 0: every node",
              notes=f"encoders refuse values above {NODE_ID_MAX}"),
    ), NMT_ID, sender=SENT_BY_CONTROLLER),
    Layout("SYNC", (
        Field("cycle", "I", "cycle counter k", notes="encoders refuse values outside 0..2^32-1"),
    ), SYNC_ID, fd=True, sender=SENT_BY_CONTROLLER),
    Layout("EMCY", (
        Field("error_code", "H", "EMCY error code", choices=EmcyCode, notes=ENUM_NOTES),
        Field("error_register", "B", "CiA 301 object 0x1001: bit 0 generic, bit 4 communication",
              notes="set by the encoder from the code"),
        Field("node_state", "B", "the sender's state (joints: JointState)",
              notes="encoders refuse values outside 0..255"),
        CYCLE16,
        Field("detail", "H", "code-specific detail (node id, COB-ID, axis, condition)",
              notes="encoders refuse values outside 0..65535"),
    ), EMCY_BASE, SERVICE_NODE_IDS),
    Layout("STATUS", (
        CYCLE16,
        Field("state", "B", "joint state", choices=JointState, notes=ENUM_NOTES),
        KERNEL_FLAGS_FIELD,
        _position("q2", "measured link position the law used", "measurement"),
        _bus_torque("tau", "measured joint torque", "measurement"),
        _bus_torque("tau_m", "motor torque command, as reported", "measurement"),
    ), STATUS_BASE, JOINT_NODE_IDS, fd=True),
    Layout("COMMAND", _command_fields(), COMMAND_ID, fd=True, sender=SENT_BY_CONTROLLER),
    Layout("SENSORS", (
        CYCLE16,
        Field("status", "B", "sensor status",
              **_flags(SensorStatus, {
                  "BRAKE_ENGAGED": "the axis brake is engaged",
                  "TORQUE_HELD": "the last cycle integrated a held (late or missing) motor "
                                 "torque"}),
              notes="bits 2..7 must be 0 (encoders and decoders refuse them)"),
        Field("reserved", "B", "reserved", reserved=True, notes="sent as 0, ignored"),
        _position("q1", "motor position seen at the link", "measurement"),
        _position("q2", "link position", "measurement"),
        _plant_torque("tau", "joint torque sensor", "measurement"),
    ), SENSORS_BASE, JOINT_NODE_IDS, fd=True, bus=PLANT_BUS, sender=SENT_BY_PLANT),
    Layout("MOTOR_TORQUE", (
        CYCLE16,
        KERNEL_FLAGS_FIELD,
        Field("control", "B", "control bits",
              **_flags(MotorControl,
                       {"BRAKE": "engage the axis brake; the plant ignores tau_m"}),
              notes="bits 1..7 must be 0 (encoders and decoders refuse them)"),
        _plant_torque("tau_m", "motor torque", "command"),
    ), MOTOR_TORQUE_BASE, JOINT_NODE_IDS, fd=True, bus=PLANT_BUS),
    # the joint DSPs are the SDO servers (the controller and the plant have no dictionary)
    Layout("SDO_RESPONSE", SDO_FIELDS, SDO_RESPONSE_BASE, JOINT_NODE_IDS),
    Layout("SDO_REQUEST", SDO_FIELDS, SDO_REQUEST_BASE, JOINT_NODE_IDS,
           sender=SENT_BY_CONTROLLER),
    Layout("HEARTBEAT", (
        Field("state", "B", "NMT state (CiA 301)", choices=NmtState, notes=ENUM_NOTES),
    ), HEARTBEAT_BASE, SERVICE_NODE_IDS),
)}

NMT_LENGTH = LAYOUTS["NMT"].length
SYNC_LENGTH = LAYOUTS["SYNC"].length
EMCY_LENGTH = LAYOUTS["EMCY"].length
STATUS_LENGTH = LAYOUTS["STATUS"].length
COMMAND_LENGTH = LAYOUTS["COMMAND"].length
SENSORS_LENGTH = LAYOUTS["SENSORS"].length
MOTOR_TORQUE_LENGTH = LAYOUTS["MOTOR_TORQUE"].length
SDO_LENGTH = LAYOUTS["SDO_REQUEST"].length
HEARTBEAT_LENGTH = LAYOUTS["HEARTBEAT"].length

# COB-ID -> (layout, node id or None): every frame of the protocol
FRAMES: dict[int, tuple[Layout, int | None]] = {
    cob_id: (layout, None if layout.node_ids is None else cob_id - layout.base)
    for layout in LAYOUTS.values() for cob_id in layout.cob_ids()}
assert len(FRAMES) == sum(len(l.cob_ids()) for l in LAYOUTS.values()), "COB-IDs overlap"


def bus_of(cob_id: int) -> str:
    """The bus a frame of this protocol travels on (an unknown ID: the robot bus's)."""
    entry = FRAMES.get(cob_id)
    return entry[0].bus if entry is not None else ROBOT_BUS


def sender_node_id(cob_id: int) -> int | None:
    """The node id that sends this COB-ID (None: not a frame of the protocol)."""
    entry = FRAMES.get(cob_id)
    if entry is None:
        return None
    layout, node_id = entry
    return {SENT_BY_CONTROLLER: CONTROLLER_NODE_ID, SENT_BY_PLANT: PLANT_NODE_ID}.get(
        layout.sender, node_id)


def cob_ids_sent_by(node_id: int, for_nodes=()) -> frozenset:
    """The COB-IDs node ``node_id`` sends: its own frames (EMCY, heartbeat, STATUS, ...),
    its broadcasts (SYNC, COMMAND, NMT) and, of the frames it sends for one other node
    each (SDO requests, SENSORS), those for ``for_nodes``."""
    return frozenset(cob for cob, (layout, node) in FRAMES.items()
                     if sender_node_id(cob) == node_id
                     and (node is None or layout.sender == SENT_BY_NODE or node in for_nodes))


def _cycle_fields() -> dict:
    """kind -> (byte offset, struct code) of the cycle counter its frames carry."""
    out = {}
    for kind, layout in LAYOUTS.items():
        offset = 0
        for f in layout.fields:
            if f.name in ("cycle16", "cycle"):
                out[kind] = (offset, f.code)
                break
            offset += struct.calcsize("<" + f.code)
    return out


_CYCLE_FIELDS = _cycle_fields()


def cycle16_of(cob_id: int, data: bytes) -> int | None:
    """The low 16 bits of the cycle a frame of this protocol carries; None for a frame
    without one (NMT, SDO, heartbeat), an unknown COB-ID or a payload too short."""
    entry = FRAMES.get(cob_id)
    where = None if entry is None else _CYCLE_FIELDS.get(entry[0].kind)
    if where is None:
        return None
    offset, code = where
    end = offset + struct.calcsize("<" + code)
    if len(data) < end:
        return None
    return struct.unpack_from("<" + code, data, offset)[0] & 0xFFFF
