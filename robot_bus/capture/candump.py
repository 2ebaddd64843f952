"""candump ``-L`` logs, read and written as can-utils' own ``lib.c`` spells a frame.

python-can's ``CanutilsLogReader`` / ``Writer`` (4.6) change some frames
without a word, so ``.log`` goes through this module instead:

- an error frame of any class but bus-error (``20000004#...``, controller
  problem) is read as an extended *data* frame with ID 0x4; a bus-error frame
  loses its channel, data and class bits, and is written back as
  ``20000080#`` with no data, which ``canplayer`` refuses;
- the DLC of a remote frame (``123#R5``) is written as ``123#R``;
- a raw classic DLC above 8 (``123#1122334455667788_D``) and CAN FD's FDF
  flag digit stop the reader.

The grammar (``lib.c``'s ``parse_canframe`` and ``snprintf_canframe``)::

    (seconds.micros) channel frame [R|T]
    frame:  ID#DATA        classic: ID 3 hex digits (11 bit) or 8 (29 bit)
            ID#R[L][_D]    remote, L the requested length 0..8, D a raw DLC 9..F
            ID#DATA_D      8 data bytes with a raw DLC 9..F
            ID##F DATA     CAN FD, F the flags digit (1 BRS, 2 ESI, 4 FDF)
            2xxxxxxx#DATA  error frame: CAN_ERR_FLAG in the 8-digit ID, the
                           class bits below it, 8 data bytes of detail

DATA is hex byte pairs, optionally separated by ``.``.  The trailing ``R`` /
``T`` (received / sent) is python-can's addition; canplayer ignores it.  An
error frame becomes ``can.Message(is_error_frame=True, arbitration_id=<class
bits>, data=<its 8 bytes>)``; a remote frame's length is ``Message.dlc``, as
is a raw DLC (with 8 data bytes).  Lines that are no frame are counted in
``CandumpReader.unreadable`` (with the first one's text) and skipped.
"""
from __future__ import annotations

from collections import Counter

import can

from .frames import CaptureError

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_ERR_MASK = 0x1FFFFFFF
CANFD_BRS, CANFD_ESI, CANFD_FDF = 0x01, 0x02, 0x04
CAN_MAX_DLEN, CANFD_MAX_DLEN = 8, 64


class LineError(CaptureError):
    """A line that is no candump frame (the reason is the text)."""


def _hex_bytes(text: str, limit: int) -> bytes:
    digits = text.replace(".", "")
    if len(digits) % 2:
        raise LineError(f"odd number of hex digits in {text!r}")
    try:
        data = bytes.fromhex(digits)
    except ValueError:
        raise LineError(f"{text!r} is not hex byte pairs") from None
    if len(data) > limit:
        raise LineError(f"{len(data)} data bytes, at most {limit}")
    return data


def parse_frame(text: str) -> dict:
    """One candump frame (``123#1122``) -> can.Message keyword arguments."""
    ident, sep, rest = text.partition("#")
    if not sep:
        raise LineError(f"no '#' in {text!r}")
    try:
        can_id = int(ident, 16)
    except ValueError:
        raise LineError(f"identifier {ident!r} is not hex") from None
    if len(ident) == 3:
        extended, error = False, False
    elif len(ident) == 8:
        error = bool(can_id & CAN_ERR_FLAG)
        extended = not error
        if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG):
            raise LineError(f"identifier {ident} has flag bits above the 29-bit ID")
    else:
        raise LineError(f"identifier {ident!r}: 3 hex digits (11 bit) or 8 (29 bit)")
    args = {"arbitration_id": can_id & (CAN_ERR_MASK if error or extended else 0x7FF),
            "is_extended_id": extended, "is_error_frame": error}
    if rest.startswith("#"):                       # CAN FD
        if error:
            raise LineError("an error frame is a classic frame (ID#DATA)")
        if len(rest) < 2:
            raise LineError(f"{text!r}: CAN FD needs a flags digit after '##'")
        try:
            flags = int(rest[1], 16)
        except ValueError:
            raise LineError(f"CAN FD flags digit {rest[1]!r} is not hex") from None
        data = _hex_bytes(rest[2:], CANFD_MAX_DLEN)
        return {**args, "is_fd": True, "bitrate_switch": bool(flags & CANFD_BRS),
                "error_state_indicator": bool(flags & CANFD_ESI), "data": data}
    body, _, raw = rest.partition("_")
    raw_dlc = None
    if _:
        if len(raw) != 1 or raw.upper() not in "9ABCDEF":
            raise LineError(f"raw DLC {raw!r}: one hex digit 9..F")
        raw_dlc = int(raw, 16)
    if body[:1] in ("R", "r"):
        if error:
            raise LineError("an error frame is no remote frame")
        length = 0
        if body[1:]:
            if len(body) != 2 or not body[1].isdigit() or int(body[1]) > CAN_MAX_DLEN:
                raise LineError(f"remote frame length {body[1:]!r}: one digit 0..8")
            length = int(body[1])
        if raw_dlc is not None and length != CAN_MAX_DLEN:
            raise LineError("a raw DLC follows a length of 8 only")
        return {**args, "is_remote_frame": True, "dlc": raw_dlc or length, "data": None}
    data = _hex_bytes(body, CAN_MAX_DLEN)
    if raw_dlc is not None:
        if len(data) != CAN_MAX_DLEN:
            raise LineError("a raw DLC follows 8 data bytes only")
        return {**args, "data": data, "dlc": raw_dlc}
    return {**args, "data": data}


def parse_line(line: str) -> can.Message | None:
    """One line of a candump -L log -> can.Message (None: a blank line)."""
    parts = line.split()
    if not parts:
        return None
    if len(parts) not in (3, 4) or not (parts[0].startswith("(") and parts[0].endswith(")")):
        raise LineError("not '(seconds) channel frame [R|T]'")
    if len(parts) == 4 and parts[3] not in ("R", "T"):
        raise LineError(f"direction {parts[3]!r}: R (received) or T (sent)")
    try:
        timestamp = float(parts[0][1:-1])
    except ValueError:
        raise LineError(f"time {parts[0]!r} is not seconds") from None
    return can.Message(timestamp=timestamp, channel=parts[1],
                       is_rx=len(parts) == 3 or parts[3] == "R", check=False,
                       **parse_frame(parts[2]))


def format_frame(msg: can.Message) -> str:
    """The candump spelling of ``msg`` (``parse_frame``'s inverse)."""
    if msg.is_error_frame:
        ident = f"{CAN_ERR_FLAG | (msg.arbitration_id & CAN_ERR_MASK):08X}"
    elif msg.is_extended_id:
        ident = f"{msg.arbitration_id:08X}"
    else:
        ident = f"{msg.arbitration_id:03X}"
    if msg.is_fd and not msg.is_error_frame:      # an error frame is always classic
        flags = (CANFD_BRS if msg.bitrate_switch else 0) | \
            (CANFD_ESI if msg.error_state_indicator else 0)
        return f"{ident}##{flags:X}{bytes(msg.data).hex().upper()}"
    if msg.is_remote_frame:
        dlc = msg.dlc or 0
        return f"{ident}#R" + (f"{min(dlc, 8)}" if dlc else "") + (f"_{dlc:X}" if dlc > 8 else "")
    data = bytes(msg.data or b"")[:CAN_MAX_DLEN] if msg.is_error_frame else bytes(msg.data or b"")
    raw = f"_{msg.dlc:X}" if len(data) == 8 and msg.dlc and 8 < msg.dlc <= 15 else ""
    return f"{ident}#{data.hex().upper()}{raw}"


class CandumpReader:
    """Iterator of can.Message over a candump -L log (python-can's reader interface)."""

    def __init__(self, file, **_kwargs):
        """``file``: a path, or a text file object (a gzip one, say)."""
        self.unreadable = Counter()          # reason -> lines
        self.first_unreadable: str | None = None
        self._file = file if hasattr(file, "read") else \
            open(file, encoding="utf-8", errors="replace")

    def __iter__(self):
        for number, line in enumerate(self._file, 1):
            try:
                msg = parse_line(line)
            except LineError as exc:
                self.unreadable[str(exc)] += 1
                if self.first_unreadable is None:
                    self.first_unreadable = f"line {number}: {line.strip()[:80]!r}: {exc}"
                continue
            if msg is not None:
                yield msg
        self.stop()

    def stop(self) -> None:
        self._file.close()


class CandumpWriter:
    """can.Message -> candump -L lines that canplayer plays (python-can's writer
    interface).  The channel is ``msg.channel`` (none or a number n: ``can<n>``)."""

    def __init__(self, file, channel: str = "can0", **_kwargs):
        self._file = open(file, "w", encoding="utf-8")
        self.channel = channel

    def on_message_received(self, msg: can.Message) -> None:
        channel = msg.channel if msg.channel is not None else self.channel
        if isinstance(channel, int) or str(channel).isdigit():
            channel = f"can{channel}"
        direction = "R" if msg.is_rx else "T"
        self._file.write(f"({msg.timestamp:.6f}) {channel} {format_frame(msg)} {direction}\n")

    def stop(self) -> None:
        self._file.close()
