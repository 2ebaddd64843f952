"""One captured CAN frame, independent of file format and transport.

``time_ns`` is an integer: the kernel's receive timestamp where the interface
gives one (SocketCAN ``SO_TIMESTAMPNS``), else the receiver's clock.  python-can
keeps time as float seconds (about 0.24 us resolution today), so conversions
to and from ``can.Message`` round to the nearest nanosecond.
"""
from __future__ import annotations

from typing import NamedTuple

import can

from ..protocol import RobotBusError

#: CAN FD data lengths (DLC 9..15 -> 12..64 bytes)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


#: SocketCAN's error classes (linux/can/error.h): the bits of an error frame's ID
ERROR_CLASSES = ((0x001, "TX timeout"), (0x002, "lost arbitration"),
                 (0x004, "controller problem"), (0x008, "protocol violation"),
                 (0x010, "transceiver status"), (0x020, "no ACK"), (0x040, "bus off"),
                 (0x080, "bus error"), (0x100, "restarted"), (0x200, "error counters"))


def error_classes(bits: int) -> str:
    """An error frame's class bits in words: "controller problem, bus error"."""
    names = [name for bit, name in ERROR_CLASSES if bits & bit]
    rest = bits & ~sum(bit for bit, _ in ERROR_CLASSES)
    if rest:
        names.append(f"unknown class 0x{rest:x}")
    return ", ".join(names) or "no class bits"


class CaptureError(RobotBusError):
    """A capture that cannot be read, written or replayed as asked."""


class CapturedFrame(NamedTuple):
    time_ns: int             # receive time, ns since the Unix epoch
    channel: str             # capture channel name: "vcan0", "robot_bus", ...
    arbitration_id: int
    data: bytes
    is_fd: bool = False
    is_extended: bool = False
    bitrate_switch: bool = False
    error_state_indicator: bool = False
    is_error: bool = False
    is_remote: bool = False
    is_rx: bool = True       # False: sent by the capturing process itself (ros2_socketcan "to_can_bus")
    # the DLC where the data's length does not tell it: a remote frame's requested
    # length (1..8, or a raw DLC 9..15), a classic frame's raw DLC 9..15 (8 data
    # bytes); None: len(data)
    dlc: int | None = None

    @classmethod
    def from_message(cls, msg: can.Message, channel: str | None = None,
                     time_ns: int | None = None) -> "CapturedFrame":
        if time_ns is None:
            time_ns = round(msg.timestamp * 1e9)
        ch = channel if channel is not None else (str(msg.channel) if msg.channel is not None else "can0")
        data = bytes(msg.data) if msg.data is not None else b""
        if msg.is_remote_frame:
            data = b""
        return cls(int(time_ns), ch, msg.arbitration_id, data, bool(msg.is_fd),
                   bool(msg.is_extended_id), bool(msg.bitrate_switch),
                   bool(msg.error_state_indicator), bool(msg.is_error_frame),
                   bool(msg.is_remote_frame), bool(msg.is_rx),
                   extra_dlc(msg.dlc, len(data), bool(msg.is_fd), bool(msg.is_remote_frame)))

    def to_message(self, channel: str | None = None) -> can.Message:
        dlc = self.dlc
        if dlc is None and self.is_remote:
            dlc = 0
        return can.Message(timestamp=self.time_ns / 1e9, arbitration_id=self.arbitration_id,
                           is_extended_id=self.is_extended, is_remote_frame=self.is_remote,
                           is_error_frame=self.is_error, channel=channel or self.channel,
                           dlc=dlc, data=self.data, is_fd=self.is_fd,
                           bitrate_switch=self.bitrate_switch,
                           error_state_indicator=self.error_state_indicator, is_rx=self.is_rx,
                           check=False)

    def describe(self) -> str:
        ident = f"{self.arbitration_id:08X}" if self.is_extended else f"{self.arbitration_id:03X}"
        sep = "##" if self.is_fd else "#"
        body = ("R" + (f"{self.dlc:X}" if self.dlc else "") if self.is_remote
                else self.data.hex().upper() + (f"_{self.dlc:X}" if self.dlc else ""))
        return f"({self.time_ns / 1e9:.6f}) {self.channel} {ident}{sep}{body}"


def extra_dlc(dlc: int | None, length: int, is_fd: bool, is_remote: bool) -> int | None:
    """A frame's ``dlc`` field (CapturedFrame.dlc) from a DLC a reader or a socket gave:
    kept where the data's length does not say it, else None."""
    if dlc is None or is_fd:
        return None
    if is_remote:
        return dlc if 0 < dlc <= 15 else None
    return dlc if length == 8 and 8 < dlc <= 15 else None


def check_frame(frame: CapturedFrame) -> None:
    """Refuse a frame no CAN controller could send (wrong length for its kind)."""
    n = len(frame.data)
    if frame.is_fd:
        if n not in FD_LENGTHS:
            raise CaptureError(f"{frame.describe()}: a CAN FD frame carries one of "
                               f"{FD_LENGTHS} bytes, not {n}")
    elif n > 8:
        raise CaptureError(f"{frame.describe()}: a classic CAN frame carries at most 8 bytes, "
                           f"not {n}")
    if frame.dlc is not None and (extra_dlc(frame.dlc, n, frame.is_fd, frame.is_remote)
                                  != frame.dlc or (frame.is_remote and n)):
        raise CaptureError(f"{frame.describe()}: DLC {frame.dlc} is neither a classic remote "
                           f"frame's DLC (1..15, no data) nor a raw DLC 9..15 of 8 data bytes")
    if frame.is_fd and frame.is_remote:
        raise CaptureError(f"{frame.describe()}: CAN FD has no remote frames")
    limit = 0x1FFFFFFF if frame.is_extended or frame.is_error else 0x7FF
    if not 0 <= frame.arbitration_id <= limit:
        raise CaptureError(f"{frame.describe()}: identifier {frame.arbitration_id:#x} does not "
                           f"fit {'29' if frame.is_extended else '11'} bits")
