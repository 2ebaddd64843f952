"""Hostile and damaged captures (docs/capture.md, "Damaged and truncated captures").

Bytes flipped in a real capture (made in process) give, for `capture info`,
`convert` and `replay`, either one `error: ...` line and exit status 2 or a
result with one `warning:` line per damaged part and what it cost; frames come
out in log-time order (ties in file order) from indexed, truncated and rotated
captures; and a bounded fuzz of flips and cuts raises nothing but CaptureError.
"""
from __future__ import annotations

import contextlib
import io
import random
import re
import signal
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer

from robot_bus.capture import CaptureError, ros2
from robot_bus.capture.frames import CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.capture.writer import CaptureWriter
from robot_bus.transport import bus_config
from robot_emu.capture_run import record_in_process
from robot_emu.cli import build_parser, main
from robot_emu.commands.capture import capture_info
from robot_bus.capture.convert import convert
from robot_emu.commands.replay import prepare_plan
from conftest import short_run

CHUNK, MESSAGE_INDEX, DATA_END, SCHEMA, CHANNEL = 0x06, 0x07, 0x0F, 0x03, 0x04
STATISTICS, CHUNK_INDEX, FOOTER, ATTACHMENT, METADATA, HEADER = 0x0B, 0x08, 0x02, 0x09, 0x0C, 0x01


def small_config(duration_s: float = 0.1):
    """A short run over virtual buses with a move of 1 degree (within every drive's limits)."""
    return short_run(duration_s, 0.02, 0.06, move_by_deg=1.0, limit_speed=False,
                     bus=bus_config("virtual"))


@pytest.fixture(scope="module")
def real(tmp_path_factory) -> Path:
    """A real capture, complete and indexed, with small chunks (many of them)."""
    path = tmp_path_factory.mktemp("hostile") / "run.mcap"
    _, reports, _ = record_in_process(small_config(), path, chunk_size_bytes=4096)
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    return path


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level record, walked without the reader."""
    out, pos = [], 8
    while pos < len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, length))
        pos += 9 + length
    assert pos == len(data) - 8
    return out


def first(data: bytes, opcode: int, after: int = 0, nth: int = 0) -> int:
    return [o for o, op, _ in records(data) if op == opcode and o > after][nth]


def flipped(data: bytes, offsets, path: Path, mask: int = 0xFF) -> Path:
    d = bytearray(data)
    for o in offsets:
        d[o] ^= mask
    path.write_bytes(bytes(d))
    return path


def cli(capsys, *argv) -> tuple[int, str, list[str]]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err.splitlines()


def chunk_frames(data: bytes, offset: int) -> tuple[int, int]:
    """(raw frames, other messages) in the chunk at ``offset``, by the mcap library."""
    chunk = Chunk.read(ReadDataStream(io.BytesIO(data[offset + 9:])))
    topics = {}
    for o, op, n in records(data):            # the summary repeats every channel
        if op == CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(data[o + 9:o + 9 + n])))
            topics[ch.id] = ch.topic
    frames = messages = 0
    for r in breakup_chunk(chunk):
        if isinstance(r, Message):
            raw = ros2.parse_raw_topic(topics.get(r.channel_id, "")) is not None
            frames += raw
            messages += not raw
    return frames, messages


def assert_one_error_line(rc, err, path):
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("error: ") and str(path) in err[0], err


def assert_ran_with_warnings(rc, err, path, *needles):
    assert rc == 0, err
    # the reader's warnings name the file (convert adds its own about the format)
    warnings = [line for line in err if line.startswith(f"warning: {path}: ")]
    for needle in needles:
        assert any(needle in line for line in warnings), (needle, err)
    return warnings


# --- one flipped spot at a time ------------------------------------------------------------

def test_a_damaged_chunk_is_stepped_over_and_what_it_held_is_counted(real, tmp_path, capsys):
    data = real.read_bytes()
    full = list(Capture(real).frames())
    chunk = first(data, CHUNK, nth=20)
    lost_frames, lost_messages = chunk_frames(data, chunk)
    assert lost_frames > 10
    bad = flipped(data, [chunk + 9 + 60, chunk + 9 + 61, chunk + 9 + 90], tmp_path / "chunk.mcap")

    cap = Capture(bad)
    got = list(cap.frames())
    assert not cap.truncated and cap.frames_lost == lost_frames
    assert len(got) == len(full) - lost_frames
    assert set(got) <= set(full) and got == [f for f in full if f in set(got)]
    (warning,) = cap.warnings()
    assert warning.startswith(f"{bad}: chunk at byte {chunk}: ")
    assert f"skipped, {lost_frames} frames and {lost_messages} other messages lost" in warning

    rc, out, err = cli(capsys, "capture", "info", bad)
    assert_ran_with_warnings(rc, err, bad, f"chunk at byte {chunk}")
    assert f"DAMAGED ({lost_frames} frames lost)" in out
    rc, out, err = cli(capsys, "convert", bad, tmp_path / "out.log")
    assert_ran_with_warnings(rc, err, bad, f"{lost_frames} frames")
    assert f"{len(got)} frames in" in out
    rc, out, err = cli(capsys, "replay", bad, "--interface", "virtual", "--dry-run")
    assert_ran_with_warnings(rc, err, bad, f"chunk at byte {chunk}")
    assert f"{len(got)} of {len(got)} frames" in "\n".join(err)


@pytest.mark.parametrize("where", ["schema", "channel", "statistics", "chunk index",
                                   "footer", "summary offset"])
def test_a_damaged_summary_is_read_around_and_nothing_is_lost(real, tmp_path, capsys, where):
    data = real.read_bytes()
    data_end = first(data, DATA_END)
    at = {"schema": first(data, SCHEMA, after=data_end) + 12,
          "channel": first(data, CHANNEL, after=data_end) + 12,
          "statistics": first(data, STATISTICS) + 10,
          "chunk index": first(data, CHUNK_INDEX, nth=3) + 9 + 16,
          "footer": len(data) - 8 - 29 + 9 + 2,            # summary_start
          "summary offset": first(data, 0x0E) + 10}[where]
    bad = flipped(data, [at], tmp_path / "summary.mcap")
    cap = Capture(bad)
    assert list(cap.frames()) == list(Capture(real).frames())
    assert cap.metadata == Capture(real).metadata and not cap.truncated
    (warning,) = cap.warnings()
    assert "read record by record instead, nothing lost" in warning
    rc, out, err = cli(capsys, "capture", "info", bad, "--json")
    assert_ran_with_warnings(rc, err, bad, "nothing lost")


@pytest.mark.parametrize("where, lost", [("attachment", "attachment run_config.json"),
                                         ("metadata", "metadata robot_emu.capture")])
def test_a_damaged_attachment_or_metadata_record_is_named_and_left_out(real, tmp_path, capsys,
                                                                      where, lost):
    data = real.read_bytes()
    at = {"attachment": data.index(b'"pacing"'),
          "metadata": data.index(b"robot_emu.capture") + 3}[where]
    bad = flipped(data, [at], tmp_path / f"{where}.mcap", mask=0x01)
    cap = Capture(bad)
    assert len(list(cap.frames())) == len(list(Capture(real).frames()))
    (warning,) = cap.warnings()
    assert f"skipped, {lost} lost" in warning
    rc, out, err = cli(capsys, "capture", "info", bad)
    assert_ran_with_warnings(rc, err, bad, lost)


def test_flips_in_fields_nothing_reads_change_nothing(real, tmp_path):
    data = real.read_bytes()
    chunk = first(data, CHUNK, nth=5)
    spots = [first(data, HEADER) + 14,                    # the writer's library name
             chunk + 9 + 2,                               # chunk header's start time (index has it)
             first(data, MESSAGE_INDEX, nth=4) + 9 + 10]  # an intact chunk's message index
    bad = flipped(data, spots, tmp_path / "quiet.mcap", mask=0x01)
    cap = Capture(bad)
    assert list(cap.frames()) == list(Capture(real).frames()) and cap.warnings() == []


def test_damage_to_the_framing_without_an_index_is_one_error_that_says_what_still_reads(
        real, tmp_path, capsys):
    data = real.read_bytes()
    chunk = first(data, CHUNK, nth=30)
    # the summary's CRC-covered bytes (no index) and a chunk's length (no way past it)
    bad = flipped(data, [chunk + 1, first(data, STATISTICS) + 10], tmp_path / "both.mcap",
                  mask=0x01)
    before = sum(chunk_frames(data, o)[0] for o, op, _ in records(data)
                 if op == CHUNK and o < chunk)
    for argv in (("capture", "info", bad, "--json"), ("convert", bad, tmp_path / "x.log"),
                 ("replay", bad, "--interface", "virtual", "--dry-run")):
        rc, out, err = cli(capsys, *argv)
        assert_one_error_line(rc, err, bad)
        assert f"chunk at byte {chunk} is not a valid MCAP record" in err[0]
        assert "no usable index (summary at byte" in err[0]
        assert f"the {before} frames before it" in err[0] and "head -c" in err[0]
    assert not (tmp_path / "x.log").exists()
    # what the error says works: the file cut there reads those frames
    cut = tmp_path / "intact.mcap"
    size = int(re.search(r"head -c (\d+)", err[0]).group(1))
    cut.write_bytes(bad.read_bytes()[:size])
    assert len(list(Capture(cut).frames())) == before


def test_a_killed_recorders_file_with_a_damaged_chunk_is_read_around_it(real, tmp_path, capsys):
    data = real.read_bytes()
    cut = data[:first(data, DATA_END) * 2 // 3]
    clean = tmp_path / "killed_clean.mcap"
    clean.write_bytes(cut)
    whole = list(Capture(clean).frames())
    assert Capture(clean).truncated and Capture(clean).warnings() == []
    chunk = [o for o, op, _ in records(data) if op == CHUNK and o < len(cut)][10]
    lost_frames, lost_messages = chunk_frames(data, chunk)
    bad = flipped(cut, [chunk + 9 + 80], tmp_path / "killed.mcap")
    cap = Capture(bad)
    assert cap.truncated and cap.frames_lost == lost_frames
    assert len(list(cap.frames())) == len(whole) - lost_frames
    rc, out, err = cli(capsys, "capture", "info", bad)
    assert_ran_with_warnings(rc, err, bad, f"chunk at byte {chunk}: ",
                             f"{lost_frames} frames and {lost_messages} other messages lost")
    assert "TRUNCATED" in out and "DAMAGED" in out
    # its length damaged too: no way past it
    worse = flipped(cut, [chunk + 9 + 80, chunk + 2], tmp_path / "killed2.mcap")
    rc, _out, err = cli(capsys, "capture", "info", worse)
    assert_one_error_line(rc, err, worse)
    assert "no index (its writer did not finish it)" in err[0]


def test_a_zeroed_tail_after_a_power_cut_is_a_truncation(real, tmp_path):
    data = real.read_bytes()
    chunks = [o for o, op, _ in records(data) if op == CHUNK]
    cut = data[:chunks[12]] + bytes(5000)
    path = tmp_path / "zeros.mcap"
    path.write_bytes(cut)
    cap = Capture(path)
    assert cap.truncated and len(list(cap.frames())) == sum(
        chunk_frames(data, o)[0] for o in chunks[:12])


def test_a_frame_id_that_is_not_utf8_is_a_capture_error():
    payload = bytearray(ros2.encode_frame(CapturedFrame(10**18, "vcan0", 0x80, b"\0\0\0\0")))
    payload[17] = 0xFF
    with pytest.raises(CaptureError, match="not UTF-8"):
        ros2.decode_frame(bytes(payload), is_fd=False)


def test_a_schema_that_does_not_parse_is_one_error_line(tmp_path, capsys):
    """mcap_ros2's parser raises (and prints to stderr); `capture plot` says it once."""
    path = tmp_path / "schema.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start("ros2", "test")
        sid = w.register_schema(ros2.JOINT_STATE_TYPE, "ros2msg", b"float64[] po$ition\n")
        cid = w.register_channel("/robot_emu/joint_states", "cdr", sid)
        w.add_message(cid, 10**18, b"\x00\x01\x00\x00" + bytes(8), 10**18)
        w.finish()
    rc, _out, err = cli(capsys, "capture", "plot", path)
    assert_one_error_line(rc, err, path)
    assert "not a ROS 2 message definition" in err[0]


# --- time order -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def disordered(real) -> list[CapturedFrame]:
    """The real capture's frames with receive times jittered by +-0.5 ms or more (as a
    recorder of two buses sees them: its file order is not time order) and every 7th
    frame at the time of the one before it (ties)."""
    rng = random.Random(7)
    frames = list(Capture(real).frames())
    # at least 4 frame gaps of jitter, however the recorded run was paced
    gaps = sorted(b.time_ns - a.time_ns for a, b in zip(frames, frames[1:]))
    jitter_ns = max(500_000, 4 * gaps[len(gaps) // 2])
    out = []
    for i, f in enumerate(frames):
        t = f.time_ns + rng.randint(-jitter_ns, jitter_ns)
        if i % 7 == 0 and out and f._replace(time_ns=out[-1].time_ns) != out[-1]:
            t = out[-1].time_ns        # a tie (not with a twin: the frames stay distinct)
        out.append(f._replace(time_ns=t))
    assert len(set(out)) == len(out)
    assert sum(a.time_ns > b.time_ns for a, b in zip(out, out[1:])) > len(out) // 4
    return out


def in_time_order(frames):
    """Stable: frames of one time in the order they were written."""
    return sorted(frames, key=lambda f: f.time_ns)


def write(frames, path: Path, **options) -> Path:
    with CaptureWriter(path, chunk_size_bytes=2048, **options) as w:
        for f in frames:
            w.write_frame(f)
    return path


def test_frames_come_out_in_time_order_with_ties_in_file_order(disordered, tmp_path):
    path = write(disordered, tmp_path / "whole.mcap")
    assert list(Capture(path).frames()) == in_time_order(disordered)
    window = list(Capture(path).frames(start_ns=disordered[500].time_ns,
                                       end_ns=disordered[900].time_ns))
    assert window == [f for f in in_time_order(disordered)
                      if disordered[500].time_ns <= f.time_ns < disordered[900].time_ns]


def test_a_capture_cut_at_many_offsets_recovers_a_prefix_in_time_order(disordered, tmp_path):
    path = write(disordered, tmp_path / "whole.mcap")
    data = path.read_bytes()
    data_end = first(data, DATA_END)
    rng = random.Random(3)
    cuts = sorted(set(range(9, data_end + 200, max(1, data_end // 60)))
                  | {rng.randrange(9, len(data)) for _ in range(20)})
    previous = 0
    for cut in cuts:
        piece = tmp_path / "cut.mcap"
        piece.write_bytes(data[:cut])
        cap = Capture(piece)
        got = list(cap.frames())
        assert all(a.time_ns <= b.time_ns for a, b in zip(got, got[1:])), cut
        assert len(set(got)) == len(got), cut
        # a prefix of what was written (whole chunks), in time order, ties in file order
        assert got == in_time_order(disordered[:len(got)]), cut
        assert len(got) >= previous, cut
        previous = len(got)
        assert cap.truncated == (cut < data_end + 13), cut      # DataEnd: 13 bytes
    assert previous == len(disordered)


def test_a_rotated_set_comes_out_in_time_order_across_its_files(disordered, tmp_path):
    base = tmp_path / "rot.mcap"
    write(disordered, base, max_bytes=16 * 1024)
    files = sorted(tmp_path.glob("rot_*.mcap"))
    assert len(files) > 3
    assert list(Capture(base).frames()) == in_time_order(disordered)
    # the last file cut inside its last chunk, as a killed recorder leaves it
    last = files[-1].read_bytes()
    files[-1].write_bytes(last[:[o for o, op, _ in records(last) if op == CHUNK][-1] + 20])
    got = list(Capture(base).frames())
    assert Capture(base).truncated and 0 < len(got) < len(disordered)
    assert got == in_time_order(disordered[:len(got)])


# --- fuzz -----------------------------------------------------------------------------------

class Hang(BaseException):
    """Not an Exception: nothing under test can catch it."""


@contextlib.contextmanager
def deadline(seconds: float):
    def on_alarm(_signum, _frame):
        raise Hang(f"no answer within {seconds} s")
    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@pytest.fixture(scope="module")
def fuzz_target(real, tmp_path_factory):
    data = real.read_bytes()
    recs = records(data)
    regions = {"anywhere": (0, len(data)),
               "first records": (0, first(data, CHUNK) + 100),
               "summary": (first(data, DATA_END), len(data)),
               "tail": (len(data) - 80, len(data))}
    heads = [o for o, op, _ in recs if op in (CHUNK, MESSAGE_INDEX)]
    return data, regions, heads, tmp_path_factory.mktemp("fuzz")


flips = st.lists(st.tuples(st.sampled_from(["anywhere", "first records", "summary", "tail",
                                            "chunk head"]),
                           st.integers(0, 2**31), st.integers(1, 255)), max_size=6)


@settings(max_examples=80, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(flips=flips, cut=st.one_of(st.none(), st.floats(0.0, 1.0)),
       command=st.sampled_from(["info", "convert", "replay"]))
def test_fuzz_flips_and_cuts_raise_only_capture_errors(fuzz_target, flips, cut, command):
    data, regions, heads, tmp = fuzz_target
    d = bytearray(data)
    for region, n, mask in flips:
        if region == "chunk head":
            at = heads[n % len(heads)] + n % 80
        else:
            lo, hi = regions[region]
            at = lo + n % (hi - lo)
        if at < len(d):
            d[at] ^= mask
    if cut is not None:
        d = d[:int(cut * len(d))]
    path = tmp / "fuzzed.mcap"
    path.write_bytes(bytes(d))
    out_log = tmp / "fuzzed.log"
    with deadline(30):
        for run in (lambda: capture_info(path),
                    lambda: convert(path, out_log, force=True),
                    lambda: prepare_plan(build_parser().parse_args(
                        ["replay", str(path), "--interface", "virtual", "--dry-run"]))):
            try:
                run()
            except CaptureError as exc:
                assert str(path) in str(exc) and "\n" not in str(exc), exc
        argv = {"info": ["capture", "info", str(path), "--json"],
                "convert": ["convert", str(path), str(out_log), "--force"],
                "replay": ["replay", str(path), "--interface", "virtual", "--dry-run"]}[command]
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            rc = main(argv)
    lines = err.getvalue().splitlines()
    if rc == 2:
        assert len(lines) == 1 and lines[0].startswith("error: "), lines
    else:
        assert rc == 0, lines
