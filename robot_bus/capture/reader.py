"""Reading captures back: raw frames, decoded channels, metadata, attachments.

A complete file is read through its index (``mcap.reader.make_reader``).  A file
whose recorder was killed has no summary; it is read linearly with mcap's
``StreamReader`` up to the last whole record, and ``Capture.truncated`` says so.
A rotated set (``out_000.mcap``, ``out_001.mcap`` ...) opens as one capture by
its base name ``out.mcap``.
"""
from __future__ import annotations

import json
import re
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from .frames import CaptureError, CapturedFrame
from . import ros2

RAW_TYPES = (ros2.FRAME_TYPE, ros2.FD_FRAME_TYPE)


def capture_files(path: str | Path) -> list[Path]:
    """The file itself, or the files of a rotated set named by its base name."""
    path = Path(path)
    if path.is_file():
        return [path]
    pattern = re.compile(re.escape(path.stem) + r"_(\d{3,})" + re.escape(path.suffix) + "$")
    rotated = sorted(((int(m.group(1)), f) for f in path.parent.glob(f"{path.stem}_*{path.suffix}")
                      if (m := pattern.match(f.name))), key=lambda x: x[0])
    if rotated:
        return [f for _, f in rotated]
    raise CaptureError(f"{path}: no such capture (nor a rotated set {path.stem}_000{path.suffix} ...)")


@dataclass
class _FileContents:
    path: Path
    truncated: bool
    truncation_reason: str
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    message_counts: Counter = field(default_factory=Counter)   # channel id -> count
    start_ns: int | None = None
    end_ns: int | None = None


def _scan(path: Path) -> _FileContents:
    """Everything but the messages, from the summary; linearly if there is none."""
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and summary.statistics is not None:
                c = _FileContents(path, False, "")
                c.schemas, c.channels = dict(summary.schemas), dict(summary.channels)
                for m in reader.iter_metadata():
                    c.metadata[m.name] = dict(m.metadata)
                for a in reader.iter_attachments():
                    c.attachments[a.name] = a
                st = summary.statistics
                c.message_counts.update(st.channel_message_counts)
                if st.message_count:
                    c.start_ns, c.end_ns = st.message_start_time, st.message_end_time
                return c
        except (McapError, ValueError, EOFError, OSError, KeyError, AssertionError, struct.error):
            pass
    c = _FileContents(path, True, "")
    for record in _linear_records(path, c):
        if isinstance(record, Message):
            c.message_counts[record.channel_id] += 1
            c.start_ns = record.log_time if c.start_ns is None else min(c.start_ns, record.log_time)
            c.end_ns = record.log_time if c.end_ns is None else max(c.end_ns, record.log_time)
    return c


def _linear_records(path: Path, contents: _FileContents):
    """Records in file order up to the last whole one; notes schemas, channels, metadata."""
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    contents.schemas[record.id] = record
                elif isinstance(record, Channel):
                    contents.channels[record.id] = record
                elif isinstance(record, Metadata):
                    contents.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    contents.attachments[record.name] = record
                yield record
        except (McapError, ValueError, EOFError, OSError, KeyError, AssertionError, struct.error) as exc:
            contents.truncated = True
            contents.truncation_reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            return
    contents.truncated = False


class Capture:
    """A capture on disk: one MCAP file or a rotated set."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.files = capture_files(self.path)
        self._contents = [_scan(p) for p in self.files]

    # --- what is in it -------------------------------------------------------------

    @property
    def truncated(self) -> bool:
        return any(c.truncated for c in self._contents)

    @property
    def truncated_files(self) -> list[Path]:
        return [c.path for c in self._contents if c.truncated]

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name; a later file's record of the same name wins."""
        out: dict[str, dict[str, str]] = {}
        for c in self._contents:
            out.update(c.metadata)
        return out

    def attachment(self, name: str) -> bytes | None:
        for c in self._contents:
            if name in c.attachments:
                return c.attachments[name].data
        return None

    def attachment_names(self) -> list[str]:
        return sorted({n for c in self._contents for n in c.attachments})

    def json_attachment(self, name: str):
        data = self.attachment(name)
        return None if data is None else json.loads(data)

    def topic_counts(self) -> dict[str, tuple[str, int]]:
        """topic -> (schema name, messages)."""
        out: dict[str, list] = {}
        for c in self._contents:
            for cid, ch in c.channels.items():
                schema = c.schemas.get(ch.schema_id)
                entry = out.setdefault(ch.topic, [schema.name if schema else "", 0])
                entry[1] += c.message_counts.get(cid, 0)
        return {t: (s, n) for t, (s, n) in sorted(out.items())}

    @property
    def start_ns(self) -> int | None:
        starts = [c.start_ns for c in self._contents if c.start_ns is not None]
        return min(starts) if starts else None

    @property
    def end_ns(self) -> int | None:
        ends = [c.end_ns for c in self._contents if c.end_ns is not None]
        return max(ends) if ends else None

    def raw_topics(self) -> list[str]:
        return [t for t, (s, _) in self.topic_counts().items()
                if s in RAW_TYPES and ros2.parse_raw_topic(t) is not None]

    def channel_names(self) -> list[str]:
        return sorted({ros2.parse_raw_topic(t)[0] for t in self.raw_topics()})

    # --- messages ------------------------------------------------------------------

    def _messages(self, topics: Iterable[str] | None, start_ns: int | None, end_ns: int | None
                  ) -> Iterator[tuple[Channel, Schema | None, Message]]:
        wanted = set(topics) if topics is not None else None
        for c in self._contents:
            if c.truncated:
                for record in _linear_records(c.path, c):
                    if not isinstance(record, Message):
                        continue
                    ch = c.channels.get(record.channel_id)
                    if ch is None or (wanted is not None and ch.topic not in wanted):
                        continue
                    if start_ns is not None and record.log_time < start_ns:
                        continue
                    if end_ns is not None and record.log_time >= end_ns:
                        continue
                    yield ch, c.schemas.get(ch.schema_id), record
                continue
            with open(c.path, "rb") as f:
                reader = make_reader(f)
                for schema, ch, msg in reader.iter_messages(
                        topics=sorted(wanted) if wanted is not None else None,
                        starting_at=start_ns, ending_before=end_ns, log_time_order=True):
                    yield ch, schema, msg

    def frames(self, *, start_ns: int | None = None, end_ns: int | None = None,
               channels: Iterable[str] | None = None) -> Iterator[CapturedFrame]:
        """Raw frames in receive-time order (file order for a truncated file)."""
        topics = self.raw_topics()
        if channels is not None:
            keep = set(channels)
            topics = [t for t in topics if ros2.parse_raw_topic(t)[0] in keep]
        if not topics:
            return
        parsed = {t: ros2.parse_raw_topic(t) for t in topics}
        for ch, _schema, msg in self._messages(topics, start_ns, end_ns):
            _, is_fd, is_rx = parsed[ch.topic]
            frame = ros2.decode_frame(msg.data, is_fd=is_fd, is_rx=is_rx, log_time_ns=msg.log_time)
            if not frame.channel:
                frame = frame._replace(channel=parsed[ch.topic][0])
            yield frame

    def decoded(self, topics: Iterable[str]) -> Iterator[tuple[str, int, object]]:
        """(topic, log_time_ns, message object) of decoded (non-raw) channels."""
        for ch, schema, msg in self._messages(list(topics), None, None):
            if schema is None or schema.encoding != ros2.SCHEMA_ENCODING:
                continue
            decode = ros2.decoder_for(schema.name, schema.data.decode())
            yield ch.topic, msg.log_time, decode(msg.data)
