"""MCAP captures as a python-can file format (reader and writer plugin).

python-can (>= 4.0; this project needs >= 4.3) looks up file formats it does
not know in the entry-point groups ``can.io.message_reader`` and
``can.io.message_writer``, keyed by file suffix.  This package registers
``.mcap`` in both (pyproject.toml), so once it is installed

- ``can.LogReader("x.mcap")`` yields ``can.Message`` from a capture's raw
  frames (``McapReader``),
- ``can.Logger("x.mcap")`` writes ``can.Message`` into a capture
  (``McapWriter``),
- ``python -m can.logger -f x.mcap`` and ``python -m can.player x.mcap``
  work with captures.

python-can keeps time as float seconds, so a timestamp read from a capture is
its integer ns divided by 1e9 (about 0.24 us resolution at today's epoch) and
a written one is ``round(timestamp * 1e9)``.  Everything else a capture holds
per frame (channel name, FD, BRS, ESI, direction, error, remote, extended)
goes through unchanged.  For exact ns use ``robot_bus.capture.reader.Capture``.
"""
from __future__ import annotations

import json
import logging
import os
import re
import threading
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import can
from can.io import generic

from ..protocol import (PROTOCOL_VERSION, ProtocolError, UnknownFrameError, classify,
                        decode)
from . import META_CAPTURE
from .frames import CaptureError, CapturedFrame, check_frame
from .reader import Capture
from .writer import CaptureWriter

log = logging.getLogger("robot_bus.capture.plugin")

DEFAULT_CHANNEL = "can0"

#: frames that only the plant bus carries; every other frame of the protocol is
#: the robot bus's (docs/protocol.md)
PLANT_FRAMES = frozenset({"SENSORS", "MOTOR_TORQUE"})

# python-can >= 4.6 has SizedMessageWriter (file_size() for its rotating logger);
# 4.3 .. 4.5 only MessageWriter.  Both call __init__(file, **kwargs), then
# on_message_received() per message and stop() at the end.
_WriterBase = getattr(generic, "SizedMessageWriter", generic.MessageWriter)


def channel_name(channel, default: str = DEFAULT_CHANNEL) -> str:
    """A capture channel name for a python-can ``Message.channel``.

    None -> ``default``; an int n -> ``can<n>`` (as python-can's candump writer
    names it); a string as it is, with ``/`` and white space (which the raw
    topic ``/<channel>/from_can_bus`` and ``header.frame_id`` cannot hold)
    replaced by ``_``.
    """
    if channel is None:
        return default
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        return f"can{int(channel)}"
    name = re.sub(r"[/\s]", "_", str(channel))
    return name or default


class ProtocolIds:
    """Per channel, the COB-IDs whose frames decode as this protocol: a standard data
    frame of the kind's length and FD flag that the codec accepts.  Error and remote
    frames, extended IDs and foreign frames on the protocol's IDs (a CANopen device's
    8-byte TPDO1 on 0x181, say) are no evidence of a role.  An ID is decoded until one
    of its frames does (then only looked up), and given up after ``TRIES`` that do not."""

    TRIES = 16

    def __init__(self):
        self.ids: dict[str, set[int]] = {}         # every channel seen, even with none
        self._tried: dict[tuple[str, int], int] = {}

    def see(self, frame: CapturedFrame) -> None:
        ids = self.ids.get(frame.channel)
        if ids is None:
            ids = self.ids[frame.channel] = set()
        ident = frame.arbitration_id
        if ident in ids or frame.is_error or frame.is_remote or frame.is_extended:
            return
        key = (frame.channel, ident)
        tries = self._tried.get(key, 0)
        if tries >= self.TRIES:
            return
        try:
            kind, _ = decode(ident, frame.data)
            if kind.fd == frame.is_fd:
                ids.add(ident)
                return
        except ProtocolError:
            pass
        self._tried[key] = tries + 1


def channel_roles(ids_by_channel: Mapping[str, Iterable[int]]) -> dict[str, str]:
    """Each channel's bus role from the COB-IDs of this protocol's frames seen on it
    (``ProtocolIds.ids``; robot_bus.protocol.classify).

    ``plant`` if it carried only SENSORS / MOTOR_TORQUE, ``robot`` if only the
    robot bus's frames (SYNC, COMMAND, STATUS, NMT, EMCY, heartbeat, SDO),
    ``robot+plant`` for both on one bus, ``unknown`` if none of this protocol.
    """
    roles = {}
    for name, ids in ids_by_channel.items():
        robot = plant = False
        for i in ids:
            try:
                kind = classify(i).name
            except UnknownFrameError:
                continue
            if kind in PLANT_FRAMES:
                plant = True
            else:
                robot = True
        roles[name] = ("robot+plant" if robot and plant else "robot" if robot
                       else "plant" if plant else "unknown")
    return roles


def _path_of(file, what: str) -> Path:
    if isinstance(file, (str, os.PathLike)):
        return Path(file)
    raise CaptureError(f"{what} needs a file name ending in .mcap, not an open file "
                       f"({type(file).__name__}); MCAP inside .gz is not supported")


class McapReader(generic.MessageReader):
    """``can.Message`` from a capture's raw frames, in receive-time order.

    ``file``: a capture (one .mcap file, or a rotated set by its base name).
    Other keyword arguments (python-can's player passes its extra arguments)
    are ignored, as python-can's own readers do.
    """

    def __init__(self, file, **kwargs: Any) -> None:
        self.file = None                    # python-can 4.3's BaseIOHandler looks at it
        self.capture = Capture(_path_of(file, "McapReader"))
        self._stopped = False

    def __iter__(self) -> Iterator[can.Message]:
        for frame in self.capture.frames():
            if self._stopped:
                return
            yield frame.to_message()

    def stop(self) -> None:
        self._stopped = True   # the capture opens its files per iteration: nothing to close


class McapWriter(_WriterBase):
    """``can.Message`` into a capture (``robot_bus.capture.writer.CaptureWriter``).

    - channel: ``channel_name(msg.channel, channel)``, so a message without a
      channel goes to ``channel`` (default ``can0``);
    - time: ``round(msg.timestamp * 1e9)`` ns;
    - a message no CAN controller could send (a classic frame over 8 bytes, an
      FD length that is no FD length, an id too wide) is not written: it is
      counted in ``rejected`` and logged once.

    - direction: every frame is filed as received (``from_can_bus``).  python-can's
      ``is_rx=False`` on SocketCAN means "made on this host" (MSG_DONTROUTE), so on
      vcan it marks every other process's frame, and a logger sends none itself;
      ``keep_is_rx=True`` keeps python-can's flag (frames a program sent itself
      and logged, on interfaces where the flag means that);
    - flushing: a thread closes the open chunk every ``flush_interval_s``
      (default 0.25 s) even while the bus is idle, so a frame is in the file
      (in the kernel: the file is unbuffered) at most ~2 x flush_interval_s after
      it was received, and a killed logger loses no more than that.
    - rotation: python-can's ``SizedRotatingLogger`` (``can.logger --file_size``)
      takes only the suffixes it lists itself (``_supported_formats``: .asc .blf
      .csv .log .txt in 4.6, no entry-point lookup), so ``.mcap`` cannot join it;
      ``CaptureWriter(max_bytes=...)`` / ``robot-emu record --rotate-size-mib`` rotate.

    At ``stop()`` the capture gets the ``robot_emu.capture`` metadata with each
    channel's role as its frames tell (``ProtocolIds``).  Keyword arguments
    of CaptureWriter (``compression``, ``chunk_size_bytes``,
    ``flush_interval_s``) pass through; others are ignored, as python-can's
    writers do (its logger passes its extra arguments to the bus and the
    writer alike).
    """

    def __init__(self, file, channel: str = DEFAULT_CHANNEL, append: bool = False,
                 **kwargs: Any) -> None:
        self.file = None                    # python-can 4.3's BaseIOHandler looks at it
        path = _path_of(file, "McapWriter")
        if append:
            raise CaptureError(f"{path}: appending to an MCAP capture is not supported "
                               f"(write a new file)")
        options = {k: kwargs[k] for k in ("compression", "chunk_size_bytes", "flush_interval_s",
                                          "metadata", "attachments") if k in kwargs}
        self.default_channel = channel_name(channel, DEFAULT_CHANNEL)
        self.path = path
        self.keep_is_rx = bool(kwargs.get("keep_is_rx", False))
        self.writer = CaptureWriter(path, **options)
        self.rejected = 0
        self.frames = 0
        self.local_frames = 0                 # python-can said is_rx=False
        self._protocol = ProtocolIds()
        self._origin: dict[str, str] = {}     # capture channel name -> msg.channel as given
        self._fd = False
        self._stopped = False
        # an idle bus still gets its last frames onto disk: the writer only looks at its
        # flush timer when called, so a thread calls it (python-can's Notifier is another)
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._flusher = threading.Thread(target=self._flush_while_idle, daemon=True,
                                         name=f"McapWriter flush {path.name}")
        self._flusher.start()

    def _flush_while_idle(self) -> None:
        period_s = self.writer.flush_interval_s
        while not self._idle.wait(period_s):
            with self._lock:
                if self._stopped:
                    return
                self.writer.poll()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if not self._stopped:
                self._receive(msg)

    def _receive(self, msg: can.Message) -> None:
        name = channel_name(msg.channel, self.default_channel)
        frame = CapturedFrame.from_message(msg, channel=name)
        if not frame.is_rx:
            # python-can's is_rx=False on SocketCAN means "made on this host" (its
            # MSG_DONTROUTE): on vcan, every other process's frame.  A logger sends
            # nothing, so the capture files them as received unless told otherwise.
            self.local_frames += 1
            if not self.keep_is_rx:
                frame = frame._replace(is_rx=True)
        try:
            check_frame(frame)
            self.writer.write_frame(frame)
        except CaptureError as exc:
            if not self.rejected:
                log.warning("McapWriter: not written (and later ones like it only counted): %s",
                            exc)
            self.rejected += 1
            return
        self.frames += 1
        self._fd |= frame.is_fd
        if name not in self._origin:
            self._origin[name] = name if msg.channel is None else str(msg.channel)
        self._protocol.see(frame)

    def file_size(self) -> int:
        """Bytes on disk so far (the writer writes through, chunk by chunk)."""
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def capture_metadata(self) -> dict[str, str]:
        from .recorder import software_version
        roles = channel_roles(self._protocol.ids)
        channels = {n: {"role": roles[n], "interface": None, "channel": self._origin[n],
                        "port": None} for n in sorted(self._protocol.ids)}
        return {"software_version": software_version(), "protocol_version": PROTOCOL_VERSION,
                "channels": json.dumps(channels, sort_keys=True), "fd": str(self._fd).lower(),
                "written_by": "python-can Logger (robot_bus.capture.plugin.McapWriter)",
                "rejected": str(self.rejected),
                "direction": ("as python-can gave it (keep_is_rx)" if self.keep_is_rx else
                              f"all received ({self.local_frames} frames python-can marked "
                              f"is_rx=False, made on this host)")}

    def stop(self) -> None:
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            self._idle.set()
            self.writer.close({META_CAPTURE: self.capture_metadata()})


__all__ = ["McapReader", "McapWriter", "ProtocolIds", "channel_name", "channel_roles",
           "DEFAULT_CHANNEL"]
