"""Reading captures back: raw frames, decoded channels, metadata, attachments.

Every read of an MCAP record goes through this module, and every way the bytes
can fail to be what the format says ends here as one ``CaptureError`` that
names the file, the record and what still reads (docs/capture.md, "Damaged
and truncated captures"):

- A complete file is read through its index (the summary, checked against its
  CRC).  Every chunk is checked (CRC, sizes) when the capture is opened; a
  damaged chunk, attachment or metadata record is stepped over (the index says
  where the next one is) and listed in ``Capture.damage`` with what was lost.
- A file without a usable index (a killed recorder's file has no summary; a
  damaged summary or footer) is read record by record.  If its data section
  ends properly the file is complete; if the file just stops, it is
  ``truncated``.  A damaged chunk, attachment, metadata record or header is
  stepped over as well when a record follows where its length says it ends;
  damage to the framing (a length, an opcode) is an error, since nothing
  after it can be found safely.
- Messages come out in log-time order (ties in file order) on every path,
  also across the files of a rotated set (``out_000.mcap``, ``out_001.mcap``
  ... open as one capture by their base name ``out.mcap``).
"""
from __future__ import annotations

import heapq
import io
import json
import re
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, Footer,
                          Header, MessageIndex, Metadata, MetadataIndex, Schema, Statistics,
                          SummaryOffset)

from .frames import CaptureError, CapturedFrame
from . import ros2

RAW_TYPES = (ros2.FRAME_TYPE, ros2.FD_FRAME_TYPE)
MCAP_MAGIC = b"\x89MCAP0\r\n"

_HEAD = struct.Struct("<BQ")                 # opcode, record length
_MESSAGE = struct.Struct("<HIQQ")            # channel id, sequence, log time, publish time
_FOOTER_SIZE = 9 + 8 + 8 + 4
_OPCODES = frozenset(int(o) for o in Opcode)
_USER_OPCODES = range(0x80, 0x100)           # the spec's own extensions: skipped
_MAX_UNCOMPRESSED = 1 << 30                  # a chunk claiming more is damaged, not read
_TOP_LEVEL = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata,
              Opcode.ATTACHMENT: Attachment, Opcode.HEADER: Header}
_SKIPPABLE = {Opcode.HEADER: "the header (profile and library name)",
              Opcode.METADATA: "a metadata record", Opcode.ATTACHMENT: "an attachment"}
_SUMMARY = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.STATISTICS: Statistics,
            Opcode.CHUNK_INDEX: ChunkIndex, Opcode.ATTACHMENT_INDEX: AttachmentIndex,
            Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset}

# What mcap's record parsers (mcap 1.6: data_stream.ReadDataStream, records.*.read) raise
# for bytes that are not a record: EndOfFile (an McapError) past the end, struct.error for
# a short field, UnicodeDecodeError for a string, OverflowError for a length >= 2**63.
_RECORD_ERRORS = (McapError, struct.error, UnicodeDecodeError, OverflowError)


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


# --- damage ------------------------------------------------------------------------------

class _Bad(Exception):
    """Bytes at ``offset`` that are not what the format says; becomes a Damage or a
    CaptureError (never leaves this module)."""

    def __init__(self, offset: int, what: str):
        super().__init__(what)
        self.offset = offset
        self.what = what


@dataclass(frozen=True)
class Damage:
    """A damaged part of a capture file that was stepped over."""
    path: Path
    offset: int                      # byte offset of the damaged record
    what: str                        # "chunk at byte 123456: CRC mismatch (...)"
    frames_lost: int | None = 0      # raw frames in it; None: unknown
    messages_lost: int | None = 0    # other messages (decoded channels, recorder stats)
    start_ns: int | None = None      # the time span of what was lost (chunks)
    end_ns: int | None = None
    lost: str = ""                   # what else was lost: "attachment run_config.json"
    action: str = "skipped"          # what the reader did about it

    def describe(self, origin_ns: int | None = None) -> str:
        if self.frames_lost is None:
            lost = "an unknown number of frames and messages lost"
        elif self.frames_lost or self.messages_lost:
            lost = f"{self.frames_lost} frames and {self.messages_lost} other messages lost"
        else:
            lost = self.lost + " lost" if self.lost else "nothing lost"
        if self.start_ns is not None and origin_ns is not None and (self.frames_lost or
                                                                    self.frames_lost is None):
            lost += (f" ({(self.start_ns - origin_ns) / 1e9:.3f} s to "
                     f"{(self.end_ns - origin_ns) / 1e9:.3f} s after the first message)")
        return f"{self.path}: {self.what}; {self.action}, {lost}"

    def to_json(self, origin_ns: int | None = None) -> dict:
        return {"path": str(self.path), "offset": self.offset, "what": self.what,
                "frames_lost": self.frames_lost, "messages_lost": self.messages_lost,
                "lost": self.lost, "start_ns": self.start_ns, "end_ns": self.end_ns,
                "text": self.describe(origin_ns)}


class _Strict(ReadDataStream):
    """A record body for mcap's parsers that refuses to read past its end (mcap's own
    stream returns what is there, so a length field pointing past the record, or a
    negative remainder, would go unnoticed)."""

    def __init__(self, body: bytes):
        super().__init__(io.BytesIO(body))
        self.size = len(body)

    def read(self, length: int) -> bytes:
        if length < 0 or self.count + length > self.size:
            raise EndOfFile()
        return super().read(length)


def _why(exc: BaseException) -> str:
    if isinstance(exc, EndOfFile):
        return "a field runs past the record's end"
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _kind(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"record (opcode 0x{opcode:02x})"


def _parse(cls, body: bytes, offset: int, opcode: int, where: str | None = None):
    """One record body through mcap's parser: the one place its errors are translated.
    ``where``: how to name the record (default: its kind and ``offset``)."""
    where = where or f"{_kind(opcode)} at byte {offset}"
    stream = _Strict(body)
    try:
        record = cls.read(stream)
    except _RECORD_ERRORS as exc:
        raise _Bad(offset, f"{where} is not a valid MCAP record ({_why(exc)})") from exc
    if stream.count != len(body):
        raise _Bad(offset, f"{where} is not a valid MCAP record (its fields take "
                           f"{stream.count} of its {len(body)} bytes)")
    return record


def _decompress(chunk: Chunk, offset: int) -> bytes:
    """A chunk's records, checked against its size and CRC."""
    where = f"chunk at byte {offset}"
    size = chunk.uncompressed_size
    if size > _MAX_UNCOMPRESSED:
        raise _Bad(offset, f"{where}: claims {size} bytes uncompressed (damaged size field)")
    if chunk.compression == "zstd":
        try:
            import zstandard
        except ImportError as exc:
            raise CaptureError(f"{where}: zstd compressed, and the zstandard package is not "
                               f"installed") from exc
        try:
            # a damaged frame header could ask for any amount of memory: compare first
            held = zstandard.frame_content_size(chunk.data)
            if held == -1:            # no size in the frame: grow with what decompresses
                data = zstandard.ZstdDecompressor().decompressobj().decompress(chunk.data)
            elif held != size:
                raise _Bad(offset, f"{where}: its zstd frame holds {held} bytes, its header "
                                   f"says {size}")
            else:
                data = zstandard.decompress(chunk.data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise _Bad(offset, f"{where}: zstd data damaged ({exc})") from exc
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError as exc:
            raise CaptureError(f"{where}: lz4 compressed, and the lz4 package is not "
                               f"installed") from exc
        try:
            data = lz4.frame.decompress(chunk.data)
        except RuntimeError as exc:      # lz4.frame's only error type for bad input
            raise _Bad(offset, f"{where}: lz4 data damaged ({exc})") from exc
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise _Bad(offset, f"{where}: unknown compression {chunk.compression!r} (damaged "
                           f"header?)")
    if len(data) != size:
        raise _Bad(offset, f"{where}: {len(data)} bytes uncompressed, its header says {size}")
    if chunk.uncompressed_crc:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise _Bad(offset, f"{where}: CRC mismatch (recorded 0x{chunk.uncompressed_crc:08x}, "
                               f"computed 0x{crc:08x})")
    return data


def _chunk_messages(data: bytes, offset: int, channels: set[int] | None = None,
                    start_ns: int | None = None, end_ns: int | None = None,
                    records: dict | None = None) -> list[tuple[int, int, bytes]]:
    """(log time, channel id, payload) of a chunk's messages, in file order; with
    ``records``, its Schema and Channel records go into records[Schema] / [Channel]."""
    out = []
    pos, n = 0, len(data)
    head, message = _HEAD.unpack_from, _MESSAGE.unpack_from
    while pos < n:
        if n - pos < 9:
            raise _Bad(offset, f"chunk at byte {offset}: its last record is cut off")
        opcode, length = head(data, pos)
        body = pos + 9
        end = body + length
        if end > n:
            raise _Bad(offset, f"chunk at byte {offset}: the record at {pos} in it runs past "
                               f"its end")
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE.size:
                raise _Bad(offset, f"chunk at byte {offset}: message at {pos} in it is "
                                   f"{length} bytes, shorter than a message header")
            cid, _seq, log_time, _pub = message(data, body)
            if ((channels is None or cid in channels) and
                    (start_ns is None or log_time >= start_ns) and
                    (end_ns is None or log_time < end_ns)):
                out.append((log_time, cid, data[body + _MESSAGE.size:end]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            if records is not None:
                cls = Schema if opcode == Opcode.SCHEMA else Channel
                r = _parse(cls, data[body:end], offset, opcode,
                           f"chunk at byte {offset}: {_kind(opcode)} at {pos} in it")
                records[cls][r.id] = r
        elif opcode not in _USER_OPCODES:
            raise _Bad(offset, f"chunk at byte {offset}: {_kind(opcode)} at {pos} in it does "
                               f"not belong in a chunk")
        pos = end
    return out


def _read_at(f, offset: int, n: int, size: int, what: str) -> bytes:
    if offset < 0 or n < 0 or offset + n > size:
        raise _Bad(max(offset, 0), f"{what} at byte {offset} lies outside the file "
                                   f"({size} bytes)")
    f.seek(offset)
    data = f.read(n)
    if len(data) != n:
        raise _Bad(offset, f"{what} at byte {offset}: the file ended while reading it")
    return data


def _record_at(f, offset: int, size: int, opcode: int, length: int | None = None):
    """The body of the record of ``opcode`` at ``offset`` (an index's pointer); ``length``:
    what the index says the whole record takes."""
    what = _kind(opcode)
    head = _read_at(f, offset, 9, size, what)
    op, n = _HEAD.unpack(head)
    if op != opcode:
        raise _Bad(offset, f"{what} at byte {offset}: the index points at a "
                           f"{_kind(op)} (damaged record or index)")
    if length is not None and n + 9 != length:
        raise _Bad(offset, f"{what} at byte {offset}: {n + 9} bytes long, the index says "
                           f"{length}")
    body = _read_at(f, offset + 9, n, size, what)
    return body


# --- one file ------------------------------------------------------------------------------

@dataclass
class _Chunk:
    """Where intact messages are: a chunk, or (unchunked files) a run of top-level messages."""
    offset: int
    length: int                      # the record (or run) in bytes
    start_ns: int
    end_ns: int
    channels: frozenset | None       # channel ids in it (None: unknown)
    chunked: bool = True


@dataclass
class _FileContents:
    path: Path
    size: int
    truncated: bool = False
    truncation_reason: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    message_counts: Counter = field(default_factory=Counter)   # channel id -> count
    start_ns: int | None = None
    end_ns: int | None = None
    chunks: list[_Chunk] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    orphans: int = 0                 # messages naming no channel record

    def raw_channel(self, cid: int) -> bool:
        ch = self.channels.get(cid)
        if ch is None:
            return False
        schema = self.schemas.get(ch.schema_id)
        return (schema is not None and schema.name in RAW_TYPES
                and ros2.parse_raw_topic(ch.topic) is not None)

    def note_messages(self, cid_times: Iterable[tuple[int, int, bytes]]) -> tuple[int, int, set]:
        lo = hi = None
        ids = set()
        for t, cid, _ in cid_times:
            if cid not in self.channels:
                self.orphans += 1
                continue
            ids.add(cid)
            self.message_counts[cid] += 1
            lo = t if lo is None or t < lo else lo
            hi = t if hi is None or t > hi else hi
        if lo is not None:
            self.start_ns = lo if self.start_ns is None else min(self.start_ns, lo)
            self.end_ns = hi if self.end_ns is None else max(self.end_ns, hi)
        return lo, hi, ids


def _check_magic(path: Path, f, size: int) -> None:
    head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        what = "it is empty" if not head else f"it starts with {head!r}"
        raise CaptureError(f"{path} is not an MCAP file ({what}; an MCAP file starts with "
                           f"{MCAP_MAGIC!r}); convert a candump/ASC/BLF log with "
                           f"`robot-emu convert`")


def _scan(path: Path) -> _FileContents:
    """Everything but the messages, and where the intact messages are."""
    try:
        f = open(path, "rb")
    except IsADirectoryError as exc:
        raise CaptureError(f"{path} is a directory, not a capture (give an .mcap file)") from exc
    with f:
        size = f.seek(0, io.SEEK_END)
        f.seek(0)
        _check_magic(path, f, size)
        try:
            return _scan_indexed(path, f, size)
        except _NoIndex as no_index:
            return _scan_linear(path, f, size, no_index.reason)


class _NoIndex(Exception):
    """No usable index: read linearly.  ``reason`` is None when the file simply has none."""

    def __init__(self, reason: str | None):
        super().__init__(reason)
        self.reason = reason


def _scan_indexed(path: Path, f, size: int) -> _FileContents:
    """From the summary; every chunk, attachment and metadata record checked."""
    footer_at = size - len(MCAP_MAGIC) - _FOOTER_SIZE
    if footer_at < len(MCAP_MAGIC) or _read_at(f, size - 8, 8, size, "end") != MCAP_MAGIC:
        raise _NoIndex(None)          # no end: a killed recorder's file
    try:
        body = _record_at(f, footer_at, size, Opcode.FOOTER, _FOOTER_SIZE)
        footer: Footer = _parse(Footer, body, footer_at, Opcode.FOOTER)
    except _Bad as bad:
        raise _NoIndex(f"footer at byte {footer_at} is damaged ({bad.what})") from bad
    if footer.summary_start == 0:
        raise _NoIndex(None)
    if not len(MCAP_MAGIC) < footer.summary_start <= footer_at:
        raise _NoIndex(f"footer at byte {footer_at} points to a summary at byte "
                       f"{footer.summary_start}, outside the file")
    if footer.summary_crc:
        covered = _read_at(f, footer.summary_start, footer_at + 25 - footer.summary_start, size,
                           "summary")
        crc = zlib.crc32(covered)
        if crc != footer.summary_crc:
            raise _NoIndex(f"summary at byte {footer.summary_start}: CRC mismatch (recorded "
                           f"0x{footer.summary_crc:08x}, computed 0x{crc:08x})")
    c = _FileContents(path, size)
    stats = None
    chunk_indexes: list[ChunkIndex] = []
    attachment_indexes: list[AttachmentIndex] = []
    metadata_indexes: list[MetadataIndex] = []
    try:
        summary = _read_at(f, footer.summary_start, footer_at - footer.summary_start, size,
                           "summary")
        pos = 0
        while pos < len(summary):
            at = footer.summary_start + pos
            if len(summary) - pos < 9:
                raise _Bad(at, f"summary record at byte {at} is cut off")
            opcode, length = _HEAD.unpack_from(summary, pos)
            end = pos + 9 + length
            if end > len(summary):
                raise _Bad(at, f"{_kind(opcode)} at byte {at} runs past the summary's end")
            cls = _SUMMARY.get(opcode)
            if cls is not None:
                r = _parse(cls, summary[pos + 9:end], at, opcode)
                if cls is Schema:
                    c.schemas[r.id] = r
                elif cls is Channel:
                    c.channels[r.id] = r
                elif cls is Statistics:
                    stats = r
                elif cls is ChunkIndex:
                    chunk_indexes.append(r)
                elif cls is AttachmentIndex:
                    attachment_indexes.append(r)
                elif cls is MetadataIndex:
                    metadata_indexes.append(r)
            elif opcode not in _USER_OPCODES and opcode not in _OPCODES:
                raise _Bad(at, f"{_kind(opcode)} at byte {at} is not an MCAP record type")
            pos = end
    except _Bad as bad:
        raise _NoIndex(f"summary: {bad.what}") from bad
    if stats is None:
        raise _NoIndex(None if not chunk_indexes else "summary has no statistics record")
    if stats.message_count and not chunk_indexes or stats.channel_count and not c.channels:
        raise _NoIndex(None)          # messages outside chunks, or channels not repeated
    previous_end = len(MCAP_MAGIC)
    for ci in sorted(chunk_indexes, key=lambda x: x.chunk_start_offset):
        if not (previous_end <= ci.chunk_start_offset and
                ci.chunk_start_offset + ci.chunk_length <= footer.summary_start):
            raise _NoIndex(f"summary: chunk index points to byte {ci.chunk_start_offset}, "
                           f"outside the data section or into another chunk")
        previous_end = ci.chunk_start_offset + ci.chunk_length
    for ch in c.channels.values():
        if ch.schema_id and ch.schema_id not in c.schemas:
            raise _NoIndex(f"summary: channel {ch.id} ({ch.topic}) names schema "
                           f"{ch.schema_id}, which it does not hold")

    for ai in attachment_indexes:
        try:
            body = _record_at(f, ai.offset, size, Opcode.ATTACHMENT, ai.length)
            a: Attachment = _parse(Attachment, body, ai.offset, Opcode.ATTACHMENT)
            _check_attachment_crc(body, ai.offset)
            if a.name != ai.name:
                raise _Bad(ai.offset, f"attachment at byte {ai.offset} is named {a.name!r}, "
                                      f"its index says {ai.name!r}")
            c.attachments.setdefault(a.name, a)
        except _Bad as bad:
            c.damage.append(Damage(path, bad.offset, bad.what, lost=f"attachment {ai.name}"))
    for mi in metadata_indexes:
        try:
            body = _record_at(f, mi.offset, size, Opcode.METADATA, mi.length)
            m: Metadata = _parse(Metadata, body, mi.offset, Opcode.METADATA)
            if m.name != mi.name:
                raise _Bad(mi.offset, f"metadata at byte {mi.offset} is named {m.name!r}, its "
                                      f"index says {mi.name!r}")
            c.metadata[m.name] = dict(m.metadata)
        except _Bad as bad:
            c.damage.append(Damage(path, bad.offset, bad.what, lost=f"metadata {mi.name}"))

    c.message_counts.update(stats.channel_message_counts)
    for ci in sorted(chunk_indexes, key=lambda x: x.chunk_start_offset):
        offset = ci.chunk_start_offset
        try:
            body = _record_at(f, offset, size, Opcode.CHUNK, ci.chunk_length)
            chunk: Chunk = _parse(Chunk, body, offset, Opcode.CHUNK)
            if (chunk.compression, len(chunk.data), chunk.uncompressed_size) != (
                    ci.compression, ci.compressed_size, ci.uncompressed_size):
                raise _Bad(offset, f"chunk at byte {offset}: its header says "
                                   f"{chunk.compression or 'uncompressed'!r}, {len(chunk.data)} "
                                   f"-> {chunk.uncompressed_size} bytes, its index "
                                   f"{ci.compression or 'uncompressed'!r}, "
                                   f"{ci.compressed_size} -> {ci.uncompressed_size}")
            _decompress(chunk, offset)
        except _Bad as bad:
            frames, messages = _lost_in(f, size, c, ci)
            c.damage.append(Damage(path, offset, bad.what, frames, messages,
                                   ci.message_start_time, ci.message_end_time))
            continue
        ids = frozenset(ci.message_index_offsets) or None
        c.chunks.append(_Chunk(offset, ci.chunk_length, ci.message_start_time,
                               ci.message_end_time, ids))
    if c.chunks:
        with_messages = [k for k in c.chunks if k.channels is None or k.channels]
        if len(c.chunks) == len(chunk_indexes):
            if stats.message_count:
                c.start_ns, c.end_ns = stats.message_start_time, stats.message_end_time
        elif with_messages:
            c.start_ns = min(k.start_ns for k in with_messages)
            c.end_ns = max(k.end_ns for k in with_messages)
    return c


def _check_attachment_crc(body: bytes, offset: int) -> None:
    (crc,) = struct.unpack_from("<I", body, len(body) - 4)
    if crc:
        computed = zlib.crc32(memoryview(body)[:-4])
        if computed != crc:
            raise _Bad(offset, f"attachment at byte {offset}: CRC mismatch (recorded "
                               f"0x{crc:08x}, computed 0x{computed:08x})")


def _lost_in(f, size: int, c: _FileContents, ci: ChunkIndex) -> tuple[int | None, int | None]:
    """(raw frames, other messages) of a damaged chunk, from its message indexes (outside
    the chunk, so usually intact); (None, None) when those do not read either."""
    counts = {}
    try:
        for cid, offset in ci.message_index_offsets.items():
            body = _record_at(f, offset, size, Opcode.MESSAGE_INDEX)
            mi: MessageIndex = _parse(MessageIndex, body, offset, Opcode.MESSAGE_INDEX)
            if mi.channel_id != cid or any(not ci.message_start_time <= t <= ci.message_end_time
                                           or not 0 <= o < ci.uncompressed_size
                                           for t, o in mi.records):
                return None, None
            counts[cid] = len(mi.records)
    except _Bad:
        return None, None
    for cid, n in counts.items():
        c.message_counts[cid] = max(0, c.message_counts[cid] - n)
    frames = sum(n for cid, n in counts.items() if c.raw_channel(cid))
    return frames, sum(counts.values()) - frames


def _scan_linear(path: Path, f, size: int, no_index: str | None) -> _FileContents:
    """Record by record from the start: a file without a (usable) index.

    A damaged chunk, attachment, metadata record or header is stepped over when a record
    header follows where its length says it ends (a chunk's fields must also add up to
    that length); damage to the framing itself ends the read: an error, since nothing
    after it can be found safely."""
    c = _FileContents(path, size)
    records = {Schema: c.schemas, Channel: c.channels}
    run: _Chunk | None = None         # top-level messages since the last other record
    lost: dict | None = None          # the damaged chunk whose message indexes follow
    data_end = None
    has_end = size >= 16 and _read_at(f, size - 8, 8, size, "end") == MCAP_MAGIC
    pos = len(MCAP_MAGIC)
    f.seek(pos)
    while True:
        rec_end = pos                 # where the record being read ends, once known
        if pos == size:
            c.truncated = True
            c.truncation_reason = f"it ends at byte {pos}, after a whole record, with no data end"
            break
        try:
            head = f.read(9)
            if len(head) < 9:
                if has_end:
                    raise _Bad(pos, f"record at byte {pos} is cut off by the end of the file")
                c.truncated = True
                c.truncation_reason = f"its last record, at byte {pos}, is cut off"
                break
            opcode, length = _HEAD.unpack(head)
            if opcode not in _OPCODES and opcode not in _USER_OPCODES:
                raise _Bad(pos, f"record at byte {pos} is not a valid MCAP record (opcode "
                                f"0x{opcode:02x})")
            end = pos + 9 + length
            rec_end = end
            if end > size:
                if has_end or not _plausibly_cut(f, pos, opcode, length, size):
                    raise _Bad(pos, f"{_kind(opcode)} at byte {pos} claims {length} bytes, past "
                                    f"the end of the file (damaged length)")
                c.truncated = True
                c.truncation_reason = f"its last record ({_kind(opcode)} at byte {pos}) is cut off"
                break
            body = f.read(length)
            if lost is not None and opcode != Opcode.MESSAGE_INDEX:
                c.damage.append(_lost_chunk(c, lost))
                lost = None
            if opcode == Opcode.DATA_END:
                data_end = pos
                break                 # the rest is the summary, which did not serve
            if opcode == Opcode.MESSAGE:
                if length < _MESSAGE.size:
                    raise _Bad(pos, f"message at byte {pos} is {length} bytes, shorter than a "
                                    f"message header")
                cid, _seq, t, _pub = _MESSAGE.unpack_from(body)
                if run is None:
                    run = _Chunk(pos, 0, t, t, None, chunked=False)
                    c.chunks.append(run)
                run.length = end - run.offset
                run.start_ns, run.end_ns = min(run.start_ns, t), max(run.end_ns, t)
                c.note_messages([(t, cid, b"")])
                pos = end
                continue
            run = None
            if opcode == Opcode.CHUNK:
                chunk = _parse(Chunk, body, pos, opcode)      # the framing: else an error
                try:
                    msgs = _chunk_messages(_decompress(chunk, pos), pos, records=records)
                except _Bad as bad:
                    _check_next(f, bad, end, size, has_end)
                    lost = {"bad": bad, "start": chunk.message_start_time,
                            "end": chunk.message_end_time, "frames": 0, "messages": 0,
                            "indexed": False}
                    pos = end
                    continue
                lo, hi, ids = c.note_messages(msgs)
                if lo is not None:
                    c.chunks.append(_Chunk(pos, end - pos, lo, hi, frozenset(ids)))
            elif opcode == Opcode.MESSAGE_INDEX and lost is not None:
                _count_lost(c, lost, body, pos)
            elif opcode in _TOP_LEVEL:
                if opcode == Opcode.HEADER and pos != len(MCAP_MAGIC):
                    raise _Bad(pos, f"header at byte {pos}: a second header")
                try:
                    r = _parse(_TOP_LEVEL[opcode], body, pos, opcode)
                except _Bad as bad:
                    if opcode not in _SKIPPABLE:
                        raise
                    # nothing else points into it: past it if a record follows
                    _check_next(f, bad, end, size, has_end)
                    c.damage.append(Damage(path, pos, bad.what, lost=_SKIPPABLE[opcode]))
                    pos = end
                    continue
                if opcode == Opcode.SCHEMA:
                    c.schemas[r.id] = r
                elif opcode == Opcode.CHANNEL:
                    c.channels[r.id] = r
                elif opcode == Opcode.METADATA:
                    c.metadata[r.name] = dict(r.metadata)
                elif opcode == Opcode.ATTACHMENT:
                    try:
                        _check_attachment_crc(body, pos)
                        c.attachments.setdefault(r.name, r)
                    except _Bad as bad:
                        _check_next(f, bad, end, size, has_end)
                        c.damage.append(Damage(path, pos, bad.what, lost=f"attachment {r.name}"))
            elif opcode == Opcode.FOOTER:
                raise _Bad(pos, f"footer at byte {pos} comes before the data end")
            pos = end
        except _Bad as bad:
            if not has_end and rec_end <= size and _only_zeros(f, rec_end, size):
                # the last record of a file without an end (a power cut can leave it
                # zeroed): truncated there
                c.truncated = True
                c.truncation_reason = f"its last record is damaged ({bad.what})"
                break
            raise _damaged(c, bad, no_index) from None
    if lost is not None:
        c.damage.append(_lost_chunk(c, lost))
    chunk_lost = any(d.start_ns is not None for d in c.damage)
    for ch in [ch for ch in c.channels.values() if ch.schema_id and ch.schema_id not in c.schemas]:
        if not chunk_lost:
            raise _damaged(c, _Bad(0, f"channel {ch.id} ({ch.topic}) names schema "
                                      f"{ch.schema_id}, which the file does not hold"),
                           no_index)
        # its schema was in a damaged chunk: what it carried cannot be read as what it is
        n = c.message_counts.pop(ch.id, 0)
        del c.channels[ch.id]
        raw = ros2.parse_raw_topic(ch.topic) is not None
        c.damage.append(Damage(path, 0, f"channel {ch.id} ({ch.topic}) names schema "
                                        f"{ch.schema_id}, which a damaged chunk held",
                               n if raw else 0, 0 if raw else n, c.start_ns, c.end_ns))
    if no_index is None and data_end is not None and not has_end:
        no_index = (f"the file ends inside its summary (after its data end at byte "
                    f"{data_end})")
    if no_index is not None:
        c.damage.append(Damage(path, 0, no_index, 0, 0, lost="nothing",
                               action="read record by record instead"))
    return c


def _check_next(f, bad: _Bad, end: int, size: int, has_end: bool) -> None:
    """Raise ``bad`` unless a record header (or the end of the file) follows at ``end``:
    then the damaged record's length is what its fields say, and stepping over is safe."""
    f.seek(end)
    head = f.read(9)
    if len(head) == 9:
        opcode, length = _HEAD.unpack(head)
        if ((opcode in _OPCODES or opcode in _USER_OPCODES)
                and (end + 9 + length <= size or not has_end)):
            f.seek(end)
            return
    elif not (has_end and head):
        f.seek(end)
        return
    raise bad


def _count_lost(c: _FileContents, lost: dict, body: bytes, pos: int) -> None:
    """A message index after a damaged chunk: what the chunk held."""
    try:
        mi: MessageIndex = _parse(MessageIndex, body, pos, Opcode.MESSAGE_INDEX)
    except _Bad:
        lost["indexed"] = None
        return
    if lost["indexed"] is None:
        return
    lost["indexed"] = True
    if mi.records:
        lost["start"] = min([lost["start"]] + [t for t, _ in mi.records])
        lost["end"] = max([lost["end"]] + [t for t, _ in mi.records])
    if c.raw_channel(mi.channel_id):
        lost["frames"] += len(mi.records)
    elif mi.channel_id in c.channels:
        lost["messages"] += len(mi.records)
    else:                             # a channel the damaged chunk itself introduced
        lost["indexed"] = None


def _lost_chunk(c: _FileContents, lost: dict) -> Damage:
    bad = lost["bad"]
    known = lost["indexed"] is True
    return Damage(c.path, bad.offset, bad.what, lost["frames"] if known else None,
                  lost["messages"] if known else None, lost["start"], lost["end"])


def _plausibly_cut(f, pos: int, opcode: int, length: int, size: int) -> bool:
    """A record running past the end of a file without one: cut off by a killed writer,
    unless its own fields contradict its length (then the length is damaged)."""
    if opcode == Opcode.MESSAGE_INDEX:
        f.seek(pos + 9 + 2)
        raw = f.read(4)
        if len(raw) < 4:
            return True
        (n,) = struct.unpack("<I", raw)
        return n % 16 == 0 and 6 + n == length
    if opcode != Opcode.CHUNK:
        return True
    f.seek(pos + 9)
    head = f.read(8 + 8 + 8 + 4 + 4)
    if len(head) < 32:
        return True
    (clen,) = struct.unpack_from("<I", head, 28)
    if clen > 16:
        return False
    f.seek(pos + 9 + 32 + clen)
    raw = f.read(8)
    if len(raw) < 8:
        return True
    (data_length,) = struct.unpack("<Q", raw)
    return 32 + clen + 8 + data_length == length


def _only_zeros(f, pos: int, size: int) -> bool:
    f.seek(pos)
    while True:
        block = f.read(1 << 20)
        if not block:
            return True
        if block.count(0) != len(block):
            return False


def _damaged(c: _FileContents, bad: _Bad, no_index: str | None) -> CaptureError:
    """Damage a linear read cannot step over: the error says what still reads."""
    if bad.offset <= len(MCAP_MAGIC):
        return CaptureError(f"{c.path}: {bad.what}")
    frames = sum(n for cid, n in c.message_counts.items() if c.raw_channel(cid))
    why = (f"the file has no usable index ({no_index})" if no_index else
           "the file has no index (its writer did not finish it)")
    if frames:
        span = f" ({(c.end_ns - c.start_ns) / 1e9:.3f} s)" if c.end_ns is not None else ""
        before = (f"the {frames} frames before it{span} are intact (to read them, cut the file "
                  f"there: head -c {bad.offset} {c.path.name} > intact.mcap)")
    else:
        before = "no frame before it"
    return CaptureError(f"{c.path}: {bad.what}; nothing after byte {bad.offset} can be found "
                        f"safely, since {why}; {before}")


# --- the capture ------------------------------------------------------------------------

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
    def damage(self) -> list[Damage]:
        """Damaged parts stepped over (chunks, attachments, metadata, an unusable index)."""
        return [d for c in self._contents for d in c.damage]

    @property
    def frames_lost(self) -> int | None:
        """Raw frames in damaged parts (None: unknown how many)."""
        lost = [d.frames_lost for d in self.damage]
        return None if None in lost else sum(lost)

    @property
    def first_loss(self) -> Damage | None:
        """The damaged chunk whose frames begin earliest; None: no frame was lost."""
        lossy = [d for d in self.damage if d.start_ns is not None
                 and (d.frames_lost is None or d.frames_lost)]
        return min(lossy, key=lambda d: d.start_ns) if lossy else None

    @property
    def intact_until_ns(self) -> int | None:
        """Every frame before this time reads back; None: no frame was lost."""
        first = self.first_loss
        return None if first is None else first.start_ns

    def warnings(self) -> list[str]:
        """One line per damaged part stepped over, for a ``warning:`` on stderr."""
        origin = self.start_ns
        starts = [d.start_ns for d in self.damage if d.start_ns is not None]
        if starts:
            origin = min(starts + ([origin] if origin is not None else []))
        out = [d.describe(origin) for d in self.damage]
        orphans = sum(c.orphans for c in self._contents)
        if orphans:
            out.append(f"{self.path}: {orphans} messages name no channel record: left out")
        return out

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
        """topic -> (schema name, messages that read back)."""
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
        """The capture's channels: raw topics' namespaces, and for topics in the default
        namespace (ros2_socketcan's ``/from_can_bus``) the frame_ids their frames carry."""
        names = {ros2.parse_raw_topic(t)[0] for t in self.raw_topics()}
        if "" in names:
            names.discard("")
            names |= {f.channel for f in self.frames(_topics=[
                t for t in self.raw_topics() if not ros2.parse_raw_topic(t)[0]])}
        return sorted(names)

    # --- messages ------------------------------------------------------------------

    def _load(self, index: int, chunk: _Chunk, channels, start_ns, end_ns):
        """A chunk's (or run's) wanted messages, read again and checked again."""
        c = self._contents[index]
        try:
            with open(c.path, "rb") as f:
                if chunk.chunked:
                    body = _record_at(f, chunk.offset, c.size, Opcode.CHUNK, chunk.length)
                    data = _decompress(_parse(Chunk, body, chunk.offset, Opcode.CHUNK),
                                       chunk.offset)
                    return _chunk_messages(data, chunk.offset, channels, start_ns, end_ns)
                data = _read_at(f, chunk.offset, chunk.length, c.size, "message")
            out = []
            pos = 0
            while pos < len(data):
                _op, length = _HEAD.unpack_from(data, pos)
                cid, _seq, t, _pub = _MESSAGE.unpack_from(data, pos + 9)
                end = pos + 9 + length
                if (channels is None or cid in channels) and (
                        start_ns is None or t >= start_ns) and (end_ns is None or t < end_ns):
                    out.append((t, cid, data[pos + 9 + _MESSAGE.size:end]))
                pos = end
            return out
        except (_Bad, struct.error) as bad:
            raise CaptureError(f"{c.path}: {bad} (it read back when the capture was opened: "
                               f"has the file changed since?)") from None

    def _messages(self, topics: Iterable[str] | None, start_ns: int | None, end_ns: int | None
                  ) -> Iterator[tuple[int, int, int, int, bytes]]:
        """(log time, file index, chunk offset, channel id, payload) in log-time order,
        ties in file order (file, chunk, place in the chunk), over every file."""
        wanted = set(topics) if topics is not None else None
        todo = []
        ids_by_file = []
        for i, c in enumerate(self._contents):
            ids = {cid for cid, ch in c.channels.items() if wanted is None or ch.topic in wanted}
            ids_by_file.append(ids)
            if not ids:
                continue
            for k in c.chunks:
                if end_ns is not None and k.start_ns >= end_ns:
                    continue
                if start_ns is not None and k.end_ns < start_ns:
                    continue
                if k.channels is not None and not (k.channels & ids):
                    continue
                todo.append((k.start_ns, i, k.offset, k))
        todo.sort(key=lambda x: x[:3])
        heap: list = []
        push, pop = heapq.heappush, heapq.heappop
        j, n = 0, len(todo)
        while j < n or heap:
            # a chunk may hold messages older than those already queued: load every chunk
            # that starts no later than the oldest queued message before yielding it
            while j < n and (not heap or todo[j][0] <= heap[0][0]):
                _, i, offset, k = todo[j]
                j += 1
                for place, (t, cid, data) in enumerate(
                        self._load(i, k, ids_by_file[i], start_ns, end_ns)):
                    push(heap, (t, i, offset, place, cid, data))
            if heap:
                t, i, offset, _place, cid, data = pop(heap)
                yield t, i, offset, cid, data

    def frames(self, *, start_ns: int | None = None, end_ns: int | None = None,
               channels: Iterable[str] | None = None,
               _topics: list[str] | None = None) -> Iterator[CapturedFrame]:
        """Raw frames in receive-time (log time) order; frames of one time in file order.
        A frame's channel is its topic's namespace, or on a default-namespace topic its
        frame_id (``ros2.parse_raw_topic``)."""
        topics = self.raw_topics() if _topics is None else _topics
        keep = None
        if channels is not None:
            keep = set(channels)
            topics = [t for t in topics if ros2.parse_raw_topic(t)[0] in keep
                      or not ros2.parse_raw_topic(t)[0]]
        if not topics:
            return
        per_file = [{cid: ros2.parse_raw_topic(ch.topic) for cid, ch in c.channels.items()
                     if c.raw_channel(cid)} for c in self._contents]
        decode = ros2.decode_frame
        for t, i, offset, cid, data in self._messages(topics, start_ns, end_ns):
            name, is_fd, is_rx = per_file[i][cid]
            try:
                frame = decode(data, is_fd=is_fd, is_rx=is_rx, log_time_ns=t)
            except CaptureError as exc:
                c = self._contents[i]
                raise CaptureError(f"{c.path}: message on {c.channels[cid].topic} at log time "
                                   f"{t} ns (in the record at byte {offset}) is not a CAN "
                                   f"frame: {exc}") from None
            if name:
                if frame.channel != name:
                    frame = frame._replace(channel=name)
            elif not frame.channel:
                frame = frame._replace(channel=ros2.CHANNEL_FOR_EMPTY_FRAME_ID)
            if keep is not None and frame.channel not in keep:
                continue
            yield frame

    def decoded(self, topics: Iterable[str]) -> Iterator[tuple[str, int, object]]:
        """(topic, log_time_ns, message object) of decoded (non-raw) channels."""
        decoders: dict[tuple[int, int], object] = {}
        for t, i, offset, cid, data in self._messages(list(topics), None, None):
            c = self._contents[i]
            ch = c.channels[cid]
            schema = c.schemas.get(ch.schema_id)
            if schema is None or schema.encoding != ros2.SCHEMA_ENCODING:
                continue
            key = (i, schema.id)
            decode = decoders.get(key)
            if decode is None:
                decode = decoders[key] = ros2.schema_decoder(schema.name, schema.data,
                                                             f"{c.path}: schema {schema.name!r}")
            yield ch.topic, t, ros2.decode_message(decode, data, f"{c.path}: message on "
                                                                 f"{ch.topic} at log time {t} ns")
