"""The recorder: every frame of one or more buses into a capture.

It runs in a process of its own (``robot-emu record``, or the one
``robot-emu launch --record`` starts), never in a node's loop.  One ``select``
over the buses' sockets; each wake-up drains every socket before writing.

Sources:

- ``SocketcanSource``: its own raw ``AF_CAN`` socket (not python-can) for two
  things python-can does not give: the kernel's receive time as integer ns
  (``SO_TIMESTAMPNS``; python-can turns it into a float) and the socket's
  receive-queue drop counter (``SO_RXQ_OVFL`` on each frame, ``SO_MEMINFO``
  once a second and at the end), which the recorder writes into the capture.
- ``UdpMulticastSource``: a python-can udp_multicast bus opened by
  ``robot_bus.transport.open_bus`` (so hop_limit=0), read straight from its
  socket: the same kernel ``SO_TIMESTAMPNS`` as integer ns and ``SO_RXQ_OVFL``
  drops, and python-can's msgpack datagrams unpacked without building a
  ``can.Message`` (a third of the cost per frame).
- ``PythonCanSource``: any other python-can bus (virtual); time from
  ``Message.timestamp``; no drop counter.
"""
from __future__ import annotations

import json
import os
import select
import signal
import socket
import struct
import time
from dataclasses import dataclass, field
from importlib import resources
from typing import Callable, Sequence

from ..compat import CompatError, udp_multicast_socket
from ..protocol import PROTOCOL_VERSION
from ..transport import BusConfig, BusEndpoint, enlarge_receive_buffer, open_bus
from ..udp_datagram import SO_TIMESTAMPNS, STAMP_SPACE, timespec_ns
from . import ATTACHMENT_DBC, ATTACHMENT_RUN_CONFIG, META_CAPTURE, META_RECORDER, capture_channel_name
from . import ros2
from .frames import CaptureError, CapturedFrame, extra_dlc
from .writer import Attachment, CaptureWriter

# linux/can.h, linux/can/raw.h, asm-generic/socket.h
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS, CANFD_ESI = 0x01, 0x02
SOL_CAN_RAW = 101
CAN_RAW_ERR_FILTER, CAN_RAW_FD_FRAMES = 2, 5            # linux/can/raw.h
CAN_ERR_MASK = 0x1FFFFFFF                               # every error class
SO_RXQ_OVFL = 40
SO_MEMINFO = 55                   # u32[SK_MEMINFO_VARS]; [8] = SK_MEMINFO_DROPS
_MEMINFO = struct.Struct("9I")
CANFD_MTU, CAN_MTU = 72, 16
_FRAME_HEAD = struct.Struct("=IBBBB")
_U32 = struct.Struct("@I")
STATS_INTERVAL_S = 1.0
READ_BATCH = 512


def software_version() -> str:
    try:
        from importlib.metadata import version
        return version("robot-emu")
    except Exception:   # not installed (running from a source tree)
        return "unknown"


def socket_drops(sock: socket.socket) -> int | None:
    """The socket's drop counter now (SO_MEMINFO), None where the kernel has no such option.

    SO_RXQ_OVFL only stamps the count on the frames queued after a drop: drops at
    the end of a recording, with no frame after them, it never reports.
    """
    try:
        return _MEMINFO.unpack(sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size))[8]
    except (OSError, struct.error):
        return None


def _receive_time_ns(ancdata, source) -> int:
    """The kernel's receive time (SO_TIMESTAMPNS); updates ``source.drops`` (SO_RXQ_OVFL)."""
    t_ns = None
    for level, kind, cdata in ancdata:
        if level == socket.SOL_SOCKET:
            if kind == SO_TIMESTAMPNS:
                t_ns = timespec_ns(cdata)
            elif kind == SO_RXQ_OVFL:
                source.drops = _U32.unpack_from(cdata)[0]
    return t_ns if t_ns is not None else time.time_ns()


class SocketcanSource:
    """A raw CAN_RAW socket with kernel timestamps and the drop counter."""

    def __init__(self, name: str, role: str, device: str, receive_buffer_bytes: int = 8 << 20):
        self.name, self.role, self.device = name, role, device
        try:
            s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except (OSError, AttributeError) as exc:
            raise CaptureError(f"cannot open a SocketCAN socket for {device}: {exc} (this "
                               f"kernel may have no SocketCAN; tools/vcan_guest.py has one)") from exc
        try:
            s.setsockopt(SOL_CAN_RAW, CAN_RAW_FD_FRAMES, 1)
            # error frames of every class too (bus off, controller problem, ...), as
            # `candump -e` records them; a socket gets none unless it asks
            s.setsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, CAN_ERR_MASK)
            s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            s.bind((device,))
        except OSError as exc:
            s.close()
            raise CaptureError(f"cannot record {device}: {exc} (does it exist and is it up? "
                               f"`ip link add dev {device} type vcan && ip link set {device} "
                               f"mtu 72 up`)") from exc
        s.setblocking(False)
        self._sock = s
        self.receive_buffer_bytes = enlarge_receive_buffer(self, receive_buffer_bytes)
        self.drops = 0
        self._anc = STAMP_SPACE + socket.CMSG_SPACE(_U32.size)

    @property
    def socket(self):   # for enlarge_receive_buffer
        return self._sock

    def poll_drops(self) -> None:
        now = socket_drops(self._sock)
        if now is not None:
            self.drops = max(self.drops, now)

    def fileno(self) -> int:
        return self._sock.fileno()

    def read(self, limit: int = READ_BATCH) -> list[CapturedFrame]:
        out = []
        sock, name, anc = self._sock, self.name, self._anc
        for _ in range(limit):
            try:
                raw, ancdata, flags, _addr = sock.recvmsg(CANFD_MTU, anc)
            except (BlockingIOError, InterruptedError):
                break
            t_ns = _receive_time_ns(ancdata, self)
            can_id, length, fd_flags, _r0, len8_dlc = _FRAME_HEAD.unpack_from(raw)
            is_fd = len(raw) == CANFD_MTU
            ext = bool(can_id & CAN_EFF_FLAG)
            rtr = bool(can_id & CAN_RTR_FLAG)
            err = bool(can_id & CAN_ERR_FLAG)
            # struct can_frame: a remote frame's length is its requested DLC; len8_dlc a
            # raw DLC 9..15 of 8 bytes (CAN_CTRLMODE_CC_LEN8_DLC)
            dlc = None if is_fd else extra_dlc(
                len8_dlc if length == 8 and len8_dlc > 8 else length, 0 if rtr else length,
                False, rtr)
            out.append(CapturedFrame(
                t_ns, name, can_id & (CAN_EFF_MASK if ext or err else 0x7FF),
                b"" if rtr else bytes(raw[8:8 + length]), is_fd, ext,
                bool(fd_flags & CANFD_BRS) if is_fd else False,
                bool(fd_flags & CANFD_ESI) if is_fd else False,
                err, rtr, not flags & socket.MSG_CONFIRM, dlc))
        return out

    def close(self) -> None:
        self._sock.close()


class UdpMulticastSource:
    """python-can udp_multicast, read from the bus's own socket (see the module doc)."""

    def __init__(self, name: str, role: str, endpoint: BusEndpoint, fd: bool = True,
                 receive_buffer_bytes: int = 8 << 20):
        import msgpack
        self.name, self.role, self.endpoint = name, role, endpoint
        self._bus = open_bus(endpoint, fd=fd)      # hop_limit=0: never beyond this host
        try:
            sock = udp_multicast_socket(self._bus)
        except CompatError as exc:
            self._bus.shutdown()
            raise CaptureError(f"{exc}; use PythonCanSource") from None
        self._sock = sock
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        sock.setblocking(False)
        self.receive_buffer_bytes = enlarge_receive_buffer(self._bus, receive_buffer_bytes)
        self._unpack = msgpack.unpackb
        self._anc = STAMP_SPACE + socket.CMSG_SPACE(_U32.size)
        self.drops = 0
        self.malformed = 0

    def fileno(self) -> int:
        return self._sock.fileno()

    def poll_drops(self) -> None:
        now = socket_drops(self._sock)
        if now is not None:
            self.drops = max(self.drops, now)

    def read(self, limit: int = READ_BATCH) -> list[CapturedFrame]:
        out = []
        sock, name, anc, unpack = self._sock, self.name, self._anc, self._unpack
        for _ in range(limit):
            try:
                raw, ancdata, _flags, _addr = sock.recvmsg(4096, anc)
            except (BlockingIOError, InterruptedError):
                break
            t_ns = _receive_time_ns(ancdata, self)
            try:
                d = unpack(raw, raw=False)
                rtr = d["is_remote_frame"]
                data = bytes(d["data"]) if not rtr else b""
                out.append(CapturedFrame(
                    t_ns, name, d["arbitration_id"], data, d["is_fd"],
                    d["is_extended_id"], d["bitrate_switch"], d["error_state_indicator"],
                    d["is_error_frame"], rtr, True,
                    extra_dlc(d.get("dlc"), len(data), bool(d["is_fd"]), bool(rtr))))
            except Exception:   # not a python-can datagram (msgpack raises several kinds)
                self.malformed += 1
        return out

    def close(self) -> None:
        self._bus.shutdown()


class PythonCanSource:
    """Any python-can bus; time from Message.timestamp (float s) rounded to ns."""

    drops = 0

    def __init__(self, name: str, role: str, endpoint: BusEndpoint, fd: bool = True, bus=None):
        self.name, self.role, self.endpoint = name, role, endpoint
        self._bus = bus if bus is not None else open_bus(endpoint, fd=fd)
        self._fileno = self._find_fileno()

    def _find_fileno(self) -> int | None:
        try:
            fd = self._bus.fileno()
            return fd if isinstance(fd, int) and fd >= 0 else None
        except (NotImplementedError, AttributeError, OSError):
            return None

    def fileno(self) -> int | None:
        return self._fileno

    def read(self, limit: int = READ_BATCH) -> list[CapturedFrame]:
        out = []
        recv, name = self._bus.recv, self.name
        for _ in range(limit):
            msg = recv(0)
            if msg is None:
                break
            out.append(CapturedFrame.from_message(msg, name))
        return out

    def close(self) -> None:
        self._bus.shutdown()


def open_sources(bus: BusConfig, roles: Sequence[str] = ("robot", "plant"), *,
                 receive_buffer_bytes: int = 8 << 20) -> list:
    """One source per distinct bus of ``roles`` (robot and plant may be one bus)."""
    sources = []
    seen: list[BusEndpoint] = []
    for role in roles:
        ep = bus.endpoint(role)
        if any(ep.same_bus(s) for s in seen):
            continue
        seen.append(ep)
        name = capture_channel_name(ep.interface, ep.channel, role)
        if ep.interface == "socketcan":
            sources.append(SocketcanSource(name, role, ep.channel, receive_buffer_bytes))
        elif ep.interface == "udp_multicast":
            sources.append(UdpMulticastSource(name, role, ep, fd=bus.fd,
                                              receive_buffer_bytes=receive_buffer_bytes))
        else:
            sources.append(PythonCanSource(name, role, ep, fd=bus.fd))
    return sources


def capture_metadata(bus: BusConfig, sources: Sequence, extra: dict | None = None) -> dict:
    channels = {}
    for s in sources:
        ep = bus.endpoint(s.role)
        channels[s.name] = {"role": s.role, "interface": ep.interface, "channel": ep.channel,
                            "port": ep.port}
    roles = {s.role for s in sources}
    if bus.robot.same_bus(bus.plant) and "robot" in roles:
        for v in channels.values():
            v["role"] = "robot+plant"
    meta = {"software_version": software_version(), "protocol_version": PROTOCOL_VERSION,
            "host": os.uname().nodename, "started_at_ns": str(time.time_ns()),
            "channels": json.dumps(channels, sort_keys=True), "fd": str(bus.fd).lower()}
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return {META_CAPTURE: meta}


def capture_attachments(run_config_json: str | None = None) -> list[Attachment]:
    out = []
    if run_config_json is not None:
        out.append(Attachment(ATTACHMENT_RUN_CONFIG, "application/json", run_config_json.encode()))
    dbc = resources.files("robot_bus").joinpath("data/robot_bus.dbc").read_bytes()
    out.append(Attachment(ATTACHMENT_DBC, "text/plain", dbc))
    return out


FAULT_RECORD_PREFIX = "fault_record/"


def directory_attachments(directory: str | os.PathLike, *, pattern: str = "*.csv",
                          prefix: str = FAULT_RECORD_PREFIX,
                          media_type: str = "text/csv") -> list[Attachment]:
    """Every file matching ``pattern`` in ``directory`` as ``<prefix><file name>``, logged at
    its modification time (the nodes' fault records, written when each node faulted)."""
    from pathlib import Path
    out = []
    d = Path(directory)
    if not d.is_dir():
        return out
    for path in sorted(d.glob(pattern)):
        try:
            data = path.read_bytes()
            mtime_ns = path.stat().st_mtime_ns
        except OSError:
            continue     # removed while we looked: not ours to attach
        out.append(Attachment(prefix + path.name, media_type, data, log_time_ns=mtime_ns))
    return out


@dataclass
class RecorderReport:
    frames: dict[str, int] = field(default_factory=dict)      # per capture channel
    drops: dict[str, int] = field(default_factory=dict)       # interface drops per channel
    rejected: int = 0                                          # frames the format cannot hold
    duration_s: float = 0.0
    files: list = field(default_factory=list)
    stopped_by: str = ""
    attached: list = field(default_factory=list)              # attachments added at the end

    @property
    def total_frames(self) -> int:
        return sum(self.frames.values())

    def to_metadata(self) -> dict[str, str]:
        return {"frames": json.dumps(self.frames, sort_keys=True),
                "interface_drops": json.dumps(self.drops, sort_keys=True),
                "rejected": str(self.rejected), "duration_s": f"{self.duration_s:.6f}",
                "stopped_by": self.stopped_by}

    def summary(self) -> str:
        per = ", ".join(f"{n} {c}" for n, c in self.frames.items())
        drops = ", ".join(f"{n} {c}" for n, c in self.drops.items())
        rate = self.total_frames / self.duration_s if self.duration_s > 0 else 0.0
        files = ", ".join(str(f) for f in self.files)
        attached = f"; attached {', '.join(self.attached)}" if self.attached else ""
        return (f"recorded {self.total_frames} frames in {self.duration_s:.2f} s "
                f"({rate:.0f} frames/s; {per}); interface drops: {drops or 'none'}; "
                f"rejected {self.rejected}; {files}{attached}")


class Recorder:
    """Drain sources into a CaptureWriter until stopped (signal, time, frame count)."""

    def __init__(self, sources: Sequence, writer: CaptureWriter, *, decoder=None,
                 stats_interval_s: float = STATS_INTERVAL_S,
                 final_attachments: Callable[[], Sequence[Attachment]] | None = None):
        self.sources = list(sources)
        self.final_attachments = final_attachments   # read at the end, into the last file
        self.writer = writer
        self.decoder = decoder
        self.stats_interval_s = stats_interval_s
        self.report = RecorderReport(frames={s.name: 0 for s in self.sources},
                                     drops={s.name: 0 for s in self.sources})
        self._stop_reason = ""
        self._rejected = 0        # frames the capture format cannot hold
        for s in self.sources:
            if hasattr(s, "poll_drops"):
                s.poll_drops()
        self._drops_at_start = {s.name: s.drops for s in self.sources}

    def stop(self, reason: str = "stop") -> None:
        self._stop_reason = self._stop_reason or reason

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM end the recording cleanly (summary and index written)."""
        def handler(signum, _frame):
            self.stop(signal.Signals(signum).name)
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def drain(self) -> int:
        n = 0
        for s in self.sources:
            while True:
                batch = s.read()
                if not batch:
                    break
                self._write(s, batch)
                n += len(batch)
                if len(batch) < READ_BATCH:
                    break
        return n

    def _write(self, source, batch: list[CapturedFrame]) -> None:
        write, decoder = self.writer.write_frame, self.decoder
        written = 0
        for frame in batch:
            try:
                write(frame)
                written += 1
            except CaptureError:
                self._rejected += 1
                continue
            if decoder is not None:
                for topic, type_name, t_ns, msg in decoder.feed(frame):
                    self.writer.write_message(topic, type_name, t_ns, msg)
        self.report.frames[source.name] += written

    def _write_stats(self, now_ns: int) -> None:
        self.report.rejected = self._rejected + sum(getattr(s, "malformed", 0) for s in self.sources)
        for s in self.sources:
            if hasattr(s, "poll_drops"):
                s.poll_drops()
            self.report.drops[s.name] = s.drops - self._drops_at_start[s.name]
            self.writer.write_message(
                "/robot_emu/recorder_stats", ros2.RECORDER_STATS_TYPE, now_ns,
                {"header": ros2.header(now_ns, s.name), "channel": s.name,
                 "frames": self.report.frames[s.name], "interface_drops": self.report.drops[s.name],
                 "rejected": self.report.rejected})

    def run(self, *, duration_s: float | None = None, max_frames: int | None = None,
            on_ready: Callable[[], None] | None = None,
            on_progress: Callable[[RecorderReport], None] | None = None) -> RecorderReport:
        fds = [s.fileno() for s in self.sources]
        pollable = all(fd is not None for fd in fds)
        t0 = time.monotonic()
        next_stats = t0 + self.stats_interval_s
        if on_ready is not None:
            on_ready()
        try:
            while not self._stop_reason:
                if pollable:
                    try:
                        select.select(fds, [], [], 0.05)
                    except InterruptedError:
                        pass
                else:
                    time.sleep(0.001)
                self.drain()
                self.writer.poll()
                now = time.monotonic()
                if now >= next_stats:
                    self._write_stats(time.time_ns())
                    next_stats = now + self.stats_interval_s
                    if on_progress is not None:
                        self.report.duration_s = now - t0
                        on_progress(self.report)
                if duration_s is not None and now - t0 >= duration_s:
                    self.stop("duration")
                if max_frames is not None and self.report.total_frames >= max_frames:
                    self.stop("frame count")
            self.drain()
        finally:
            self.report.duration_s = time.monotonic() - t0
            self.report.stopped_by = self._stop_reason or "error"
            self.finish()
        return self.report

    def finish(self) -> RecorderReport:
        """Flush the decoder, write the counters, close the file(s)."""
        if self.decoder is not None:
            for topic, type_name, t_ns, msg in self.decoder.finish():
                self.writer.write_message(topic, type_name, t_ns, msg)
        self._write_stats(time.time_ns())
        if self.final_attachments is not None:
            for a in self.final_attachments():
                self.writer.add_attachment(a)
                self.report.attached.append(a.name)
        self.report.files = self.writer.close({META_RECORDER: self.report.to_metadata()})
        for s in self.sources:
            s.close()
        return self.report
