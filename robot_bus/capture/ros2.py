"""ROS 2 message types of a capture, and a fast CDR codec for the raw frames.

Raw frames use the types ros2_socketcan publishes, so Foxglove and rosbag2
tooling open a capture as they would a recording of ``ros2_socketcan``:

- classic frames: ``can_msgs/msg/Frame`` on ``/<channel>/from_can_bus``
- CAN FD frames: ``ros2_socketcan_msgs/msg/FdFrame`` on ``/<channel>/from_can_bus_fd``

Read back, the topic's namespace names the channel; captures ros2_socketcan
made in the default namespace (``/from_can_bus``, ``frame_id: "can"``) take the
channel from ``header.frame_id`` (``parse_raw_topic``).

Frames the capturing process sent itself (``is_rx`` False: a replay that
records what it plays) go to ``/<channel>/to_can_bus[_fd]``, ros2_socketcan's
topics for frames sent to the bus; direction is kept by topic.  Those types have
no field for the FD flags, so ``header.frame_id`` carries the channel name
followed by space-separated flag tokens: ``"vcan0"``, ``"vcan0 brs"``,
``"vcan0 brs esi"``.  ``header.stamp``, the MCAP ``log_time`` and
``publish_time`` are all the receive time in ns.

Encoding the raw frames goes through precompiled ``struct`` layouts (the
recorder writes tens of thousands per second); the tests check every byte
against mcap_ros2's own serializer, and everything else (decoded channels) is
encoded by mcap_ros2 itself.
"""
from __future__ import annotations

import struct
from functools import lru_cache

from .frames import CaptureError, CapturedFrame, extra_dlc

CDR_LE = b"\x00\x01\x00\x00"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
SEPARATOR = "=" * 80 + "\n"

_HEADER_DEPS = ("MSG: std_msgs/Header\n"
                "builtin_interfaces/Time stamp\n"
                "string frame_id\n" + SEPARATOR +
                "MSG: builtin_interfaces/Time\n"
                "int32 sec\n"
                "uint32 nanosec\n")

FRAME_TYPE = "can_msgs/msg/Frame"
FRAME_SCHEMA = ("std_msgs/Header header\n"
                "uint32 id\n"
                "bool is_rtr\n"
                "bool is_extended\n"
                "bool is_error\n"
                "uint8 dlc\n"
                "uint8[8] data\n" + SEPARATOR + _HEADER_DEPS)

FD_FRAME_TYPE = "ros2_socketcan_msgs/msg/FdFrame"
FD_FRAME_SCHEMA = ("std_msgs/Header header\n"
                   "uint32 id\n"
                   "bool is_extended\n"
                   "bool is_error\n"
                   "uint8 len\n"
                   "uint8[<=64] data\n" + SEPARATOR + _HEADER_DEPS)

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
JOINT_STATE_SCHEMA = ("std_msgs/Header header\n"
                      "string[] name\n"
                      "float64[] position\n"
                      "float64[] velocity\n"
                      "float64[] effort\n" + SEPARATOR + _HEADER_DEPS)

SET_POINTS_TYPE = "robot_emu_msgs/msg/SetPoints"
SET_POINTS_SCHEMA = ("# The robot controller's COMMAND of one cycle, decoded\n"
                     "std_msgs/Header header\n"
                     "uint32 cycle\n"
                     "string mode\n"
                     "uint8 enable_mask\n"
                     "float64[] q2d_rad\n"
                     "float64[] gravity_nm\n"
                     "float64[] q2d_dot_rad_per_s\n" + SEPARATOR + _HEADER_DEPS)

BUS_CYCLE_STATS_TYPE = "robot_emu_msgs/msg/BusCycleStats"
BUS_CYCLE_STATS_SCHEMA = ("# Frames seen on one bus in one cycle (robot_bus.capture.decoded)\n"
                          "std_msgs/Header header\n"
                          "string channel\n"
                          "uint32 cycle\n"
                          "uint32 frames              # arrived in the cycle's window, any kind\n"
                          "uint32 payload_bytes\n"
                          "float64 bus_time_us        # worst-case wire time of those frames\n"
                          "float64 period_us          # nominal cycle period\n"
                          "float64 load               # bus_time_us / period_us\n"
                          "float64 measured_period_us # to the next cycle's start (NaN: last)\n"
                          "uint32 expected_frames     # cyclic frames per cycle on this bus\n"
                          "uint32 missing_frames      # expected ones this cycle lacks\n"
                          "uint32 undecodable_frames\n"
                          "uint32 late_frames         # of this cycle, arrived in the next one\n"
                          "uint32 stale_frames        # repeated, or of a cycle already emitted\n"
                          + SEPARATOR + _HEADER_DEPS)

RECORDER_STATS_TYPE = "robot_emu_msgs/msg/RecorderStats"
RECORDER_STATS_SCHEMA = ("# The recorder's counters, once a second and at the end\n"
                         "std_msgs/Header header\n"
                         "string channel\n"
                         "uint64 frames\n"
                         "uint64 interface_drops\n"
                         "uint64 rejected\n" + SEPARATOR + _HEADER_DEPS)

DECODED_SCHEMAS = {
    JOINT_STATE_TYPE: JOINT_STATE_SCHEMA,
    SET_POINTS_TYPE: SET_POINTS_SCHEMA,
    BUS_CYCLE_STATS_TYPE: BUS_CYCLE_STATS_SCHEMA,
    RECORDER_STATS_TYPE: RECORDER_STATS_SCHEMA,
}

FLAG_TOKENS = ("brs", "esi")


def raw_topic(channel: str, is_fd: bool, is_rx: bool = True) -> str:
    direction = "from_can_bus" if is_rx else "to_can_bus"
    return f"/{channel}/{direction}{'_fd' if is_fd else ''}"


def raw_channel_of(frame: CapturedFrame) -> tuple[str, str, str]:
    """(topic, type name, schema text) a raw frame is written on, in a capture or live."""
    topic = raw_topic(frame.channel, frame.is_fd, frame.is_rx)
    if frame.is_fd:
        return topic, FD_FRAME_TYPE, FD_FRAME_SCHEMA
    return topic, FRAME_TYPE, FRAME_SCHEMA


def parse_raw_topic(topic: str) -> tuple[str, bool, bool] | None:
    """(channel, is_fd, is_rx) of a raw-frame topic, None for any other topic.

    The channel is the topic's namespace (``/vcan0/from_can_bus``: vcan0;
    ``/robot/can1/from_can_bus_fd``: robot/can1), as ros2_socketcan is launched
    once per bus in a namespace of its own; "" for a topic in the default
    namespace (``/from_can_bus``), whose frames take their channel from
    ``header.frame_id`` (``CHANNEL_FOR_EMPTY_FRAME_ID`` if that is empty)."""
    parts = (topic[1:] if topic.startswith("/") else topic).split("/")
    if not all(parts):
        return None
    channel, leaf = "/".join(parts[:-1]), parts[-1]
    is_fd = leaf.endswith("_fd")
    base = leaf[:-3] if is_fd else leaf
    if base not in ("from_can_bus", "to_can_bus"):
        return None
    return channel, is_fd, base == "from_can_bus"


#: the channel of a frame on a default-namespace topic whose frame_id is empty
CHANNEL_FOR_EMPTY_FRAME_ID = "can"


def frame_id_for(channel: str, bitrate_switch: bool, error_state_indicator: bool) -> str:
    tokens = [channel]
    if bitrate_switch:
        tokens.append("brs")
    if error_state_indicator:
        tokens.append("esi")
    return " ".join(tokens)


def parse_frame_id(frame_id: str) -> tuple[str, bool, bool]:
    """(channel, brs, esi) from ``header.frame_id``."""
    channel, *tokens = frame_id.split(" ") if frame_id else ("",)
    unknown = set(tokens) - set(FLAG_TOKENS)
    if unknown:
        raise CaptureError(f"frame_id {frame_id!r}: unknown flag tokens {sorted(unknown)}; "
                           f"known: {', '.join(FLAG_TOKENS)}")
    return channel, "brs" in tokens, "esi" in tokens


@lru_cache(maxsize=256)
def _prefix(frame_id: str) -> tuple[bytes, int]:
    """CDR bytes of the frame_id string (length, chars, NUL, padding to 4)."""
    raw = frame_id.encode() + b"\x00"
    pad = (-(8 + 4 + len(raw))) % 4
    return struct.pack("<I", len(raw)) + raw + b"\x00" * pad, pad


_TIME = struct.Struct("<4siI")
_CLASSIC_TAIL = struct.Struct("<I???B8s")        # id, rtr, ext, err, dlc, data[8]


def encode_frame(frame: CapturedFrame) -> bytes:
    """CDR payload of ``frame`` as can_msgs/msg/Frame or ros2_socketcan_msgs/msg/FdFrame."""
    t = frame.time_ns
    fid, _ = _prefix(frame_id_for(frame.channel, frame.bitrate_switch,
                                  frame.error_state_indicator))
    data = frame.data
    try:
        head = _TIME.pack(CDR_LE, t // 1_000_000_000, t % 1_000_000_000)
        if frame.is_fd:
            return (head + fid + _FD_BODY.pack(frame.arbitration_id, frame.is_extended,
                                               frame.is_error, len(data), len(data)) + data)
        dlc = len(data) if frame.dlc is None else frame.dlc
        return head + fid + _CLASSIC_TAIL.pack(frame.arbitration_id, frame.is_remote,
                                               frame.is_extended, frame.is_error, dlc, data)
    except struct.error as exc:
        raise CaptureError(f"{frame.describe()}: does not fit a ROS 2 CAN message ({exc}; "
                           f"time 0..2**31 s, id < 2**32, data <= 64 bytes)") from exc


# id u32 | is_extended | is_error | len u8 | 1 pad byte (sequence length aligns to 4) | u32 n
_FD_BODY = struct.Struct("<I??BxI")


def decode_frame(payload: bytes, *, is_fd: bool, is_rx: bool = True,
                 log_time_ns: int | None = None) -> CapturedFrame:
    """The inverse of ``encode_frame`` (also reads what other ROS 2 tools write)."""
    try:
        if payload[:2] != b"\x00\x01":
            raise CaptureError(f"CDR payload starts with {payload[:4].hex()}, expected "
                               f"little-endian CDR 00010000")
        _, sec, nsec = _TIME.unpack_from(payload, 0)
        (n,) = struct.unpack_from("<I", payload, 12)
        try:
            frame_id = payload[16:16 + n - 1].decode()
        except UnicodeDecodeError as exc:
            raise CaptureError(f"header.frame_id is not UTF-8 ({exc})") from exc
        offset = 16 + n
        offset += (-(offset - 4)) % 4
        channel, brs, esi = parse_frame_id(frame_id)
        time_ns = sec * 1_000_000_000 + nsec if log_time_ns is None else log_time_ns
        if is_fd:
            ident, ext, err, length, count = _FD_BODY.unpack_from(payload, offset)
            start = offset + _FD_BODY.size
            data = payload[start:start + count]
            if len(data) != count or length != count:
                raise CaptureError(f"FdFrame: len {length}, {count} data bytes declared, "
                                   f"{len(data)} present")
            return CapturedFrame(time_ns, channel, ident, bytes(data), True, ext, brs, esi, err,
                                 False, is_rx)
        ident, rtr, ext, err, dlc, data8 = _CLASSIC_TAIL.unpack_from(payload, offset)
        if dlc > 15:
            raise CaptureError(f"Frame: dlc {dlc} > 15")
        # dlc: a remote frame's requested length; 9..15 a raw DLC of 8 data bytes
        data = b"" if rtr else bytes(data8[:min(dlc, 8)])
        return CapturedFrame(time_ns, channel, ident, data, False, ext, False, False, err, rtr,
                             is_rx, extra_dlc(dlc, len(data), False, rtr))
    except struct.error as exc:
        raise CaptureError(f"truncated CAN frame message ({len(payload)} bytes): {exc}") from exc


@lru_cache(maxsize=None)
def encoder_for(type_name: str):
    """A CDR encoder for one of DECODED_SCHEMAS (dicts in, bytes out).

    The decoded channels are written once per cycle and bus, so mcap_ros2's
    serializer (30-60 us a message) would cost the recorder more than the raw
    frames do: flat schemas get ``FlatEncoder`` (struct layouts, byte for byte
    mcap_ros2's output, tests/test_capture_decoded.py), anything else mcap_ros2's.
    """
    fast = FlatEncoder.compile(type_name, DECODED_SCHEMAS[type_name])
    return fast if fast is not None else _mcap_ros2_encoder(type_name, DECODED_SCHEMAS[type_name])


@lru_cache(maxsize=None)
def _mcap_ros2_encoder(type_name: str, schema_text: str):
    from ..compat import ros2_serializer
    return ros2_serializer(type_name, schema_text)


# primitive type -> (struct code, size = CDR alignment)
_PRIMITIVES = {"bool": ("?", 1), "byte": ("B", 1), "char": ("B", 1), "uint8": ("B", 1),
               "int8": ("b", 1), "uint16": ("H", 2), "int16": ("h", 2), "uint32": ("I", 4),
               "int32": ("i", 4), "uint64": ("Q", 8), "int64": ("q", 8), "float32": ("f", 4),
               "float64": ("d", 8)}
_HEADER_FIELDS = (("header.stamp.sec", "int32"), ("header.stamp.nanosec", "uint32"),
                  ("header.frame_id", "string"))
_PRIM, _STR, _PRIM_SEQ, _STR_SEQ = range(4)


class FlatEncoder:
    """CDR (little endian) of a message whose fields are primitives, strings,
    unbounded sequences of those, and std_msgs/Header: one ``struct`` layout
    per combination of string and sequence lengths (cached).  A message that
    does not fit the fast path (a missing field, which mcap_ros2 fills with
    its default; a value of another type; an object instead of a dict) goes
    to mcap_ros2's serializer, so the result is always mcap_ros2's."""

    def __init__(self, type_name: str, schema_text: str, plan):
        self.type_name, self.schema_text = type_name, schema_text
        self.plan = plan          # [(path tuple, kind, struct code, size)]
        self._layouts: dict[tuple, struct.Struct] = {}
        self._strings: dict[str, bytes] = {}
        self._sequences: dict[tuple, tuple] = {}
        self._fast = self._generate()

    @classmethod
    def compile(cls, type_name: str, schema_text: str) -> "FlatEncoder | None":
        """None if the schema has anything else (nested types, arrays, constants)."""
        main = schema_text.split(SEPARATOR, 1)[0]
        plan = []
        for line in main.splitlines():
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) != 2 or "=" in line:
                return None
            field_type, name = parts
            if field_type in ("std_msgs/Header", "Header") and name == "header":
                fields = _HEADER_FIELDS
            else:
                fields = ((name, field_type),)
            for field_name, t in fields:
                path = tuple(field_name.split("."))
                seq = t.endswith("[]")
                base = t[:-2] if seq else t
                if base == "string":
                    plan.append((path, _STR_SEQ if seq else _STR, "", 4))
                elif base in _PRIMITIVES:
                    code, size = _PRIMITIVES[base]
                    plan.append((path, _PRIM_SEQ if seq else _PRIM, code, size))
                else:
                    return None
        return cls(type_name, schema_text, plan)

    def _layout(self, key: tuple) -> struct.Struct:
        fmt, offset, lengths = ["<4s"], 0, iter(key)

        def align(size):
            nonlocal offset
            pad = (-offset) % size
            if pad:
                fmt.append(f"{pad}x")
            offset += pad

        for _path, kind, code, size in self.plan:
            if kind == _PRIM:
                align(size)
                fmt.append(code)
                offset += size
            elif kind == _STR:
                n = next(lengths)
                align(4)
                fmt.append(f"I{n}s")
                offset += 4 + n
            elif kind == _PRIM_SEQ:
                n = next(lengths)
                align(4)
                fmt.append("I")
                offset += 4
                if n:
                    align(size)
                    fmt.append(f"{n}{code}")
                    offset += n * size
            else:
                count = next(lengths)
                align(4)
                fmt.append("I")
                offset += 4
                for _ in range(count):
                    n = next(lengths)
                    align(4)
                    fmt.append(f"I{n}s")
                    offset += 4 + n
        layout = struct.Struct("".join(fmt))
        if len(self._layouts) > 1024:       # lengths vary little; never grow without bound
            self._layouts.clear()          # (cleared in place: _fast holds this dict)
        self._layouts[key] = layout
        return layout

    def _string(self, text: str) -> bytes:
        b = text.encode() + b"\x00"
        if len(self._strings) < 4096:       # names, frame ids, modes: a handful
            self._strings[text] = b
        return b

    def _sequence(self, texts) -> tuple[tuple, tuple]:
        encoded = [self._strings.get(x) or self._string(x) for x in texts]
        value = ((len(encoded), *[len(b) for b in encoded]),
                 (len(encoded), *[y for b in encoded for y in (len(b), b)]))
        if len(self._sequences) < 256:      # joint names: one or two
            self._sequences[tuple(texts)] = value
        return value

    def _generate(self):
        """Straight-line Python for this plan (no per-field dispatch at run time)."""
        lines, key, args = [], [], ["CDR_LE"]
        for i, (path, kind, _code, _size) in enumerate(self.plan):
            ref = "m" + "".join(f"[{name!r}]" for name in path)
            if kind == _PRIM:
                args.append(ref)
            elif kind == _PRIM_SEQ:
                lines.append(f"    v{i} = {ref}")
                key.append(f"len(v{i})")
                args += [f"len(v{i})", f"*v{i}"]
            elif kind == _STR:
                lines.append(f"    v{i} = {ref}")
                lines.append(f"    b{i} = strings.get(v{i}) or string(v{i})")
                key.append(f"len(b{i})")
                args += [f"len(b{i})", f"b{i}"]
            else:   # (key part, pack arguments) of the whole sequence, cached
                lines.append(f"    v{i} = {ref}")
                lines.append(f"    t{i} = sequences.get(tuple(v{i})) or sequence(v{i})")
                key.append(f"*t{i}[0]")
                args.append(f"*t{i}[1]")
        src = ("def fast(m):\n" + "\n".join(lines) + "\n"
               f"    key = ({', '.join(key)}{',' if len(key) == 1 else ''})\n"
               "    layout = layouts.get(key) or make_layout(key)\n"
               f"    return layout.pack({', '.join(args)})\n")
        scope = {"CDR_LE": CDR_LE, "strings": self._strings, "string": self._string,
                 "sequences": self._sequences, "sequence": self._sequence,
                 "layouts": self._layouts, "make_layout": self._layout}
        exec(compile(src, f"<FlatEncoder {self.type_name}>", "exec"), scope)
        return scope["fast"]

    def __call__(self, message) -> bytes:
        try:
            return self._fast(message)
        except (KeyError, TypeError, AttributeError, struct.error):
            return _mcap_ros2_encoder(self.type_name, self.schema_text)(message)


@lru_cache(maxsize=None)
def decoder_for(type_name: str, schema_text: str):
    from ..compat import ros2_deserializer
    return ros2_deserializer(type_name, schema_text)


def _schema_errors() -> tuple:
    # what mcap_ros2's schema parser (its vendored rosidl_adapter.parser) raises for
    # text that is no message definition, seen by mutating this module's schemas
    from mcap_ros2._vendor.rosidl_adapter.parser import InvalidSpecification, InvalidValue
    return (InvalidSpecification, InvalidValue, ValueError, TypeError, NameError, IndexError,
            NotImplementedError)


def schema_decoder(type_name: str, schema_data: bytes, where: str):
    """mcap_ros2's decoder for a ros2msg schema from a file; CaptureError if it does
    not parse.  The parser prints its complaints to stderr: they go into the error."""
    import contextlib
    import io
    printed = io.StringIO()
    try:
        text = schema_data.decode()
        with contextlib.redirect_stderr(printed):
            return decoder_for(type_name, text)
    except UnicodeDecodeError as exc:
        raise CaptureError(f"{where}: the schema text is not UTF-8 ({exc})") from exc
    except _schema_errors() as exc:
        said = " ".join(printed.getvalue().split())
        raise CaptureError(f"{where}: not a ROS 2 message definition ({type(exc).__name__}: "
                           f"{exc}{'; ' + said if said else ''})") from exc


def decode_message(decode, payload: bytes, where: str):
    """``decode(payload)`` with mcap_ros2's CDR reader's errors (a short buffer, a
    seek outside it, a string that is not UTF-8, no definition for a field's type)
    as one CaptureError."""
    try:
        return decode(payload)
    except (struct.error, ValueError, RuntimeError) as exc:
        raise CaptureError(f"{where}: not CDR of its schema ({type(exc).__name__}: "
                           f"{exc})") from exc


def header(time_ns: int, frame_id: str = "") -> dict:
    return {"stamp": {"sec": time_ns // 1_000_000_000, "nanosec": time_ns % 1_000_000_000},
            "frame_id": frame_id}
