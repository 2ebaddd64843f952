"""Captures to and from every file format python-can knows (``robot-emu convert``).

MCAP (``.mcap``, this project's capture) on one side or both; on the other
python-can's own readers and writers: Vector ``.asc`` and ``.blf``, PEAK
``.trc``, ``.csv`` and SQLite ``.db``; candump ``.log`` through
``robot_bus.capture.candump`` (python-can's changes error and remote frames).  The file suffix names
the format.  Each format holds less than a capture; ``FORMATS`` says what it
keeps (``robot-emu convert --formats`` prints it, docs/capture.md has the
table) and the report warns, with counts, about every piece of information
a conversion drops that the input had.

Time: a capture holds integer ns.  python-can hands every format float
seconds (about 0.24 us resolution at today's epoch).  Formats whose file
holds whole microseconds (.log, .asc, .trc) are read back snapped to the
microsecond, so a candump log converts to MCAP with exact times.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import can
from can.util import channel2int

from ..compat import asc_writer_class, sqlite_writer_busy
from ..protocol import PROTOCOL_VERSION
from . import META_CAPTURE, META_RECORDER, CaptureError
from .candump import CandumpReader, CandumpWriter
from .frames import CapturedFrame, check_frame
from .plugin import DEFAULT_CHANNEL, ProtocolIds, channel_name, channel_roles
from .reader import Capture
from .writer import Attachment, CaptureWriter

META_CONVERT = "robot_emu.convert"
ROS2_TIME_LIMIT_NS = 2**31 * 1_000_000_000       # builtin_interfaces/Time: int32 sec
PROGRESS_INTERVAL_S = 1.0
ALL_ERROR_FIELDS = frozenset({"id", "data", "channel", "direction"})


@dataclass(frozen=True)
class Format:
    """What one file format holds, through python-can 4.x's reader and writer."""
    suffix: str
    title: str
    reader: Callable | None          # python-can reader class (None: MCAP, read by Capture)
    writer: Callable | None
    channels: str                    # "names", "numbers" (1-based in the file) or "none"
    fd_frames: bool = True           # CAN FD frames are written at all
    fd_flag: bool = True             # ... and read back as FD
    brs_esi: bool = True             # bit-rate switch and error-state indicator
    direction: bool = True           # received (Rx) / sent (Tx)
    remote_frames: bool = True
    error_frames: bool = True
    error_keeps: frozenset = ALL_ERROR_FIELDS   # of an error frame, besides the flag and time
    fd_error_frames: bool = True     # an error frame's FD flag
    remote_dlc: bool = True          # a remote frame's requested length
    raw_dlc: bool = True             # a classic raw DLC 9..15 of 8 data bytes
    resolution_ns: int = 1           # 1000: the file holds whole us; 0: float seconds
    time_note: str = ""
    reader_kwargs: dict = field(default_factory=dict)

    def keeps(self) -> list[str]:
        return [n for n, ok in (("FD", self.fd_frames and self.fd_flag), ("BRS/ESI", self.brs_esi),
                                ("direction", self.direction), ("remote", self.remote_frames),
                                ("error", self.error_frames)) if ok]


ASCWriter = asc_writer_class()


FLOAT_S = "float seconds through python-can (~0.24 us)"
FORMATS: dict[str, Format] = {f.suffix: f for f in (
    Format(".mcap", "MCAP capture", None, None, "names",
           time_note="integer ns"),
    Format(".log", "candump -L log", CandumpReader, CandumpWriter, "names",
           fd_error_frames=False, resolution_ns=1000, time_note="absolute, 1 us (6 decimals)"),
    Format(".asc", "Vector ASC", can.ASCReader, ASCWriter, "numbers",
           error_keeps=frozenset({"channel"}), fd_error_frames=False, raw_dlc=False,
           resolution_ns=1000,
           time_note="1 us after a start the file holds to 1 ms: absolute times come back up "
                     "to 1 ms early, differences exact to 1 us",
           reader_kwargs={"relative_timestamp": False}),
    Format(".blf", "Vector BLF", can.BLFReader, can.BLFWriter, "numbers",
           error_keeps=frozenset({"id", "data", "channel"}), fd_error_frames=False,
           resolution_ns=0,
           time_note="the file holds ns after a start to 1 ms; " + FLOAT_S),
    Format(".trc", "PEAK TRC 2.1", can.TRCReader, can.TRCWriter, "numbers",
           fd_frames=False, remote_frames=False, error_frames=False, resolution_ns=1000,
           time_note="ms with 3 decimals after a start held as float days: ~1 us"),
    Format(".csv", "python-can CSV", can.CSVReader, can.CSVWriter, "none",
           fd_flag=False, brs_esi=False, direction=False,
           error_keeps=frozenset({"id", "data"}), resolution_ns=0, time_note=FLOAT_S),
    Format(".db", "python-can SQLite", can.SqliteReader, can.SqliteWriter, "none",
           fd_flag=False, brs_esi=False, direction=False,
           error_keeps=frozenset({"id", "data"}), resolution_ns=0, time_note=FLOAT_S),
)}


#: text formats read gzip-compressed too (``run.asc.gz``), as python-can's LogReader does
GZIP_READABLE = (".log", ".asc", ".trc", ".csv")


def is_gzip(path: Path) -> bool:
    return path.suffix.lower() == ".gz" and Path(path.stem).suffix.lower() in GZIP_READABLE


def format_of(path: Path, role: str) -> Format:
    if path.suffix.lower() == ".gz":
        inner = Path(path.stem).suffix.lower()
        if role == "IN" and inner in GZIP_READABLE:
            return FORMATS[inner]
        raise CaptureError(f"{role} {path}: a gzip file is read as " + ", ".join(
            f"{s}.gz" for s in GZIP_READABLE) + (" only (IN)" if role == "IN" else
                                                 "; OUT is written uncompressed: drop .gz"))
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        known = ", ".join(f"{s} ({f.title})" for s, f in FORMATS.items())
        raise CaptureError(f"{role} {path}: unknown file format {path.suffix or '(no suffix)'!r}; "
                           f"known: {known}")
    return fmt


def formats_table() -> str:
    rows = [("suffix", "format", "channel", "FD", "BRS/ESI", "Rx/Tx", "remote", "raw DLC",
             "error frames", "time")]
    for f in FORMATS.values():
        err = ("dropped" if not f.error_frames else
               ("all" if f.error_keeps == ALL_ERROR_FIELDS else
                "flag" + "".join(f" +{k}" for k in sorted(f.error_keeps)))
               + ("" if f.fd_error_frames or not f.fd_flag else ", not FD"))
        fd = ("dropped" if not f.fd_frames else "yes" if f.fd_flag
              else "no (> 8 bytes read as FD)")
        remote = ("dropped" if not f.remote_frames else
                  "yes, with DLC" if f.remote_dlc else "yes, DLC 0")
        rows.append((f.suffix, f.title, f.channels, fd, "yes" if f.brs_esi else "no",
                     "yes" if f.direction else "no", remote, "yes" if f.raw_dlc else "no",
                     err, f.time_note))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1]
                     for r in rows)


# --- options ---------------------------------------------------------------------------



def parse_remap(items) -> dict[str, str]:
    """``DST=SRC`` items, canplayer's order (repeatable, or comma separated): IN's channel
    SRC is named DST in OUT.  Returned as {SRC: DST}."""
    out: dict[str, str] = {}
    for item in (part.strip() for text in items or () for part in text.split(",")):
        if not item:
            continue
        dst, sep, src = item.partition("=")
        src, dst = src.strip(), dst.strip()
        if not sep or not src or not dst or "=" in src:
            raise CaptureError(f"remap {item!r}: write OUT_CHANNEL=IN_CHANNEL, canplayer's "
                               f"order (<write-if>=<log-if>; e.g. robot_bus=vcan0, plant_bus=can1)")
        if src in out:
            raise CaptureError(f"remap: channel {src!r} is renamed twice ({out[src]}={src}, "
                               f"{item})")
        if channel_name(dst) != dst:
            raise CaptureError(f"remap {item!r}: {dst!r} cannot name a capture channel (no "
                               f"'/', white space or bare number; e.g. {channel_name(dst)!r})")
        out[src] = dst
    return out


# --- the report ------------------------------------------------------------------------

@dataclass
class ConvertReport:
    source: str
    target: str
    source_format: str
    target_format: str
    frames_in: int = 0                  # frames read from IN
    frames_selected: int = 0            # ... within --start-s/--end-s and --ids
    frames_out: int = 0                 # ... written to OUT
    dropped: Counter = field(default_factory=Counter)   # why a selected frame is not in OUT
    lost: Counter = field(default_factory=Counter)      # what a written frame lost: frames
    notes: list[str] = field(default_factory=list)
    channels: dict[str, int] = field(default_factory=dict)   # OUT channel -> frames
    channel_numbers: dict[str, int] = field(default_factory=dict)   # name -> number in OUT
    decoded_messages: int = 0
    duration_s: float = 0.0

    def warnings(self) -> list[str]:
        out = [f"{n} frames not written: {why}" for why, n in self.dropped.items() if n]
        out += [f"{n} frames lost {what}" for what, n in self.lost.items() if n]
        return out + self.notes

    def to_json(self) -> dict:
        return {"source": self.source, "target": self.target,
                "source_format": self.source_format, "target_format": self.target_format,
                "frames_in": self.frames_in, "frames_selected": self.frames_selected,
                "frames_out": self.frames_out, "dropped": dict(self.dropped),
                "lost": dict(self.lost), "notes": self.notes, "channels": self.channels,
                "channel_numbers": self.channel_numbers,
                "decoded_messages": self.decoded_messages,
                "duration_s": round(self.duration_s, 3)}

    def summary(self) -> str:
        dropped = sum(self.dropped.values())
        lost = ", ".join(f"{what} of {n}" for what, n in self.lost.items() if n)
        sel = (f", {self.frames_selected} selected" if self.frames_selected != self.frames_in
               else "")
        dec = f", {self.decoded_messages} decoded messages" if self.decoded_messages else ""
        return (f"converted {self.source} ({self.source_format}) -> {self.target} "
                f"({self.target_format}): {self.frames_in} frames in{sel}, {self.frames_out} "
                f"out{dec}; not written: {dropped or 'none'}; lost: {lost or 'nothing'} "
                f"({self.duration_s:.1f} s)")


# --- reading ---------------------------------------------------------------------------

def _read_python_can(path: Path, fmt: Format,
                     report: "ConvertReport | None" = None) -> Iterator[can.Message]:
    """python-can's own reader (or this package's, for .log), with its failures named as
    the input's; lines a reader skipped (``unreadable``) go into ``report``."""
    what = f"{path}: not readable as {fmt.title} ({fmt.reader.__module__.split('.')[0]} " \
           f"{fmt.reader.__name__}"
    try:
        if is_gzip(path):
            import gzip
            reader = fmt.reader(gzip.open(path, "rt", encoding="utf-8", errors="replace"),
                                **fmt.reader_kwargs)
        else:
            reader = fmt.reader(str(path), **fmt.reader_kwargs)
        it = iter(reader)
    except Exception as exc:
        raise CaptureError(f"{what}: {type(exc).__name__}: {exc})") from exc
    n = 0
    try:
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:
                raise CaptureError(f"{what}, after {n} frames: {type(exc).__name__}: "
                                   f"{exc})") from exc
            n += 1
            yield msg
    finally:
        reader.stop()
        skipped = getattr(reader, "unreadable", None)
        if skipped and not n:
            raise CaptureError(f"{what}: no line of it is a frame; {reader.first_unreadable})")
        if skipped and report is not None:
            for reason, count in skipped.items():
                report.dropped[f"lines that are no {fmt.title} frame ({reason})"] += count
            report.notes.append(f"first line skipped: {reader.first_unreadable}")


def frame_from_message(msg: can.Message, fmt: Format, report: ConvertReport) -> CapturedFrame:
    """A python-can message as read from ``fmt`` -> a capture frame."""
    ch = msg.channel
    if fmt.suffix == ".trc" and isinstance(ch, int):
        # python-can's TRCReader gives the file's 1-based bus number, its ASC and BLF
        # readers subtract 1: name all three alike (file's bus 1 -> can0)
        ch -= 1
    if ch is None:
        report.lost["their channel (none in the file: named " + DEFAULT_CHANNEL + ")"] += 1
    name = channel_name(ch)
    t = msg.timestamp
    # whole-us formats: snap to the us the file holds (float seconds would add ~0.1 us noise)
    time_ns = round(t * 1e6) * 1000 if fmt.resolution_ns == 1000 else round(t * 1e9)
    frame = CapturedFrame.from_message(msg, channel=name, time_ns=time_ns)
    if not fmt.fd_flag and not frame.is_fd and len(frame.data) > 8:
        frame = frame._replace(is_fd=True)          # only CAN FD carries more than 8 bytes
    if frame.is_error and "id" not in fmt.error_keeps:
        # the file has no id for error frames; python-can's Message defaults to extended
        frame = frame._replace(arbitration_id=0, is_extended=False)
    if frame.is_fd and frame.is_remote and fmt.suffix == ".asc":
        # CAN FD has no remote frames.  python-can's ASCReader reads a CANFD line with no
        # data bytes as one: with DLC 0 that is an empty FD data frame (as its ASCWriter
        # writes one); with a DLC it is how Vector logs a classic remote frame in CANFD
        # format (its flags say no EDL; python-can's own test_CanFdRemoteMessage.asc)
        frame = frame._replace(is_remote=False) if not msg.dlc else \
            frame._replace(is_fd=False, bitrate_switch=False, error_state_indicator=False,
                           dlc=msg.dlc if msg.dlc <= 15 else None)
    if (not frame.is_fd and not frame.is_remote and frame.dlc is None and msg.dlc is not None
            and msg.dlc != len(frame.data)):
        report.lost[f"their DLC where it does not fit the data (python-can's "
                    f"{fmt.reader.__name__} gave {msg.dlc} for {len(frame.data)} bytes: kept "
                    f"the bytes)"] += 1
    return frame


# --- writing ---------------------------------------------------------------------------

class ChannelNumbers:
    """Channel name -> number for formats that hold numbers (python-can 0-based).

    python-can's own choice (``channel2int``: the digits a name ends in:
    vcan1 -> 1) where that gives distinct numbers, else the lowest free one.
    """

    def __init__(self, names=()):
        self.numbers: dict[str, int] = {}
        names = sorted(set(names))
        # names python-can would number first (vcan0, vcan1), then the others (robot_bus)
        for n in sorted(names, key=lambda n: channel2int(n) is None):
            self.number(n)

    def number(self, name: str) -> int:
        n = self.numbers.get(name)
        if n is None:
            used = set(self.numbers.values())
            n = channel2int(name)
            if n is None or n in used:
                n = 0
                while n in used:
                    n += 1
            self.numbers[name] = n
        return n


def frame_losses(frame: CapturedFrame, fmt: Format) -> tuple[str | None, list[str]]:
    """(why ``fmt`` cannot hold the frame at all, or None; what it loses of it)."""
    if frame.is_error and not fmt.error_frames:
        return "error frames (python-can's writer does not write them)", []
    if frame.is_remote and not fmt.remote_frames:
        return "remote frames (python-can's writer does not write them)", []
    if frame.is_fd and not fmt.fd_frames:
        return "CAN FD frames (python-can's writer does not write them)", []
    lost = []
    if frame.is_error:
        if "id" not in fmt.error_keeps and (frame.arbitration_id or frame.is_extended):
            lost.append("the error frame's id")
        if "data" not in fmt.error_keeps and frame.data:
            lost.append("the error frame's data")
        if "channel" not in fmt.error_keeps and fmt.channels != "none":
            lost.append("the error frame's channel")
        if "direction" not in fmt.error_keeps and fmt.direction and not frame.is_rx:
            lost.append("the error frame's direction (Tx)")
        if frame.is_fd and not fmt.fd_error_frames and fmt.fd_flag:
            lost.append("the error frame's FD flag")
    if frame.is_remote and frame.dlc and not fmt.remote_dlc:
        lost.append("the remote frame's DLC")
    if not frame.is_remote and frame.dlc and not fmt.raw_dlc:
        lost.append("the raw DLC above 8")
    if frame.is_fd and not fmt.fd_flag:
        lost.append("the FD flag" if len(frame.data) <= 8
                    else "the FD flag (read back as FD: over 8 bytes)")
    if frame.bitrate_switch and not fmt.brs_esi:
        lost.append("BRS")
    if frame.error_state_indicator and not fmt.brs_esi:
        lost.append("ESI")
    if not frame.is_rx and not fmt.direction:
        lost.append("direction (Tx)")
    t = frame.time_ns
    if fmt.resolution_ns == 1000 and t % 1000:
        lost.append("time below 1 us")
    elif fmt.resolution_ns == 0 and round((t / 1e9) * 1e9) != t:
        lost.append("ns time (as float seconds)")
    return None, lost


def _open_python_can_writer(path: Path, fmt: Format):
    try:
        return fmt.writer(str(path))
    except Exception as exc:
        raise CaptureError(f"{path}: cannot write {fmt.title} (python-can "
                           f"{fmt.writer.__name__}: {type(exc).__name__}: {exc})") from exc


def _wait_for_sqlite_writer(writer) -> None:
    """Let python-can's SqliteWriter take every queued message before stop().

    Its thread writes batches of 500; once stop() is called it ends after the
    batch in hand, so whatever is still queued then is lost (python-can 4.6).
    A conversion queues faster than the thread writes.
    """
    if isinstance(writer, can.SqliteWriter):
        while sqlite_writer_busy(writer):
            time.sleep(0.01)


def _media_type(name: str) -> str:
    return ("application/json" if name.endswith(".json") else
            "text/plain" if name.endswith((".dbc", ".txt", ".yaml")) else
            "application/octet-stream")


def _renamed_json(text: str, remap: dict[str, str]) -> str:
    try:
        d = json.loads(text)
    except ValueError:
        return text
    if not isinstance(d, dict):
        return text
    return json.dumps({remap.get(k, k): v for k, v in d.items()}, sort_keys=True)


def _cycle_decoder(roles: dict[str, str]):
    """The decoded channels' producer (robot_bus.capture.decoded)."""
    from .decoded import ROLES, CycleDecoder
    return CycleDecoder({n: r for n, r in roles.items() if r in ROLES})


# --- the conversion --------------------------------------------------------------------

def convert(source: str | Path, target: str | Path, *, remap: dict[str, str] | None = None,
            ids: tuple[tuple[int, int], ...] | None = None, start_s: float | None = None,
            end_s: float | None = None, run_config_json: str | None = None,
            force: bool = False, decode: bool = True,
            progress: Callable[[str], None] | None = None) -> ConvertReport:
    src, dst = Path(source), Path(target)
    sfmt, dfmt = format_of(src, "IN"), format_of(dst, "OUT")
    remap = dict(remap or {})
    for name, v in (("start_s", start_s), ("end_s", end_s)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise CaptureError(f"{name} {v}: must be seconds >= 0 after IN's first frame")
    if start_s is not None and end_s is not None and not start_s < end_s:
        raise CaptureError(f"start_s {start_s} is not before end_s {end_s}")
    if run_config_json is not None and dfmt.suffix != ".mcap":
        raise CaptureError(f"a run configuration attaches to an MCAP capture only; "
                           f"OUT {dst} is {dfmt.title}")

    capture = None
    if sfmt.suffix == ".mcap":
        capture = Capture(src)           # also a rotated set by its base name
        src_files = capture.files
    else:
        if not src.is_file():
            raise CaptureError(f"IN {src}: no such file")
        src_files = [src]
    if any(dst.resolve() == f.resolve() for f in src_files):
        raise CaptureError(f"OUT {dst} is the input itself; write to another file")
    if dst.exists():
        if not force:
            raise CaptureError(f"OUT {dst} exists; force=True overwrites it")
        dst.unlink()      # SQLite would append to it, the others truncate anyway

    report = ConvertReport(str(src), str(dst), sfmt.title, dfmt.title)
    t_start = time.monotonic()

    # ---- the frames in, with the options applied
    if capture is not None:
        unknown = sorted(set(remap) - set(capture.channel_names()))
        if unknown:
            raise CaptureError(f"remap {', '.join(unknown)}: no such channel in {src} "
                               f"(channels: {', '.join(capture.channel_names()) or 'none'})")
        first = next(capture.frames(), None)
        if first is None:
            why = " (and it does not read as a complete MCAP file)" if capture.truncated else ""
            raise CaptureError(f"IN {src}: no raw CAN frames in it{why}; is it a capture?")
        if capture.truncated:
            report.notes.append(f"{src} is truncated (its recorder was killed?): converted what "
                                f"reads back")
        report.notes += capture.warnings()      # damage the reader stepped over
        total = sum(n for t, (_, n) in capture.topic_counts().items() if t in capture.raw_topics())
        start_ns = first.time_ns + round(start_s * 1e9) if start_s is not None else None
        end_ns = first.time_ns + round(end_s * 1e9) if end_s is not None else None
        frames_in = capture.frames(start_ns=start_ns, end_ns=end_ns)
        report_in_window_only = start_ns is not None or end_ns is not None
    else:
        total = None
        report_in_window_only = False

        def frames_in_gen():
            for msg in _read_python_can(src, sfmt, report):
                yield frame_from_message(msg, sfmt, report)
        frames_in = frames_in_gen()

    in_channels: set[str] = set()

    def selected() -> Iterator[CapturedFrame]:
        t0 = first.time_ns if capture is not None else None
        lo = round(start_s * 1e9) if start_s is not None else None
        hi = round(end_s * 1e9) if end_s is not None else None
        for f in frames_in:
            report.frames_in += 1
            if t0 is None:
                t0 = f.time_ns
            if not report_in_window_only:
                rel = f.time_ns - t0
                if (lo is not None and rel < lo) or (hi is not None and rel >= hi):
                    continue
            if ids is not None and not any(a <= f.arbitration_id <= b for a, b in ids):
                continue
            in_channels.add(f.channel)
            if remap:
                f = f._replace(channel=remap.get(f.channel, f.channel))
            report.frames_selected += 1
            yield f

    # ---- the output
    protocol_ids = ProtocolIds()
    any_fd = False
    numbers = None
    writer = pc_writer = decoder = None
    if dfmt.suffix == ".mcap":
        metadata, attachments, roles_in = _mcap_output_setup(capture, remap, run_config_json)
        writer = CaptureWriter(dst, metadata=metadata, attachments=attachments)
        if decode:
            decoder = _cycle_decoder(roles_in)
        if capture is not None:
            not_raw = {t: n for t, (_, n) in capture.topic_counts().items()
                       if t not in capture.raw_topics() and n}
            if not_raw:
                why = ("the decoded channels are decoded anew from the frames written"
                       if decoder is not None else "raw frames only")
                report.notes.append(f"{', '.join(f'{t} ({n})' for t, n in not_raw.items())} "
                                    f"not copied: {why}")
    else:
        if dfmt.channels == "numbers":
            numbers = ChannelNumbers(
                remap.get(n, n) for n in (capture.channel_names() if capture is not None else ()))
        dst.parent.mkdir(parents=True, exist_ok=True)
        pc_writer = _open_python_can_writer(dst, dfmt)

    last_progress = time.monotonic()
    first_out_ns = None
    try:
        for frame in selected():
            try:
                check_frame(frame)
            except CaptureError as exc:
                if not report.dropped["invalid frames (no CAN controller sends them)"]:
                    report.notes.append(f"first invalid frame: {exc}")
                report.dropped["invalid frames (no CAN controller sends them)"] += 1
                continue
            if writer is not None:
                if not 0 <= frame.time_ns < ROS2_TIME_LIMIT_NS:
                    report.dropped["frames dated outside 1970 .. 2038-01-19 (a ROS 2 time "
                                   "holds int32 seconds)"] += 1
                    continue
                writer.write_frame(frame)
                if decoder is not None:
                    for topic, type_name, t_ns, msg in decoder.feed(frame):
                        writer.write_message(topic, type_name, t_ns, msg)
                        report.decoded_messages += 1
            else:
                why, lost = frame_losses(frame, dfmt)
                if why is not None:
                    report.dropped[why] += 1
                    continue
                for what in lost:
                    report.lost[what] += 1
                msg = frame.to_message()
                msg.channel = (numbers.number(frame.channel) if numbers is not None else
                               frame.channel if dfmt.channels == "names" else None)
                if first_out_ns is None:
                    first_out_ns = frame.time_ns
                pc_writer.on_message_received(msg)
            report.frames_out += 1
            report.channels[frame.channel] = report.channels.get(frame.channel, 0) + 1
            any_fd |= frame.is_fd
            protocol_ids.see(frame)
            if progress is not None and not report.frames_in & 0xFFF:
                now = time.monotonic()
                if now - last_progress >= PROGRESS_INTERVAL_S:
                    last_progress = now
                    share = f" ({100 * report.frames_in / total:.0f} %)" if total else ""
                    progress(f"convert: {report.frames_in} frames read{share}, "
                             f"{report.frames_out} written")
        report.duration_s = time.monotonic() - t_start
        if writer is not None:
            if decoder is not None:
                for topic, type_name, t_ns, msg in decoder.finish():
                    writer.write_message(topic, type_name, t_ns, msg)
                    report.decoded_messages += 1
            final = {META_CONVERT: {"source": src.name, "source_format": sfmt.title,
                                    "frames_in": str(report.frames_in),
                                    "frames_out": str(report.frames_out),
                                    "dropped": json.dumps(dict(report.dropped)),
                                    "lost": json.dumps(dict(report.lost)),
                                    "remap": json.dumps(remap),
                                    "start_s": str(start_s), "end_s": str(end_s),
                                    "ids": str(ids)}}
            if capture is not None and capture.warnings():
                final[META_CONVERT]["source_damage"] = json.dumps(capture.warnings())
            if capture is None or META_CAPTURE not in capture.metadata:
                final[META_CAPTURE] = _inferred_capture_metadata(protocol_ids.ids, any_fd, src,
                                                                 sfmt)
            writer.close(final)
            writer = None
        else:
            _wait_for_sqlite_writer(pc_writer)
            pc_writer.stop()
            pc_writer = None
    except BaseException:
        # no half-written OUT that looks like a result
        for w in (writer, pc_writer):
            if w is not None:
                try:
                    w.close() if w is writer else w.stop()
                except Exception:
                    pass
        dst.unlink(missing_ok=True)
        raise

    if capture is not None and report_in_window_only:
        report.frames_in = total         # the index gave only the window's frames
    if report.frames_in == 0:
        report.notes.append(f"{src} held no frames a {sfmt.title} reader recognizes")
    if capture is None and (unknown_remap := sorted(set(remap) - in_channels)):
        report.notes.append(f"remap {', '.join(unknown_remap)}: no such channel in {src} "
                            f"(channels: {', '.join(sorted(in_channels)) or 'none'})")
    _channel_notes(report, dfmt, numbers, dst)
    if dfmt.suffix == ".asc" and first_out_ns is not None and first_out_ns % 1_000_000:
        report.notes.append(
            f"{dst} holds its start to 1 ms: read back, absolute times are "
            f"{(first_out_ns % 1_000_000) / 1000:.3f} us early (differences are kept)")
    return report


def _mcap_output_setup(capture, remap: dict[str, str], run_config_json: str | None):
    """(metadata, attachments, channel roles) of an MCAP OUT.

    From an MCAP IN its metadata and attachments, channel names renamed as
    --remap says (the rest comes at close: ``_inferred_capture_metadata``).
    --run-config replaces run_config.json and adds robot_bus.dbc.
    """
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[Attachment] = []
    roles: dict[str, str] = {}
    if capture is not None:
        metadata = {k: dict(v) for k, v in capture.metadata.items() if k != META_CONVERT}
        capture_meta = metadata.get(META_CAPTURE, {})
        if "channels" in capture_meta:
            capture_meta["channels"] = _renamed_json(capture_meta["channels"], remap)
            try:
                roles = {n: v.get("role") for n, v in json.loads(capture_meta["channels"]).items()}
            except (ValueError, AttributeError):
                roles = {}
        for key in ("frames", "interface_drops"):
            if key in metadata.get(META_RECORDER, {}):
                metadata[META_RECORDER][key] = _renamed_json(metadata[META_RECORDER][key], remap)
        attachments = [Attachment(n, _media_type(n), capture.attachment(n))
                       for n in capture.attachment_names()]
    if run_config_json is not None:
        from robot_bus.capture.recorder import capture_attachments
        new = capture_attachments(run_config_json)
        attachments = [a for a in attachments if a.name not in {b.name for b in new}] + new
    return metadata, attachments, roles


def _inferred_capture_metadata(ids_seen, any_fd, src: Path, sfmt: Format) -> dict[str, str]:
    from robot_bus.capture.recorder import software_version
    roles = channel_roles(ids_seen)
    channels = {n: {"role": roles[n], "interface": None, "channel": n, "port": None}
                for n in sorted(ids_seen)}
    return {"software_version": software_version(), "protocol_version": PROTOCOL_VERSION,
            "host": os.uname().nodename, "channels": json.dumps(channels, sort_keys=True),
            "fd": str(any_fd).lower(), "converted_from": f"{src.name} ({sfmt.title})",
            "roles_from": "the frames on each channel that decode as this protocol"}


def _channel_notes(report: ConvertReport, dfmt: Format, numbers, dst: Path) -> None:
    names = sorted(report.channels)
    if dfmt.channels == "none" and names:
        report.notes.append(f"{dst.suffix} holds no channel: {', '.join(names)} are one stream "
                            f"(read back as {DEFAULT_CHANNEL})")
    elif numbers is not None and names:
        report.channel_numbers = {n: numbers.numbers[n] + 1 for n in names}
        back = {n: f"can{numbers.numbers[n]}" for n in names}
        renamed = {n: b for n, b in back.items() if n != b}
        text = ", ".join(f"{n} = {numbers.numbers[n] + 1}" for n in names)
        note = f"{dst.suffix} holds channel numbers: {text}"
        if renamed:
            note += (" (read back as " + ", ".join(back[n] for n in names) + "; restore the "
                     "names with " + " ".join(f"--remap {n}={b}" for n, b in renamed.items())
                     + ")")
        report.notes.append(note)
