"""The robot-bus protocol: pure encode/decode of every frame (no I/O).

CANopen-like COB-IDs (node id n: joints 1..7, robot controller 0x10, plant
0x20).  Cyclic frames are CAN FD with bit-rate switch; service frames (NMT,
EMCY, SDO, heartbeat) are classic 8-byte CANopen frames.  All fields are
little-endian (CANopen byte order).  Every frame's layout, COB-ID, bus and
length is stated once, in the frame table ``robot_bus.frames``; the codec's
structs are compiled from it, and its names are re-exported here.

Wire scales (fixed point, the kernel's Q formats; encoders round half to even):

- position: int32, LSB 2**-24 rad (the kernel's Q7.24), values +-(2**31 - 1) LSB (+-128 rad)
- plant-bus torque: int32, LSB 2**-16 N m (the kernel's Q15.16), values +-(2**31 - 1) LSB
- robot-bus torque: int16, LSB 0.01 N m, values +-32767 LSB (+-327.67 N m)
- cycle: uint32 in SYNC; the low 16 bits in every other cyclic frame, so a
  receiver detects stale, repeated and reordered frames (``cycle_delta``).

Value ranges are symmetric: the type's minimum (``INVALID_INT32``,
``INVALID_INT16``, like the kernel's ``JLQ_INVALID``) is never a value.

- Commands (COMMAND q2d and gravity, MOTOR_TORQUE tau_m, SDO values, and every
  cycle, enumeration, bit field, node id, detail and flags byte) are refused
  when they have no exact wire value: NaN, inf, beyond the range, not a number,
  an undefined enumeration value or bit.  Encoders raise ``FrameValueError``
  naming the frame, field (and axis), value and what would be accepted.
- Measurements (STATUS q2, tau, tau_m; SENSORS q1, q2, tau) are always sent:
  NaN and inf go out as the invalid marker (the type's minimum), values beyond
  the range saturate to +-MAX (never to the minimum, never wrapping).  The SI
  properties of decoded frames give the marker back as NaN; the raw integers
  are kept.  ``is_implausible_raw(raw, bits)`` tells a receiver that a raw
  reading is the marker or a saturation value.

Every decoder takes bytes, bytearray or memoryview, checks the length, the
enumerations, the undefined bits and the invalid marker in command fields, and
raises ``FrameLengthError`` / ``FrameValueError`` (both ``ProtocolError``)
naming the frame, what was wrong and what is expected.  No function here
raises anything but ``ProtocolError``.  docs/protocol.md has every byte.
"""
from __future__ import annotations

import math
import numbers
import struct
import sys
from dataclasses import dataclass
from enum import Enum, Flag
from typing import NamedTuple, Sequence

from .errors import (FrameLengthError, FrameValueError, ProtocolError,  # noqa: F401
                     RobotBusError, UnknownFrameError)
from .frames import *  # noqa: F401,F403 - the wire's facts, where users of the codec find them
from .frames import (BUS_TORQUE_LSB_NM, COMMAND_LENGTH, CYCLE16, CYCLE16_MODULO, CYCLE_MAX,
                     EMCY_LENGTH, FLOAT32_MAX, FRAMES, HEARTBEAT_LENGTH, INT16, INT32,
                     INVALID_INT16, INVALID_INT32, LAYOUTS, MOTOR_TORQUE_LENGTH, NMT_LENGTH,
                     NODE_ID_MAX, N_AXES, PLANT_TORQUE_LSB_NM, POSITION_LSB_RAD, SDO_ABORT,
                     SDO_DOWNLOAD, SDO_DOWNLOAD_RESPONSE, SDO_LENGTH, SDO_UPLOAD,
                     SDO_UPLOAD_REQUEST, SENSORS_LENGTH, STATUS_LENGTH, SYNC_LENGTH, VALID_INT16,
                     VELOCITY_LSB_RAD_PER_S,
                     VALID_INT32, CommandMode, EmcyCode, NmtCommand, NmtState, SdoAbort)




# --- argument checks (every encoder refuses what has no exact wire value) ------------

def _shown(value) -> str:
    """``value`` as an error message shows it (short; numpy scalars as plain numbers)."""
    if isinstance(value, Enum):
        return f"{type(value).__name__}.{value.name}"
    if type(value) is float or isinstance(value, bool):
        return repr(value)
    if isinstance(value, numbers.Integral):
        text = str(int(value))
    elif isinstance(value, numbers.Real):
        try:
            text = repr(float(value))
        except OverflowError:   # e.g. a huge Fraction
            text = repr(value)
    else:
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _real(frame: str, field: str, value, accepted: str) -> float:
    """``value`` as a float; not a number (None, str, bool, list...): FrameValueError."""
    kind = type(value)
    if kind is not float and kind is not int:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise FrameValueError(f"{frame}: {field} = {_shown(value)} is not a number "
                                  f"(accepted: {accepted})")
    try:
        return float(value)
    except OverflowError:       # an integer beyond float: finite, so beyond every range
        return _FLOAT_MAX if value > 0 else -_FLOAT_MAX


_FLOAT_MAX = sys.float_info.max


def _integer(frame: str, field: str, value, lo: int | None = None, hi: int | None = None,
             note: str = "") -> int:
    """``value`` as an int in lo..hi; a bool, a float or a non-number: FrameValueError."""
    if type(value) is not int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            accepted = "an integer" + (f" {lo}..{hi}" if lo is not None else "")
            raise FrameValueError(f"{frame}: {field} = {_shown(value)} is not an integer "
                                  f"(accepted: {accepted}{', ' + note if note else ''})")
        value = int(value)
    if lo is not None and not lo <= value <= hi:
        raise FrameValueError(f"{frame}: {field} = {_shown(value)} is outside {lo}..{hi}"
                              f"{f' ({note})' if note else ''}")
    return value


def _cycle(frame: str, cycle) -> int:
    return _integer(frame, "cycle", cycle, 0, CYCLE_MAX)


def _member(frame: str, field: str, enum_cls, value) -> int:
    """The value of an ``enum_cls`` member, or of an int that is one (not of another enum:
    a JointState where an NmtState belongs is a bug, whatever its number)."""
    if type(value) is enum_cls:
        return int(value)
    allowed = ", ".join(f"{int(e)} ({e.name})" for e in enum_cls)
    if isinstance(value, Enum):
        problem = f"of {type(value).__name__}, not of {enum_cls.__name__}"
    elif isinstance(value, bool) or not isinstance(value, numbers.Integral):
        problem = f"not an integer of {enum_cls.__name__}"
    elif int(value) not in enum_cls._value2member_map_:
        problem = f"not a value of {enum_cls.__name__}"
    else:
        return int(value)
    raise FrameValueError(f"{frame}: {field} = {_shown(value)} is {problem} "
                          f"(accepted: {allowed})")


_DEFINED_BITS: dict[type, int] = {}


def _defined_bits(flag_cls) -> int:
    defined = _DEFINED_BITS.get(flag_cls)
    if defined is None:
        defined = 0
        for f in flag_cls:
            defined |= int(f)
        _DEFINED_BITS[flag_cls] = defined
    return defined


def _bits(frame: str, field: str, flag_cls, value) -> int:
    """An int (or ``flag_cls`` value) with only the bits ``flag_cls`` defines."""
    defined = _defined_bits(flag_cls)
    kind = type(value)
    if (kind is int or kind is flag_cls) and 0 <= value <= 0xFF and not value & ~defined:
        return int(value)              # the cyclic case, without the checks' formatting
    names = ", ".join(f"0x{int(f):02x} {f.name.lower().replace('_', ' ')}" for f in flag_cls)
    if isinstance(value, bool) or (isinstance(value, Enum) and not isinstance(value, flag_cls)) \
            or not isinstance(value, numbers.Integral):
        raise FrameValueError(f"{frame}: {field} = {_shown(value)} is not an integer of "
                              f"{flag_cls.__name__} bits (defined: {names})")
    raw = int(value)
    if not 0 <= raw <= 0xFF:
        raise FrameValueError(f"{frame}: {field} = {_shown(value)} is outside one byte "
                              f"(defined bits: {names})")
    if raw & ~defined:
        raise FrameValueError(f"{frame}: {field} = 0x{raw:02x} has undefined bits "
                              f"(defined: {names})")
    return raw


def _wire_bound(lsb: float, hi: int) -> float:
    """The magnitude beyond which a value no longer rounds to a raw value within +-hi."""
    return (hi + 0.5) * lsb


def _float_raw(value, lsb: float, hi: int) -> int | None:
    """The cyclic case of ``_command_raw``: a float with a raw value in +-hi, or None
    (NaN and inf fail the range test) for the checks to say why."""
    if type(value) is float:
        scaled = value / lsb
        if -hi - 0.5 <= scaled <= hi + 0.5:
            raw = round(scaled)
            if -hi <= raw <= hi:
                return raw
    return None


def _command_raw(frame: str, field: str, unit: str, value, lsb: float, hi: int) -> int:
    """A command value as its raw wire value, rounded half to even; refused if there is none."""
    raw = _float_raw(value, lsb, hi)
    if raw is not None:
        return raw
    bound = _wire_bound(lsb, hi)
    wire_range = f"-{bound:.6g}..+{bound:.6g} {unit}"
    x = _real(frame, field, value, f"a finite number in {wire_range}")
    if not math.isfinite(x):
        raise FrameValueError(f"{frame}: {field} = {_shown(value)} {unit} is not a finite "
                              f"number (accepted: {wire_range})")
    scaled = x / lsb
    if -hi - 0.5 <= scaled <= hi + 0.5:
        raw = round(scaled)
        if -hi <= raw <= hi:    # half to even can round x.5 LSB beyond the last value
            return raw
    raise FrameValueError(f"{frame}: {field} = {_shown(value)} {unit} is outside the wire "
                          f"range {wire_range}")


def _round_saturate(scaled: float, hi: int) -> int:
    """round(scaled) half to even, saturated to +-hi (``scaled`` is not NaN)."""
    if scaled >= hi:
        return hi
    if scaled <= -hi:
        return -hi
    return round(scaled)


def _measurement_raw(frame: str, field: str, value, lsb: float, hi: int) -> int:
    """A measurement as its raw wire value: non-finite -> the invalid marker (-hi - 1),
    beyond the range -> +-hi.  Only a non-number is refused."""
    if type(value) is float:                 # the cyclic case
        if value - value == 0.0:             # finite (inf - inf and NaN are NaN)
            return _round_saturate(value / lsb, hi)
        return -hi - 1
    x = _real(frame, field, value, "a number (NaN or inf: sent as the invalid marker)")
    if not math.isfinite(x):
        return -hi - 1
    return _round_saturate(x / lsb, hi)


def _measured(raw: int, invalid: int, lsb: float) -> float:
    """A raw measurement in SI units; the invalid marker is NaN."""
    return math.nan if raw == invalid else raw * lsb


def is_implausible_raw(raw: int, bits: int) -> bool:
    """Whether a raw measurement of a signed ``bits``-bit field (16 or 32) is no plausible
    reading: the invalid marker (``INVALID_INT16`` / ``INVALID_INT32``) or a saturation
    value (+-32767 / +-(2**31 - 1)), which stands for anything beyond the range."""
    if type(bits) is not int or bits not in (16, 32):
        raise FrameValueError(f"is_implausible_raw: bits = {_shown(bits)} is not a field width "
                              f"of this protocol (accepted: 16, 32)")
    if type(raw) is int and bits == 32 and INT32[0] <= raw <= INT32[1]:
        return raw in _IMPLAUSIBLE_INT32           # the cyclic case
    lo, hi = INT16 if bits == 16 else INT32
    raw = _integer("is_implausible_raw", f"raw int{bits}", raw, lo, hi)
    return raw == lo or raw == hi or raw == -hi


_IMPLAUSIBLE_INT32 = frozenset((INT32[0], INT32[1], -INT32[1]))


def saturating_round(value: float, lsb: float, limits: tuple[int, int]) -> tuple[int, bool]:
    """round(value / lsb) half to even, saturated to ``limits``; (raw, saturated).

    ``saturated`` if the value lay more than half an LSB beyond ``limits`` (inf
    saturates).  NaN has no raw value and is refused (measurement encoders send
    the invalid marker for it instead).
    """
    x = _real("saturating_round", "value", value, "a number other than NaN")
    step = _real("saturating_round", "lsb", lsb, "a finite number > 0")
    if not (math.isfinite(step) and step > 0):
        raise FrameValueError(f"saturating_round: lsb = {_shown(lsb)} is not a finite number "
                              f"> 0")
    if isinstance(limits, (str, bytes)) or not isinstance(limits, (tuple, list)) \
            or len(limits) != 2:
        raise FrameValueError(f"saturating_round: limits = {_shown(limits)} is not a pair "
                              f"(lo, hi) of integers")
    lo = _integer("saturating_round", "limits[0]", limits[0])
    hi = _integer("saturating_round", "limits[1]", limits[1])
    if lo > hi:
        raise FrameValueError(f"saturating_round: limits = ({lo}, {hi}) has lo > hi")
    if x != x:
        raise FrameValueError("saturating_round: value = nan is not a number with a raw value "
                              "(accepted: any other number; measurement encoders send NaN "
                              "as the invalid marker)")
    scaled = x / step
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
    """A measured position as its raw int32 (NaN/inf: INVALID_INT32; saturates to +-MAX)."""
    return _measurement_raw("position_to_wire", "q_rad", q_rad, POSITION_LSB_RAD, VALID_INT32[1])


def plant_torque_to_wire(tau_nm: float) -> int:
    """A measured plant-bus torque as its raw int32 (NaN/inf: INVALID_INT32; saturates)."""
    return _measurement_raw("plant_torque_to_wire", "tau_nm", tau_nm, PLANT_TORQUE_LSB_NM,
                            VALID_INT32[1])


def bus_torque_to_wire(tau_nm: float) -> int:
    """A measured robot-bus torque as its raw int16 (NaN/inf: INVALID_INT16; saturates)."""
    return _measurement_raw("bus_torque_to_wire", "tau_nm", tau_nm, BUS_TORQUE_LSB_NM,
                            VALID_INT16[1])


def cycle16(cycle: int) -> int:
    """The low 16 bits of a cycle number (any integer)."""
    if type(cycle) is not int:
        cycle = _integer("cycle16", "cycle", cycle)
    return cycle & 0xFFFF


def cycle_delta(received16: int, expected: int) -> int:
    """Signed distance of a 16-bit cycle counter from the full ``expected`` cycle.

    0: the expected cycle; < 0: stale (older); > 0: from the future (reordered or
    the receiver fell behind).  Valid while |delta| < 32768 cycles.
    """
    if type(received16) is not int or not 0 <= received16 <= 0xFFFF:
        received16 = _integer("cycle_delta", "received16", received16, 0, 0xFFFF)
    if type(expected) is not int:
        expected = _integer("cycle_delta", "expected", expected)
    d = (received16 - expected) & 0xFFFF
    return d - CYCLE16_MODULO if d >= CYCLE16_MODULO // 2 else d


def unwrap_cycle16(received16: int, reference: int) -> int:
    """The full cycle number nearest ``reference`` whose low 16 bits are ``received16``."""
    if type(reference) is not int:
        reference = _integer("unwrap_cycle16", "reference", reference)
    return reference + cycle_delta(received16, reference)


def _bytes(name: str, data):
    """``data`` as bytes or bytearray; not bytes-like (list, str, None...): FrameValueError."""
    kind = type(data)
    if kind is bytes or kind is bytearray:
        return data
    if isinstance(data, memoryview):
        try:
            return data.tobytes()       # the bytes of any item format
        except ValueError:              # a released memoryview
            raise FrameValueError(f"{name}: data is a released memoryview, expected bytes "
                                  f"(bytes, bytearray or memoryview)") from None
    if isinstance(data, (bytes, bytearray)):
        return data
    raise FrameValueError(f"{name}: data is {type(data).__name__} {_shown(data)}, "
                          f"expected bytes (bytes, bytearray or memoryview)")


def _payload(name: str, data, expected: int):
    """``data`` as bytes or bytearray of ``expected`` length; anything else: ProtocolError."""
    data = _bytes(name, data)
    if len(data) != expected:
        raise FrameLengthError(f"{name}: {len(data)} data bytes, expected {expected}")
    return data


_MEMBERS: dict[type, dict[int, Enum]] = {}


def _members_of(enum_cls) -> dict[int, Enum]:
    """raw -> member: every member, and for flags every combination of defined bits."""
    if issubclass(enum_cls, Flag):
        defined = _defined_bits(enum_cls)
        return {v: enum_cls(v) for v in range(defined + 1) if not v & ~defined}
    return {int(e): e for e in enum_cls}


def _enum(enum_cls, name: str, field: str, raw: int):
    members = _MEMBERS.get(enum_cls)
    if members is None:
        members = _MEMBERS[enum_cls] = _members_of(enum_cls)
    member = members.get(raw)
    if member is not None:
        return member
    try:
        return enum_cls(raw)
    except ValueError:
        allowed = ", ".join(f"{e.value} ({e.name})" for e in enum_cls)
        raise FrameValueError(f"{name}: {field} = {raw} is not one of {allowed}") from None


# built at import: a flag's pseudo-members cost milliseconds to make, too much for the
# first cycle of a node in real time.  Every enumeration a field of the table carries,
# and the SDO abort codes (they travel in the SDO data field).
for _cls in {f.choices or f.flag_type for layout in LAYOUTS.values() for f in layout.fields
             if f.choices or f.flag_type} | {SdoAbort}:
    _MEMBERS[_cls] = _members_of(_cls)


# --- SYNC ---------------------------------------------------------------------------
_SYNC = LAYOUTS["SYNC"].struct


def encode_sync(cycle: int) -> bytes:
    return _SYNC.pack(_cycle("SYNC", cycle))


def decode_sync(data) -> int:
    return _SYNC.unpack(_payload("SYNC", data, SYNC_LENGTH))[0]


# --- COMMAND ------------------------------------------------------------------------
# cycle u16, mode u8, enable mask u8, 7 x (q2d int32, g int16, q2d_dot int16), reserved u32
_COMMAND = LAYOUTS["COMMAND"].struct
_COMMAND_Q2D = slice(3, 3 + 3 * N_AXES, 3)        # the unpacked fields by axis
_COMMAND_GRAVITY = slice(4, 4 + 3 * N_AXES, 3)
_COMMAND_Q2D_DOT = slice(5, 5 + 3 * N_AXES, 3)
ENABLE_MASK_ALL = (1 << N_AXES) - 1


class Command(NamedTuple):
    """Set-points of all axes for one cycle (what the joints see, after the wire)."""

    cycle16: int
    mode: CommandMode
    enable_mask: int                 # bit a-1: axis a enabled (released brake, law active)
    q2d_rad: tuple[float, ...]       # desired link positions
    gravity_nm: tuple[float, ...]    # g(q2d) of eq. (6), or the model's inverse dynamics
    q2d_raw: tuple[int, ...]
    gravity_raw: tuple[int, ...]
    q2d_dot_rad_per_s: tuple[float, ...] = (0.0,) * N_AXES   # velocity feed-forward
    q2d_dot_raw: tuple[int, ...] = (0,) * N_AXES

    def enabled(self, axis: int) -> bool:
        """axis: 1-based."""
        if type(axis) is not int or not 1 <= axis <= N_AXES:
            axis = _integer("COMMAND", "axis", axis, 1, N_AXES)
        return bool(self.enable_mask >> (axis - 1) & 1)


def _per_axis(field: str, values) -> list:
    if isinstance(values, (str, bytes, bytearray)):
        n = None
    else:
        try:
            n = len(values)
        except TypeError:           # no length: not a sequence
            n = None
    if n is None:
        raise FrameValueError(f"COMMAND: {field} = {_shown(values)} is not a sequence of "
                              f"{N_AXES} numbers (one per axis)")
    return list(values)


def encode_command(cycle: int, mode: CommandMode, enable_mask: int,
                   q2d_rad: Sequence[float], gravity_nm: Sequence[float],
                   q2d_dot_rad_per_s: Sequence[float] | None = None) -> bytes:
    """The COMMAND payload; a set-point, feed-forward torque or velocity without an exact
    wire value (NaN, inf, beyond the range, not a number) is refused, never saturated.
    No ``q2d_dot_rad_per_s``: zero velocity feed-forward (the paper's set-point law)."""
    c16 = _cycle("COMMAND", cycle) & 0xFFFF
    mode_raw = _member("COMMAND", "mode", CommandMode, mode)
    accepted = f"0x00..0x{ENABLE_MASK_ALL:02x}, bit a-1 for axis a"
    mask = _integer("COMMAND", "enable mask", enable_mask, note=accepted)
    if mask < 0:
        raise FrameValueError(f"COMMAND: enable mask = {mask} is negative (accepted: {accepted})")
    if mask > ENABLE_MASK_ALL:
        raise FrameValueError(f"COMMAND: enable mask = {_shown(mask) if mask > 0xFF else hex(mask)}"
                              f" has bits beyond axis {N_AXES} (accepted: {accepted})")
    q2d = _per_axis("q2d_rad", q2d_rad)
    gravity = _per_axis("gravity_nm", gravity_nm)
    velocity = _ZERO_VELOCITIES if q2d_dot_rad_per_s is None else _per_axis(
        "q2d_dot_rad_per_s", q2d_dot_rad_per_s)
    if len(q2d) != N_AXES or len(gravity) != N_AXES or len(velocity) != N_AXES:
        raise FrameValueError(f"COMMAND: need {N_AXES} set-points, {N_AXES} feed-forward "
                              f"torques and {N_AXES} velocities, got {len(q2d)}, {len(gravity)} "
                              f"and {len(velocity)}")
    fields: list[int] = []
    q_hi, g_hi = VALID_INT32[1], VALID_INT16[1]
    for a, (q, g, v) in enumerate(zip(q2d, gravity, velocity), 1):
        q_raw = _float_raw(q, POSITION_LSB_RAD, q_hi)
        if q_raw is None:        # the field's name is formatted only for a refusal
            q_raw = _command_raw("COMMAND", f"q2d of axis {a}", "rad", q, POSITION_LSB_RAD, q_hi)
        g_raw = _float_raw(g, BUS_TORQUE_LSB_NM, g_hi)
        if g_raw is None:
            g_raw = _command_raw("COMMAND", f"gravity of axis {a}", "N m", g, BUS_TORQUE_LSB_NM,
                                 g_hi)
        v_raw = _float_raw(v, VELOCITY_LSB_RAD_PER_S, g_hi)
        if v_raw is None:
            v_raw = _command_raw("COMMAND", f"q2d_dot of axis {a}", "rad/s", v,
                                 VELOCITY_LSB_RAD_PER_S, g_hi)
        fields.append(q_raw)
        fields.append(g_raw)
        fields.append(v_raw)
    return _COMMAND.pack(c16, mode_raw, mask, *fields, 0)


_ZERO_VELOCITIES = (0.0,) * N_AXES


def decode_command(data) -> Command:
    values = _COMMAND.unpack(_payload("COMMAND", data, COMMAND_LENGTH))
    cyc, mode_raw, mask = values[0], values[1], values[2]
    mode = _enum(CommandMode, "COMMAND", "mode", mode_raw)
    if mask >= 1 << N_AXES:
        raise FrameValueError(f"COMMAND: enable mask 0x{mask:02x} has bits beyond axis {N_AXES}")
    q_raw, g_raw = values[_COMMAND_Q2D], values[_COMMAND_GRAVITY]
    v_raw = values[_COMMAND_Q2D_DOT]
    # a set-point has no "invalid" value: the marker would be JLQ_INVALID to the kernel
    if INVALID_INT32 in q_raw or INVALID_INT16 in g_raw or INVALID_INT16 in v_raw:
        for name, raws, marker in (("q2d", q_raw, INVALID_INT32),
                                   ("gravity", g_raw, INVALID_INT16),
                                   ("q2d_dot", v_raw, INVALID_INT16)):
            if marker in raws:
                raise FrameValueError(f"COMMAND: {name} of axis {raws.index(marker) + 1} is "
                                      f"raw {marker}, the invalid marker, which no command "
                                      f"carries (accepted: raw {marker + 1:+d}..{-marker - 1:+d})")
    return Command(cyc, mode, mask, tuple(map(_POSITION_OF_RAW, q_raw)),
                   tuple(map(_BUS_TORQUE_OF_RAW, g_raw)), q_raw, g_raw,
                   tuple(map(_VELOCITY_OF_RAW, v_raw)), v_raw)


_POSITION_OF_RAW = POSITION_LSB_RAD.__rmul__       # raw int -> rad, as raw * LSB
_BUS_TORQUE_OF_RAW = BUS_TORQUE_LSB_NM.__rmul__
_VELOCITY_OF_RAW = VELOCITY_LSB_RAD_PER_S.__rmul__


def command_setpoints(data) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """(q2d_rad, gravity_nm, q2d_dot_rad_per_s) of a COMMAND payload the sender just
    encoded, as ``decode_command`` gives them (what the joints will see), without its
    checks."""
    values = _COMMAND.unpack(_payload("COMMAND", data, COMMAND_LENGTH))
    return (tuple(map(_POSITION_OF_RAW, values[_COMMAND_Q2D])),
            tuple(map(_BUS_TORQUE_OF_RAW, values[_COMMAND_GRAVITY])),
            tuple(map(_VELOCITY_OF_RAW, values[_COMMAND_Q2D_DOT])))


# --- STATUS, SENSORS, MOTOR_TORQUE: compiled from the frame table --------------------
# Each field of the table becomes a member of the frame's NamedTuple (a scaled field
# as ``<name>_raw``, with an SI property ``<name>_<unit>``; a bit field as its IntFlag,
# with a bool property per bit), a parameter of its encoder (``cycle``; a scaled field
# in SI units) and a check of its decoder.  The source is generated once, at import,
# so the cyclic path runs plain code; ``codec_source(kind)`` shows it.
_UNIT_SUFFIX = {"rad": "rad", "N m": "nm", "rad/s": "rad_per_s"}
_CODEC_SOURCE: dict[str, str] = {}
_CODEC_ENV: dict[str, dict] = {}


def si_name(f) -> str:
    """The SI name of a scaled field of the table (``q2`` in rad: ``q2_rad``)."""
    return f"{f.name}_{_UNIT_SUFFIX[f.unit]}"


def member_name(f) -> str:
    """The name of a table field in its decoded frame (a scaled one: ``<name>_raw``)."""
    return f"{f.name}_raw" if f.role else f.name


def _bit_names(f) -> str:
    return ", ".join(f"0x{1 << b.bit:02x} {b.name.replace('_', ' ')}" for b in f.bits)


def _compile_frame(kind: str, class_name: str, doc: str):
    """(NamedTuple class, encode, decode) of a cyclic frame, from LAYOUTS[kind]."""
    layout = LAYOUTS[kind]
    fields = [f for f in layout.fields if not f.reserved]
    env = {"NamedTuple": NamedTuple, "FrameValueError": FrameValueError, "_S": layout.struct,
           "_payload": _payload, "_enum": _enum, "_member": _member, "_bits": _bits,
           "_integer": _integer, "_cycle": _cycle, "_measurement_raw": _measurement_raw, "_command_raw": _command_raw, "math": math}
    members, props, params, packed, checks, built = [], [], [], [], [], []

    def si_value(raw: str, f, i: int) -> str:
        """The expression of field ``i``'s SI value from ``raw`` (a measurement's invalid
        marker is NaN)."""
        if f.role == "measurement":
            return f"math.nan if {raw} == {f.invalid_raw} else {raw} * LSB_{i}"
        return f"{raw} * LSB_{i}"

    for i, f in enumerate(layout.fields):
        var = f"v{i}"
        if f.reserved:
            packed.append("0")
            continue
        name = member_name(f)
        typ = f.choices or f.flag_type
        if typ is not None:
            env[typ.__name__] = typ
        members.append(f"    {name}: {typ.__name__ if typ else 'int'}")
        if f.role:
            hi = (1 << 8 * f.size - 1) - 1          # signed: +-hi valid, -hi - 1 the marker
            env[f"LSB_{i}"] = f.scale
            si = si_name(f)
            params.append(si)
            props.append(f"    @property\n    def {si}(self) -> float:\n"
                         f"        return {si_value(f'self.{name}', f, i)}\n")
            if f.role == "measurement":
                packed.append(f"_measurement_raw({kind!r}, {f.name!r}, {si}, LSB_{i}, {hi})")
            else:
                packed.append(f"_command_raw({kind!r}, {f.name!r}, {f.unit!r}, {si}, LSB_{i}, "
                              f"{hi})")
                checks.append(
                    f"    if {var} == {-hi - 1}:   # a command has no invalid value\n"
                    f"        raise FrameValueError(f\"{kind}: {f.name} is raw {{{var}}}, the "
                    f"invalid marker, which no command carries (accepted: raw {-hi:+d}..{hi:+d})\")\n")
            built.append(var)
        elif f is CYCLE16:
            params.append("cycle")
            packed.append(f"_cycle({kind!r}, cycle) & 0xFFFF")
            built.append(var)
        elif f.choices is not None:
            params.append(f.name)
            packed.append(f"_member({kind!r}, {f.name!r}, {typ.__name__}, {f.name})")
            built.append(f"_enum({typ.__name__}, {kind!r}, {f.name!r}, {var})")
        elif f.bits:
            params.append(f.name)
            defined = sum(1 << b.bit for b in f.bits)
            packed.append(f"_bits({kind!r}, {f.name!r}, {typ.__name__}, {f.name})")
            checks.append(
                f"    if {var} & {~defined & 0xFF}:\n"
                f"        raise FrameValueError(f\"{kind}: {f.name} 0x{{{var}:02x}} has undefined "
                f"bits (defined: {_bit_names(f)})\")\n")
            built.append(f"_enum({typ.__name__}, {kind!r}, {f.name!r}, {var})")
            for b in f.bits:
                props.append(f"    @property\n    def {b.name}(self) -> bool:\n"
                             f"        return bool(self.{name} >> {b.bit} & 1)   # {b.doc}\n")
        else:
            params.append(f.name)
            packed.append(f"_integer({kind!r}, {f.name!r}, {f.name}, 0, {(1 << 8 * f.size) - 1})")
            built.append(var)
    measured = [f for f in fields if f.role == "measurement"]
    if measured:
        names = ", ".join(si_name(f) for f in measured)
        parts = ", ".join(si_value(member_name(f), f, layout.fields.index(f)) for f in measured)
        unpacked = ", ".join(member_name(f) if f in measured else "_" for f in fields)
        props.append(f"    @property\n    def readings(self) -> tuple:\n"
                     f"        \"\"\"({names}) in one go.\"\"\"\n"
                     f"        {unpacked}, = self\n        return ({parts})\n")
    all_vars = ", ".join(f"v{i}" for i in range(len(layout.fields)))
    func = kind.lower()
    readings = ""
    if measured:
        parts = ", ".join(si_value(f"v{i}", f, i)
                          for i, f in enumerate(layout.fields) if f.role == "measurement")
        readings = (f"\n\ndef readings_{func}(data) -> tuple:\n"
                    f"    {all_vars}, = _S.unpack(_payload({kind!r}, data, {layout.length}))\n"
                    f"    return ({parts})\n")
    source = (f"class {class_name}(NamedTuple):\n    {doc!r}\n\n" + "\n".join(members) + "\n\n"
              + "\n".join(props) + "\n\n"
              f"def encode_{func}({', '.join(params)}) -> bytes:\n"
              f"    return _S.pack({', '.join(packed)})\n\n\n"
              f"def decode_{func}(data) -> {class_name}:\n"
              f"    {all_vars}, = _S.unpack(_payload({kind!r}, data, {layout.length}))\n"
              + "".join(checks)
              + f"    return {class_name}({', '.join(built)})\n" + readings)
    exec(compile(source, f"<robot_bus.protocol: {kind} codec>", "exec"), env)   # noqa: S102
    _CODEC_SOURCE[kind] = source
    _CODEC_ENV[kind] = env
    cls, encode, decode = env[class_name], env[f"encode_{func}"], env[f"decode_{func}"]
    cls.__module__ = encode.__module__ = decode.__module__ = __name__
    encode.__doc__ = (f"The {kind} payload (robot_bus.frames.LAYOUTS[{kind!r}]); a measurement "
                      f"is always sent (NaN or inf: the invalid marker, beyond the range: "
                      f"saturated), a command without an exact wire value is refused.")
    decode.__doc__ = f"A {kind} payload as a {class_name}; a malformed one is a ProtocolError."
    if measured:
        readings_of = env[f"readings_{func}"]
        readings_of.__module__ = __name__
        readings_of.__doc__ = (f"({names}) of a {kind} payload as decode_{func} gives them "
                               f"(NaN: the invalid marker), without its checks; for a sender's "
                               f"record of what it sent.")
    return cls, encode, decode


def codec_source(kind: str) -> str:
    """The Python source the codec of a compiled frame (STATUS, SENSORS, MOTOR_TORQUE) runs."""
    return _CODEC_SOURCE[kind]


Status, encode_status, decode_status = _compile_frame(
    "STATUS", "Status", "A joint's report of one cycle; the raw measurements as on the wire.")
SensorsFrame, encode_sensors, decode_sensors = _compile_frame(
    "SENSORS", "SensorsFrame", "The plant's reading of one axis for one cycle, raw as on the wire.")
MotorTorque, encode_motor_torque, decode_motor_torque = _compile_frame(
    "MOTOR_TORQUE", "MotorTorque", "A joint's motor torque command for one cycle, raw as on the wire.")
COMPILED_FRAMES = tuple(_CODEC_SOURCE)       # the kinds whose codec is the table's row


sensors_readings = _CODEC_ENV["SENSORS"]["readings_sensors"]


# --- NMT, heartbeat, EMCY -----------------------------------------------------------
_NMT = LAYOUTS["NMT"].struct


def encode_nmt(command: NmtCommand, node_id: int = 0) -> bytes:
    """node_id 0: every node."""
    return _NMT.pack(_member("NMT", "command", NmtCommand, command),
                     _integer("NMT", "node id", node_id, 0, NODE_ID_MAX, "0: every node"))


def decode_nmt(data) -> tuple[NmtCommand, int]:
    cmd, node = _NMT.unpack(_payload("NMT", data, NMT_LENGTH))
    return _enum(NmtCommand, "NMT", "command", cmd), node


def encode_heartbeat(state: NmtState) -> bytes:
    return bytes((_member("HEARTBEAT", "state", NmtState, state),))


def decode_heartbeat(data) -> NmtState:
    return _enum(NmtState, "HEARTBEAT", "state", _payload("HEARTBEAT", data, HEARTBEAT_LENGTH)[0])


# error code u16, error register u8, node state u8, cycle u16, detail u16
_EMCY = LAYOUTS["EMCY"].struct


@dataclass(frozen=True)
class Emergency:
    code: EmcyCode
    error_register: int
    node_state: int
    cycle16: int
    detail: int


def encode_emcy(code: EmcyCode, node_state: int, cycle: int, detail: int = 0) -> bytes:
    code_raw = _member("EMCY", "error code", EmcyCode, code)
    # error register (CiA 301 object 0x1001): bit0 generic, bit4 communication
    register = 0 if code_raw == EmcyCode.NO_ERROR else 0x01 | (0x10 if code_raw >> 12 == 8 else 0)
    return _EMCY.pack(code_raw, register, _integer("EMCY", "node state", node_state, 0, 0xFF),
                      _cycle("EMCY", cycle) & 0xFFFF,
                      _integer("EMCY", "detail", detail, 0, 0xFFFF))


def decode_emcy(data) -> Emergency:
    code, register, state, cyc, detail = _EMCY.unpack(_payload("EMCY", data, EMCY_LENGTH))
    return Emergency(_enum(EmcyCode, "EMCY", "error code", code), register, state, cyc, detail)


# --- SDO (expedited, CiA 301) -------------------------------------------------------
_SDO = LAYOUTS["SDO_REQUEST"].struct
# command specifier -> data size
_SIZE_OF = {**{cmd: size for size, cmd in SDO_DOWNLOAD.items()},
            **{cmd: size for size, cmd in SDO_UPLOAD.items()}}
# object types: struct code -> (name, integer limits or None for float32)
_SDO_TYPES = {"f": ("float32", None), "B": ("u8", (0, 0xFF)), "H": ("u16", (0, 0xFFFF)),
              "I": ("u32", (0, 0xFFFFFFFF)), "b": ("i8", (-0x80, 0x7F)),
              "h": ("i16", INT16), "i": ("i32", INT32)}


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

    def __post_init__(self):
        if not isinstance(self.kind, str) or self.kind not in _SDO_TYPES:
            raise FrameValueError(f"SDO object {self.name}: kind = {_shown(self.kind)} is not an "
                                  f"expedited type (accepted: {', '.join(_SDO_TYPES)})")
        _integer(f"SDO object {self.name}", "index", self.index, 0, 0xFFFF)
        _integer(f"SDO object {self.name}", "subindex", self.subindex, 0, 0xFF)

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
    SdoObject(0x2002, 1, "gains_inertia_min_kgm2", "f", "kg m^2", "rw",
              "staged: lowest link inertia the staged gains are for (scheduled gains); "
              "the commit checks stability from it, then forgets it (unwritten: the axis's "
              "own minimum)"),
    SdoObject(0x2002, 2, "gains_inertia_max_kgm2", "f", "kg m^2", "rw",
              "staged: highest link inertia the staged gains are for; as the minimum"),
    SdoObject(0x2010, 0, "control_mode", "B", "-", "rw",
              "1: state feedback (eq. 6), 2: PD (K_T = K_S = 0, for comparison)"),
    SdoObject(0x2020, 1, "motor_torque_limit_nm", "f", "N m", "rw",
              "|tau_m| limit, 0 < value <= the drive's rating"),
    SdoObject(0x2020, 2, "position_min_rad", "f", "rad", "rw", "lowest accepted q2d"),
    SdoObject(0x2020, 3, "position_max_rad", "f", "rad", "rw", "highest accepted q2d"),
    # the law's fixed parameters, as this joint runs them (its drive's, from the launch)
    SdoObject(0x2030, 1, "stiffness_nm_per_rad", "f", "N m/rad", "ro",
              "joint stiffness K: the torque terms of eq. (6) are K_T/K tau and K_S/K tau_dot"),
    SdoObject(0x2030, 2, "derivative_filter_s", "f", "s", "ro",
              "time constant T_f of the filtered derivatives q1_dot, tau_dot (eq. 7)"),
    SdoObject(0x2030, 3, "period_us", "I", "us", "ro", "sample period of the law (the cycle)"),
    SdoObject(0x2031, 1, "friction_coulomb_nm", "f", "N m", "ro",
              "friction compensation (eq. 4): Coulomb torque tau_C (0: off)"),
    SdoObject(0x2031, 2, "friction_torque_dependent", "f", "-", "ro",
              "friction compensation: load-dependent coefficient mu (times |tau|)"),
    SdoObject(0x2031, 3, "friction_viscous_nms_per_rad", "f", "N m s/rad", "ro",
              "friction compensation: viscous coefficient d1 (times q1_dot)"),
    SdoObject(0x2031, 4, "friction_velocity_band_rad_per_s", "f", "rad/s", "ro",
              "friction compensation: sign(q1_dot) is a ramp this wide, so it does not chatter"),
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
        return int.from_bytes(_payload("SDO abort code", self.data, 4), "little")


def _sdo_object(frame: str, obj) -> SdoObject:
    if not isinstance(obj, SdoObject):
        raise FrameValueError(f"{frame}: object = {_shown(obj)} is not an SdoObject "
                              f"(accepted: an entry of protocol.JOINT_OBJECTS)")
    return obj


def _float32_bytes(frame: str, field: str, unit: str, value) -> bytes:
    """``value`` as float32 bits; NaN, inf and values beyond float32 are refused."""
    unit = f" {unit}" if unit and unit != "-" else ""
    accepted = f"a finite number in -{FLOAT32_MAX:.8g}..+{FLOAT32_MAX:.8g}{unit}"
    x = _real(frame, field, value, accepted)
    if not math.isfinite(x):
        raise FrameValueError(f"{frame}: {field} = {_shown(value)}{unit} is not a finite number "
                              f"(accepted: {accepted})")
    try:
        return struct.pack("<f", x)
    except OverflowError:   # rounds beyond FLOAT32_MAX
        raise FrameValueError(f"{frame}: {field} = {_shown(value)}{unit} is outside the float32 "
                              f"range -{FLOAT32_MAX:.8g}..+{FLOAT32_MAX:.8g}") from None


def _pack_value(obj: SdoObject, value) -> bytes:
    type_name, limits = _SDO_TYPES[obj.kind]
    if limits is None:
        raw = _float32_bytes("SDO", obj.name, obj.unit, value)
    else:
        lo, hi = limits
        raw = struct.pack("<" + obj.kind, _integer("SDO", obj.name, value, lo, hi,
                                                   f"the {type_name} range"))
    return raw.ljust(4, b"\0")


def unpack_value(obj: SdoObject, data: bytes):
    """The value of ``obj`` in an SDO frame's data (its first ``obj.size`` of up to 4 bytes)."""
    obj = _sdo_object("SDO", obj)
    data = _bytes(f"SDO {obj.name}", data)
    if not obj.size <= len(data) <= 4:
        raise FrameLengthError(f"SDO {obj.name}: {len(data)} data bytes, expected "
                               f"{obj.size}..4")
    return struct.unpack("<" + obj.kind, data[:obj.size])[0]


def float32(value: float) -> float:
    """``value`` as the float32 the parameter service carries (which refuses NaN, inf and
    values beyond float32)."""
    return struct.unpack("<f", _float32_bytes("float32", "value", "", value))[0]


def encode_sdo_download(obj: SdoObject, value) -> bytes:
    obj = _sdo_object("SDO", obj)
    return _SDO.pack(SDO_DOWNLOAD[obj.size], obj.index, obj.subindex, _pack_value(obj, value))


def encode_sdo_upload_request(obj: SdoObject) -> bytes:
    obj = _sdo_object("SDO", obj)
    return _SDO.pack(SDO_UPLOAD_REQUEST, obj.index, obj.subindex, b"\0" * 4)


def encode_sdo_upload_response(obj: SdoObject, value) -> bytes:
    obj = _sdo_object("SDO", obj)
    return _SDO.pack(SDO_UPLOAD[obj.size], obj.index, obj.subindex, _pack_value(obj, value))


def encode_sdo_download_response(index: int, subindex: int) -> bytes:
    return _SDO.pack(SDO_DOWNLOAD_RESPONSE, _integer("SDO", "index", index, 0, 0xFFFF),
                     _integer("SDO", "subindex", subindex, 0, 0xFF), b"\0" * 4)


def encode_sdo_abort(index: int, subindex: int, code: int) -> bytes:
    return _SDO.pack(SDO_ABORT, _integer("SDO", "index", index, 0, 0xFFFF),
                     _integer("SDO", "subindex", subindex, 0, 0xFF),
                     _integer("SDO", "abort code", code, 0, 0xFFFFFFFF).to_bytes(4, "little"))


def decode_sdo(data) -> SdoFrame:
    cmd, index, sub, payload = _SDO.unpack(bytes(_payload("SDO", data, SDO_LENGTH)))
    if cmd not in _SIZE_OF and cmd not in (SDO_UPLOAD_REQUEST, SDO_DOWNLOAD_RESPONSE, SDO_ABORT):
        raise FrameValueError(f"SDO: command specifier 0x{cmd:02x} is not an expedited "
                              f"transfer (0x23/0x2b/0x2f, 0x40, 0x43/0x4b/0x4f, 0x60, 0x80)")
    return SdoFrame(cmd, index, sub, payload, _SIZE_OF.get(cmd))


def abort_name(code: int) -> str:
    code = _integer("abort_name", "code", code, 0, 0xFFFFFFFF)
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


_KINDS: dict[int, FrameKind] = {}     # classify's answers for the IDs it knows


def classify(arbitration_id: int) -> FrameKind:
    """What frame this COB-ID carries; ``UnknownFrameError`` if none."""
    if type(arbitration_id) is int:
        kind = _KINDS.get(arbitration_id)
        if kind is not None:
            return kind
        kind = _classify(arbitration_id)
        _KINDS[arbitration_id] = kind
        return kind
    return _classify(arbitration_id)


def _classify(arbitration_id) -> FrameKind:
    i = arbitration_id
    if type(i) is not int:
        if isinstance(i, bool) or not isinstance(i, numbers.Integral):
            raise UnknownFrameError(f"COB-ID {_shown(i)} is not an integer, so not a frame of "
                                    f"this protocol (docs/protocol.md lists them)")
        i = int(i)
    if not 0 <= i <= 0x7FF:
        raise UnknownFrameError(f"COB-ID {i:#x} is not an 11-bit identifier, so not a frame "
                                f"of this protocol (docs/protocol.md lists them)")
    entry = FRAMES.get(i)
    if entry is not None:
        layout, node_id = entry
        return FrameKind(layout.kind, layout.length, layout.fd, node_id)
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
