"""Writing captures: raw frames and decoded channels into MCAP.

Crash safety: messages collect in a chunk that goes to the file when it
exceeds ``chunk_size_bytes`` or is older than ``flush_interval_s``, whichever
comes first, and the file is unbuffered, so a chunk written is in the kernel.
A recorder killed with SIGKILL loses at most that last open chunk; what came
before reads back (``reader.iter_frames`` reads a file without its summary).
A clean close (Ctrl-C, SIGTERM) writes the summary and index.

Rotation (like python-can's SizedRotatingLogger): with ``max_bytes`` or
``max_duration_s`` a new file ``<stem>_001.mcap``, ``<stem>_002.mcap`` ... is
started when the current one is full (``max_bytes`` counts the messages, not the
metadata and attachments each file starts with); each file carries the same
metadata and attachments, so each one describes itself.
"""
from __future__ import annotations

import json
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from ..compat import CompatError, mcap_chunk_builder_class, mcap_install_chunk_builder
from .frames import CaptureError, CapturedFrame
from . import ros2

DEFAULT_CHUNK_SIZE_BYTES = 256 * 1024
DEFAULT_FLUSH_INTERVAL_S = 0.25
PROFILE = "ros2"
LIBRARY = "robot-emu capture"

COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


@dataclass(frozen=True)
class Attachment:
    name: str
    media_type: str
    data: bytes
    log_time_ns: int | None = None     # None: when it is written


@dataclass
class WriterStats:
    frames: int = 0
    messages: int = 0
    files: list[Path] = field(default_factory=list)
    frames_by_topic: dict[str, int] = field(default_factory=dict)


class _WriteThrough:
    """A file whose every write goes to the kernel at once (mcap would buffer a raw file)."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._offset = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._offset += n
        return len(data)

    def tell(self) -> int:
        return self._offset

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


ChunkBuilder = mcap_chunk_builder_class()
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # opcode, record length, channel, sequence, log, publish


class _FastChunkBuilder(ChunkBuilder):
    """mcap's ChunkBuilder with a one-struct-call message path.

    mcap's own path builds a Message object and writes it field by field
    (about 10 us a frame, most of the recorder's time).  This writes the same
    bytes (MCAP spec: Message record) into one bytearray.  The tests read
    every file back with the mcap library.
    """

    def __init__(self) -> None:
        super().__init__()
        self.buffer = bytearray()

    @property
    def count(self):
        return len(self.buffer)

    def end(self):
        data = bytes(self.buffer)
        self.buffer.clear()
        return data

    def _append_record(self, record) -> None:
        rb = RecordBuilder()
        record.write(rb)
        self.buffer += rb.end()

    def add_channel(self, channel) -> None:
        self._append_record(channel)

    def add_schema(self, schema) -> None:
        self._append_record(schema)

    def add_message(self, message) -> None:
        self.add_raw(message.channel_id, message.sequence, message.log_time,
                     message.publish_time, message.data)

    def add_raw(self, channel_id: int, sequence: int, log_time: int, publish_time: int,
                data: bytes) -> None:
        if self.num_messages == 0:
            self.message_start_time = log_time
        elif log_time < self.message_start_time:
            self.message_start_time = log_time
        if log_time > self.message_end_time:
            self.message_end_time = log_time
        index = self.message_indices.get(channel_id)
        if index is None:
            index = self.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, len(self.buffer)))
        self.num_messages += 1
        self.buffer += _MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence,
                                          log_time, publish_time)
        self.buffer += data

    def reset(self):
        self.message_end_time = 0
        self.message_indices.clear()
        self.message_start_time = 0
        self.buffer.clear()
        self.num_messages = 0


def _install_fast_path(w: Writer):
    """(chunk builder, statistics, finalize) of a Writer, or None if mcap changed inside
    (then mcap's own path writes; ``robot_bus.compat.check`` says what changed)."""
    try:
        return mcap_install_chunk_builder(w, _FastChunkBuilder())
    except CompatError:
        return None


def rotated_path(path: Path, index: int) -> Path:
    return path.with_name(f"{path.stem}_{index:03d}{path.suffix}")


class CaptureWriter:
    """Raw frames (``write_frame``) and decoded messages (``write_message``) into MCAP."""

    def __init__(self, path: str | Path, *, metadata: Mapping[str, Mapping[str, str]] | None = None,
                 attachments: Sequence[Attachment] = (),
                 chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
                 flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
                 compression: str = "zstd", max_bytes: int | None = None,
                 max_duration_s: float | None = None, clock=time.monotonic):
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise CaptureError(f"{self.path}: an MCAP capture's name ends in .mcap")
        if compression not in COMPRESSIONS:
            raise CaptureError(f"compression {compression!r}: use one of {', '.join(COMPRESSIONS)}")
        if chunk_size_bytes < 1024:
            raise CaptureError(f"chunk size {chunk_size_bytes} B is below 1024 B")
        if flush_interval_s <= 0:
            raise CaptureError(f"flush interval {flush_interval_s} s must be > 0")
        if max_bytes is not None and max_bytes < 4 * chunk_size_bytes:
            raise CaptureError(f"rotation size {max_bytes} B must hold at least four chunks "
                               f"({4 * chunk_size_bytes} B)")
        if max_duration_s is not None and max_duration_s <= 0:
            raise CaptureError(f"rotation time {max_duration_s} s must be > 0")
        self.metadata = {k: dict(v) for k, v in (metadata or {}).items()}
        self.attachments = list(attachments)
        self.chunk_size_bytes = chunk_size_bytes
        self.flush_interval_s = flush_interval_s
        self.compression = COMPRESSIONS[compression]
        self.max_bytes = max_bytes
        self.max_duration_s = max_duration_s
        self.rotating = max_bytes is not None or max_duration_s is not None
        self.stats = WriterStats()
        self._clock = clock
        self._file_index = 0
        self._writer: Writer | None = None
        self._closed = False
        self._open_next()

    # --- files ---------------------------------------------------------------------

    def _open_next(self) -> None:
        path = rotated_path(self.path, self._file_index) if self.rotating else self.path
        self._file_index += 1
        path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = _WriteThrough(path)
        w = Writer(self._stream, chunk_size=self.chunk_size_bytes, compression=self.compression)
        w.start(profile=PROFILE, library=LIBRARY)
        self._writer = w
        self._fast = _install_fast_path(w)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple, int] = {}
        self._topic_channels: dict[str, int] = {}
        self._file_started = self._clock()
        self._last_flush = self._file_started
        self._first_log_ns: int | None = None
        self.stats.files.append(path)
        now_ns = time.time_ns()
        for name, values in self.metadata.items():
            w.add_metadata(name, values)
        for a in self.attachments:
            self._write_attachment(a, now_ns)
        self._header_bytes = self._stream.tell()   # rotation size counts what comes after

    def _write_attachment(self, a: Attachment, now_ns: int) -> None:
        log_ns = a.log_time_ns if a.log_time_ns is not None else now_ns
        self._writer.add_attachment(create_time=now_ns, log_time=log_ns, name=a.name,
                                    media_type=a.media_type, data=a.data)

    def add_attachment(self, attachment: Attachment, *, every_file: bool = False) -> None:
        """An attachment into the current file (and, ``every_file``, into later rotated ones);
        for what is known only at the end, such as the nodes' fault records."""
        if self._closed:
            raise CaptureError(f"{self.path}: closed; nothing can be attached any more")
        if every_file:
            self.attachments.append(attachment)
        self._write_attachment(attachment, time.time_ns())

    def _schema(self, type_name: str, text: str) -> int:
        sid = self._schemas.get(type_name)
        if sid is None:
            sid = self._writer.register_schema(type_name, ros2.SCHEMA_ENCODING, text.encode())
            self._schemas[type_name] = sid
        return sid

    def _raw_channel(self, frame: CapturedFrame) -> int:
        key = (frame.channel, frame.is_fd, frame.is_rx)
        cid = self._channels.get(key)
        if cid is None:
            topic, type_name, schema_text = ros2.raw_channel_of(frame)
            sid = self._schema(type_name, schema_text)
            cid = self._writer.register_channel(topic, ros2.MESSAGE_ENCODING, sid)
            self._channels[key] = cid
        return cid

    def _topic_channel(self, topic: str, type_name: str) -> int:
        cid = self._topic_channels.get(topic)
        if cid is None:
            sid = self._schema(type_name, ros2.DECODED_SCHEMAS[type_name])
            cid = self._writer.register_channel(topic, ros2.MESSAGE_ENCODING, sid)
            self._topic_channels[topic] = cid
        return cid

    # --- writing -------------------------------------------------------------------

    def write_frame(self, frame: CapturedFrame) -> None:
        cid = self._raw_channel(frame)
        t = frame.time_ns
        seq = self.stats.frames & 0xFFFFFFFF
        fast = self._fast
        if fast is None:
            self._writer.add_message(cid, t, ros2.encode_frame(frame), t, seq)
        else:
            # what Writer.add_message does, without a Message object per frame
            builder, st, maybe_finalize = fast
            if st.message_count == 0 or t < st.message_start_time:
                st.message_start_time = t
            if t > st.message_end_time:
                st.message_end_time = t
            st.channel_message_counts[cid] += 1
            st.message_count += 1
            builder.add_raw(cid, seq, t, t, ros2.encode_frame(frame))
            maybe_finalize()
        self.stats.frames += 1
        if self._first_log_ns is None:
            self._first_log_ns = t
        self.poll()

    def write_message(self, topic: str, type_name: str, time_ns: int, message: dict) -> None:
        cid = self._topic_channel(topic, type_name)
        data = ros2.encoder_for(type_name)(message)
        self._writer.add_message(cid, time_ns, data, time_ns, 0)
        self.stats.messages += 1
        self._after_write(time_ns)

    def _after_write(self, time_ns: int) -> None:
        if self._first_log_ns is None:
            self._first_log_ns = time_ns
        self.poll()

    def poll(self) -> None:
        """Close the open chunk when it is too old; rotate when the file is full.

        Call it also when nothing arrives, so an idle bus still gets its last
        frames onto disk within ``flush_interval_s``.
        """
        if self._closed:
            return
        now = self._clock()
        if now - self._last_flush >= self.flush_interval_s:
            self._writer.flush()
            self._last_flush = now
        if self.rotating:
            full = (self.max_bytes is not None and
                    self._stream.tell() - self._header_bytes >= self.max_bytes)
            old = self.max_duration_s is not None and now - self._file_started >= self.max_duration_s
            if full or old:
                self._finish_file()
                self._open_next()

    def add_metadata(self, name: str, values: Mapping[str, str], *, every_file: bool = False) -> None:
        """Metadata into the current file (and, ``every_file``, into later rotated ones)."""
        values = {str(k): str(v) for k, v in values.items()}
        if every_file:
            self.metadata[name] = values
        self._writer.add_metadata(name, values)

    def _finish_file(self) -> None:
        self._writer.finish()
        self._stream.close()

    def close(self, final_metadata: Mapping[str, Mapping[str, str]] | None = None) -> list[Path]:
        """Write the summary and index; returns the files written."""
        if not self._closed:
            for name, values in (final_metadata or {}).items():
                self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})
            self._finish_file()
            self._closed = True
        return list(self.stats.files)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def json_attachment(name: str, value) -> Attachment:
    return Attachment(name, "application/json", json.dumps(value, indent=1, sort_keys=True).encode())
