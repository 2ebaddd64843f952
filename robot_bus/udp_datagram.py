"""python-can's ``udp_multicast`` datagram, known in this one place: kernel-side
CAN ID filters and a fast path for the nodes' own frames.

**Filters.** On ``udp_multicast`` every socket joined to a group receives every
datagram of that group: without help, each of the nine nodes is woken, unpacks
and discards every frame of the bus (~30 per cycle).  SocketCAN avoids that
with its kernel filters; ``attach`` does the same for UDP with a classic BPF
socket filter (``SO_ATTACH_FILTER``) that reads the CAN ID out of python-can's
datagram and drops the frames a node did not subscribe to before they reach
its socket buffer.  The wire format does not change: a plain
``can.Bus(interface="udp_multicast")``, the monitor and the recorder open
their own sockets without a filter and still see every frame.

python-can packs a frame as a msgpack map whose first two entries are
``timestamp`` (a float64) and ``arbitration_id``, so the ID sits at a fixed
offset after a fixed prefix (``datagram_layout`` derives both from python-can's
own ``pack_message`` and checks them).  The filter is conservative: a datagram
whose prefix is not the expected one (another sender's packer, a hostile
datagram) passes to Python, which decodes and counts it as before; only
well-formed frames with an ID outside the node's set are dropped.

**Fast path.** ``FastUdpPort`` reads and writes the same datagrams on the
bus's socket without building a ``can.Message`` per frame: it packs exactly
the bytes ``pack_message`` packs (checked when the port is made; a cached head
and tail per kind of frame around the data) and accepts what it unpacks only
when it is a plain data frame python-can would accept.  A datagram laid out
exactly as ``pack_message`` lays it out is read by slicing, without a dict;
any other goes through msgpack, and what is not plain through python-can's
own ``unpack_message(check=True)``, which stays the judge of what is
undecodable.

It uses python-can's private parts (the bus's socket and send destination)
through ``robot_bus.compat``, for the versions named there; when it cannot (another version, another packing, a
kernel without socket filters) ``FilterUnavailable`` says why in one line and
the node runs through python-can as before.
"""
from __future__ import annotations

import ctypes
import functools
import socket
import struct
import time
from dataclasses import dataclass
from typing import Iterable

import can

from . import compat
from .errors import RobotBusError

SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
UDP_HEADER_BYTES = 8          # a UDP socket's filter sees the UDP header at offset 0
MAX_FILTER_IDS = 200          # jump offsets of classic BPF are 8 bits

# classic BPF opcodes (linux/filter.h)
BPF_LD_W_ABS, BPF_LD_H_ABS, BPF_LD_B_ABS = 0x20, 0x28, 0x30
BPF_LD_W_LEN = 0x80
BPF_JEQ_K, BPF_JGT_K, BPF_JGE_K = 0x15, 0x25, 0x35
BPF_RET_K = 0x06
BPF_JA = 0x05
ACCEPT, DROP = 0xFFFFFFFF, 0

# msgpack markers for the ID's encoding
MSGPACK_POSITIVE_FIXINT_MAX, MSGPACK_UINT8, MSGPACK_UINT16, MSGPACK_UINT32 = 0x7F, 0xCC, 0xCD, 0xCE


class FilterUnavailable(RobotBusError):
    """This python-can / kernel cannot take a kernel-side filter (the reason)."""


@dataclass(frozen=True)
class DatagramLayout:
    """Where python-can's datagram holds the CAN ID.

    ``prefix``: (offset, bytes) runs that every packed frame carries (the map
    header, the key names, the float64 marker); ``id_offset``: the byte where the
    ID's msgpack encoding starts.  Offsets are into the UDP payload.
    """

    prefix: tuple[tuple[int, bytes], ...]
    id_offset: int


def datagram_layout() -> DatagramLayout:
    """The layout, derived from python-can's own packer and checked on probes (once
    per process: every node socket asks).

    Raises FilterUnavailable when the packer does not put a fixed prefix before a
    plain msgpack unsigned integer ID.
    """
    if not compat.supported("python-can"):
        raise FilterUnavailable(f"python-can {can.__version__} is outside the versions whose "
                                f"udp_multicast datagram is known "
                                f"({compat.known_versions('python-can')})")
    return _derived_layout()


@functools.lru_cache(maxsize=1)
def _derived_layout() -> DatagramLayout:
    try:
        from can.interfaces.udp_multicast.utils import pack_message
    except ImportError as exc:
        raise FilterUnavailable(f"python-can's udp_multicast packer is missing ({exc})") from exc
    encodings = {0x05: bytes([0x05]), 0x7F: bytes([0x7F]), 0x80: bytes([MSGPACK_UINT8, 0x80]),
                 0x7FF: bytes([MSGPACK_UINT16, 0x07, 0xFF]),
                 0x1FFFFFFF: bytes([MSGPACK_UINT32, 0x1F, 0xFF, 0xFF, 0xFF])}
    packed = {}
    for can_id, timestamp in zip(encodings, (0.0, 1.5, 1e9, 12345.678, 7.0)):
        msg = can.Message(timestamp=timestamp, arbitration_id=can_id,
                          is_extended_id=can_id > 0x7FF, data=b"\x01")
        packed[can_id] = pack_message(msg)
    # the map header, then "timestamp": float64, then "arbitration_id": <the ID>
    first = packed[0x05]
    ts_key, id_key = b"\xa9timestamp\xcb", b"\xaearbitration_id"
    ts_at = first.find(ts_key) + len(ts_key)
    id_offset = first.find(id_key) + len(id_key)
    if first[0] & 0xF0 != 0x80 or ts_at != 1 + len(ts_key) or id_offset != ts_at + 8 + len(id_key):
        raise FilterUnavailable("python-can's datagram does not start with a map of timestamp "
                                "(float64) and arbitration_id")
    runs = ((0, first[:ts_at]), (ts_at + 8, first[ts_at + 8:id_offset]))
    for can_id, blob in packed.items():
        if any(blob[o:o + len(r)] != r for o, r in runs) or \
                blob[id_offset:id_offset + len(encodings[can_id])] != encodings[can_id]:
            raise FilterUnavailable("python-can's datagram puts the CAN ID at no fixed offset")
    return DatagramLayout(tuple(runs), id_offset)


def _instr(code: int, jt: int, jf: int, k: int) -> tuple[int, int, int, int]:
    return (code, jt, jf, k & 0xFFFFFFFF)


def build_program(can_ids: Iterable[int], layout: DatagramLayout) -> list[tuple[int, int, int, int]]:
    """Classic BPF: accept a datagram whose CAN ID is in ``can_ids``, or whose prefix
    is not python-can's (Python decides about those); drop the rest."""
    ids = sorted(set(int(i) for i in can_ids))
    if len(ids) > MAX_FILTER_IDS:
        raise FilterUnavailable(f"{len(ids)} IDs are more than one filter holds ({MAX_FILTER_IDS})")
    base = UDP_HEADER_BYTES
    # the ID decode block and the ID list follow; "accept" is the last instruction
    n_decode = 9
    n_tail = len(ids) + 2                         # the ID compares, drop, accept
    checks: list[tuple[int, int, int]] = []        # (load opcode, offset, expected value)
    for offset, run in layout.prefix:
        i = 0
        while i < len(run):
            n = 4 if len(run) - i >= 4 else 2 if len(run) - i >= 2 else 1
            op = {4: BPF_LD_W_ABS, 2: BPF_LD_H_ABS, 1: BPF_LD_B_ABS}[n]
            checks.append((op, base + offset + i, int.from_bytes(run[i:i + n], "big")))
            i += n
    prog: list[tuple[int, int, int, int]] = []
    # shorter than a frame with a 16-bit ID: not python-can's; Python counts it
    prog.append(_instr(BPF_LD_W_LEN, 0, 0, 0))
    prog.append(_instr(BPF_JGE_K, 0, 2 * len(checks) + n_decode + len(ids) + 2 - 1,
                       base + layout.id_offset + 3))
    for j, (op, off, value) in enumerate(checks):
        prog.append(_instr(op, 0, 0, off))
        to_accept = (len(checks) - j - 1) * 2 + n_decode + n_tail - 1
        prog.append(_instr(BPF_JEQ_K, 0, to_accept, value))
    id_at = base + layout.id_offset
    # each branch leaves the ID in A and jumps to the ID list
    decode = [
        _instr(BPF_LD_B_ABS, 0, 0, id_at),                                  # 0: the marker
        _instr(BPF_JGT_K, 0, 7, MSGPACK_POSITIVE_FIXINT_MAX),               # 1: <= 0x7F: the ID
        _instr(BPF_JEQ_K, 0, 2, MSGPACK_UINT8),                             # 2
        _instr(BPF_LD_B_ABS, 0, 0, id_at + 1),                              # 3
        _instr(BPF_JA, 0, 0, 4),                                            # 4: to the IDs
        _instr(BPF_JEQ_K, 0, 2, MSGPACK_UINT16),                            # 5
        _instr(BPF_LD_H_ABS, 0, 0, id_at + 1),                              # 6
        _instr(BPF_JA, 0, 0, 1),                                            # 7: to the IDs
        _instr(BPF_RET_K, 0, 0, ACCEPT),                                    # 8: uint32 or other: Python
    ]
    assert len(decode) == n_decode
    prog.extend(decode)
    for j, can_id in enumerate(ids):
        prog.append(_instr(BPF_JEQ_K, len(ids) - j, 0, can_id))           # hit: to accept
    prog.append(_instr(BPF_RET_K, 0, 0, DROP))
    prog.append(_instr(BPF_RET_K, 0, 0, ACCEPT))
    for code, jt, jf, _k in prog:
        if jt > 255 or jf > 255:
            raise FilterUnavailable("the filter's jumps do not fit classic BPF")
    return prog


def _socket_of(bus) -> socket.socket:
    try:
        return compat.udp_multicast_socket(bus)
    except compat.CompatError as exc:
        raise FilterUnavailable(str(exc)) from None


def attach_to_socket(sock: socket.socket, can_ids: Iterable[int],
                     layout: DatagramLayout | None = None) -> int:
    """Attach the filter for ``can_ids`` to a UDP socket; returns its length."""
    prog = build_program(can_ids, layout or datagram_layout())
    array = (ctypes.c_uint8 * (8 * len(prog)))()
    for i, (code, jt, jf, k) in enumerate(prog):
        struct.pack_into("HBBI", array, 8 * i, code, jt, jf, k)
    fprog = struct.pack("HL", len(prog), ctypes.addressof(array))
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError as exc:
        raise FilterUnavailable(f"the kernel refused the socket filter ({exc})") from exc
    return len(prog)


def attach(bus, can_ids: Iterable[int]) -> int:
    """Attach the kernel filter for ``can_ids`` to a python-can udp_multicast bus.

    Returns the program's length.  Raises FilterUnavailable (one-line reason) when
    this python-can or kernel cannot take it; the bus then works unfiltered."""
    return attach_to_socket(_socket_of(bus), can_ids)


def _send_destination(bus):
    try:
        return compat.udp_multicast_destination(bus)
    except compat.CompatError as exc:
        raise FilterUnavailable(str(exc)) from None


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
STAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size)    # recvmsg ancillary room for one stamp


def timespec_ns(data) -> int:
    """A struct timespec (SO_TIMESTAMPNS's ancillary data) as ns."""
    sec, nsec = _TIMESPEC.unpack_from(data)
    return sec * 1_000_000_000 + nsec


def stamp_ns(ancillary) -> int | None:
    """The SO_TIMESTAMPNS arrival time in recvmsg's ancillary data, CLOCK_REALTIME ns."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            return timespec_ns(data)
    return None


# what pack_message puts in every datagram, in its order
PACKED_KEYS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
               "is_error_frame", "channel", "dlc", "data", "is_fd", "bitrate_switch",
               "error_state_indicator")
MAX_TEMPLATES = 4096          # cached (ID, length, FD) heads and tails of packed frames


def _key(name: str) -> bytes:
    return bytes([0xA0 | len(name)]) + name.encode()   # msgpack fixstr


# A plain data frame as pack_message packs it (keys in PACKED_KEYS order, smallest
# encodings, channel None), read by slicing instead of building a dict: the bytes
# before the ID, between the ID and the DLC, and after the data.
_HEAD = bytes([0x80 | len(PACKED_KEYS)]) + _key("timestamp") + b"\xcb"
_HEAD_AND_TIME = len(_HEAD) + 8
_ID_KEY = _key("arbitration_id")
_FALSE, _TRUE, _NIL = b"\xc2", b"\xc3", b"\xc0"       # msgpack false, true, nil
_MIDDLE = (_key("is_extended_id") + _FALSE + _key("is_remote_frame") + _FALSE
           + _key("is_error_frame") + _FALSE + _key("channel") + _NIL + _key("dlc"))
_DATA_KEY_BIN8 = _key("data") + b"\xc4"


def _tail(fd: bytes, brs: bytes, esi: bytes) -> bytes:
    return (_key("is_fd") + fd + _key("bitrate_switch") + brs
            + _key("error_state_indicator") + esi)


# the tails a plain frame may have -> is_fd: FD with any BRS and ESI; classic with neither
_TAIL_FD = {_tail(_TRUE, brs, esi): True for brs in (_FALSE, _TRUE) for esi in (_FALSE, _TRUE)}
_TAIL_FD[_tail(_FALSE, _FALSE, _FALSE)] = False
_TAIL_LENGTH = len(_tail(_FALSE, _FALSE, _FALSE))
_SHORTEST = (_HEAD_AND_TIME + len(_ID_KEY) + 1 + len(_MIDDLE) + 1 + len(_DATA_KEY_BIN8) + 1
             + _TAIL_LENGTH)        # a one-byte ID and no data


def _canonical(raw: bytes):
    """(id, data, is_fd, True) of a plain data frame packed exactly as pack_message
    packs it, which FastUdpPort._plain would accept; None for anything else (the
    msgpack path decides those)."""
    at = _HEAD_AND_TIME + len(_ID_KEY)
    if len(raw) < _SHORTEST or raw[:len(_HEAD)] != _HEAD or raw[_HEAD_AND_TIME:at] != _ID_KEY:
        return None
    marker = raw[at]
    if marker <= MSGPACK_POSITIVE_FIXINT_MAX:
        can_id, at = marker, at + 1
    elif marker == MSGPACK_UINT8:
        can_id, at = raw[at + 1], at + 2
    elif marker == MSGPACK_UINT16:
        can_id, at = int.from_bytes(raw[at + 1:at + 3], "big"), at + 3
    else:
        return None
    end = at + len(_MIDDLE)
    if can_id >= 0x800 or raw[at:end] != _MIDDLE or len(raw) < end + len(_DATA_KEY_BIN8) + 2:
        return None                       # (a longer ID encoding moved the rest along)
    dlc = raw[end]
    at = end + 1 + len(_DATA_KEY_BIN8)
    if raw[end + 1:at] != _DATA_KEY_BIN8 or raw[at] != dlc or dlc > 64 \
            or len(raw) != at + 1 + dlc + _TAIL_LENGTH:
        return None
    is_fd = _TAIL_FD.get(raw[at + 1 + dlc:])
    if is_fd is None or (not is_fd and dlc > 8):
        return None
    return can_id, raw[at + 1:at + 1 + dlc], is_fd, True


class FastUdpPort:
    """One udp_multicast bus of a node, read and written on python-can's socket.

    ``receive()`` returns ``[(arbitration_id, data, is_standard_data_frame)]`` for every
    datagram queued (never blocks); ``receive(stamped=True)`` adds each one's arrival
    time, CLOCK_REALTIME ns from the kernel (python-can sets SO_TIMESTAMPNS on the
    socket; None where no stamp came).  Frames outside ``ids`` (None: all) are dropped as
    python-can's software filter drops them, FD frames on a classic bus as python-can
    drops them, and a datagram python-can cannot unpack counts in ``undecodable``.
    ``send(arbitration_id, data, fd)`` sends what ``bus.send(can.Message(...,
    is_extended_id=False, is_fd=fd, bitrate_switch=fd))`` would send.
    """

    def __init__(self, bus, *, fd: bool, ids=None):
        import msgpack
        from can.interfaces.udp_multicast.utils import pack_message, unpack_message
        datagram_layout()                               # the version and packing check
        self.bus, self.fd = bus, bool(fd)
        self.sock = _socket_of(bus)
        self.destination = _send_destination(bus)
        self.ids = None if ids is None else frozenset(ids)
        self.undecodable = 0
        self._packb, self._unpackb = msgpack.Packer(use_bin_type=True).pack, msgpack.unpackb
        self._unpack_message = unpack_message
        self._templates: dict[tuple[int, int, bool], tuple[bytes, bytes]] = {}
        for can_id, data, fd_frame in ((0x080, b"", False), (0x181, bytes(range(16)), True),
                                       (0x7FF, bytes(8), False), (0x200, bytes(range(48)), True)):
            msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
                              is_fd=fd_frame, bitrate_switch=fd_frame)
            if self.pack(can_id, data, fd_frame) != pack_message(msg):
                raise FilterUnavailable("python-can packs a frame into other bytes than this "
                                        "fast path would")

    def fileno(self) -> int:
        return self.sock.fileno()

    def pack(self, arbitration_id: int, data: bytes, fd: bool) -> bytes:
        """msgpack's bytes for the frame: a cached head and tail around the data (a
        node sends few kinds of frame), packed by msgpack the first time."""
        key = (arbitration_id, len(data), fd)
        around = self._templates.get(key)
        if around is None:
            around = self._template(arbitration_id, len(data), fd)
        return around[0] + data + around[1]

    def _template(self, arbitration_id: int, length: int, fd: bool) -> tuple[bytes, bytes]:
        if length > 64:              # msgpack would write a longer length field (bin16)
            raise can.CanOperationError(f"{length} data bytes are more than a CAN FD frame holds")
        packed = self._packb({"timestamp": 0.0, "arbitration_id": arbitration_id,
                              "is_extended_id": False, "is_remote_frame": False,
                              "is_error_frame": False, "channel": None, "dlc": length,
                              "data": bytes(length), "is_fd": fd, "bitrate_switch": fd,
                              "error_state_indicator": False})
        at = packed.index(_DATA_KEY_BIN8) + len(_DATA_KEY_BIN8) + 1   # after the length byte
        around = (packed[:at], packed[at + length:])
        if len(self._templates) < MAX_TEMPLATES:
            self._templates[(arbitration_id, length, fd)] = around
        return around

    def send(self, arbitration_id: int, data: bytes, fd: bool) -> None:
        if fd and not self.fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        packed = self.pack(arbitration_id, data, fd)
        try:
            sent = self.sock.sendto(packed, self.destination)
        except OSError as error:
            raise can.CanOperationError("failed to send via socket") from error
        if sent != len(packed):
            raise can.CanOperationError("not all data was sent")

    def receive(self, stamped: bool = False) -> list:
        out = []
        recv, recvmsg, unpackb, ids = self.sock.recv, self.sock.recvmsg, self._unpackb, self.ids
        while True:
            try:
                if stamped:
                    raw, ancillary, _flags, _address = recvmsg(65536, STAMP_SPACE,
                                                               socket.MSG_DONTWAIT)
                else:
                    raw = recv(65536, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return out
            frame = _canonical(raw)
            if frame is None:
                try:
                    d = unpackb(raw, raw=False)
                except Exception:      # noqa: BLE001 - whatever msgpack makes of noise
                    d = None
                frame = self._plain(d) if type(d) is dict else None
            if frame is None:
                frame = self._judged(raw)          # python-can decides
                if frame is None:
                    continue
            can_id, data, is_fd, standard = frame
            if is_fd and not self.fd:
                continue                           # python-can drops it on a classic bus
            if ids is not None and not (standard is not None and can_id in ids):
                continue                           # python-can's software filter
            if stamped:
                out.append((can_id, data, standard, stamp_ns(ancillary)))
            else:
                out.append((can_id, data, standard))

    @staticmethod
    def _plain(d: dict):
        """(id, data, is_fd, True) for a data frame python-can would accept as it is."""
        if len(d) != len(PACKED_KEYS):
            return None
        try:
            can_id, data, dlc = d["arbitration_id"], d["data"], d["dlc"]
            ext, rtr, err = d["is_extended_id"], d["is_remote_frame"], d["is_error_frame"]
            is_fd, brs, esi = d["is_fd"], d["bitrate_switch"], d["error_state_indicator"]
            d["timestamp"], d["channel"]
        except KeyError:
            return None
        if not (type(can_id) is int and 0 <= can_id < 0x800 and type(data) is bytes
                and type(dlc) is int and dlc == len(data) and ext is False and rtr is False
                and err is False and type(is_fd) is bool and type(brs) is bool
                and type(esi) is bool):
            return None
        if is_fd:
            if len(data) > 64:
                return None
        elif len(data) > 8 or brs or esi:
            return None
        return can_id, data, is_fd, True

    def _judged(self, raw: bytes):
        """python-can's own verdict on an unusual datagram: (id, data, is_fd, standard data
        frame?) with None for 'extended' (it never matches a filter), or None if it cannot
        be unpacked (counted)."""
        try:
            msg = self._unpack_message(raw, replace={"timestamp": time.time()}, check=True)
        except Exception:      # noqa: BLE001 - python-can raises CanOperationError for these
            self.undecodable += 1
            return None
        standard = not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)
        return (msg.arbitration_id, bytes(msg.data), msg.is_fd,
                None if msg.is_extended_id else standard)
