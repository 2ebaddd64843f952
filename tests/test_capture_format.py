"""The MCAP capture format: raw-frame CDR against mcap_ros2's own serializer,
read-back through the mcap library, truncated files, rotation."""
from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings, strategies as st
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from robot_bus.capture import ros2
from robot_bus.capture.frames import FD_LENGTHS, CaptureError, CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.capture.writer import CaptureWriter, json_attachment, rotated_path

T0 = 1_765_000_000_123_456_789


def frames_strategy():
    fd = st.builds(lambda n, ident, ext, brs, esi, ch, t, rx: CapturedFrame(
        t, ch, ident if ext else ident & 0x7FF, bytes(range(n)), True, ext, brs, esi, False,
        False, rx),
        st.sampled_from(FD_LENGTHS), st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(),
        st.booleans(), st.sampled_from(["vcan0", "vcan1", "robot_bus", "can10"]),
        st.integers(0, 2**31 * 10**9 - 1), st.booleans())
    classic = st.builds(lambda n, ident, ext, err, ch, t: CapturedFrame(
        t, ch, ident if ext else ident & 0x7FF, bytes(reversed(range(n))), False, ext, False,
        False, err, False),
        st.integers(0, 8), st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(),
        st.sampled_from(["vcan0", "plant_bus"]), st.integers(0, 2**31 * 10**9 - 1))
    return st.one_of(fd, classic)


def reference_cdr(f: CapturedFrame) -> bytes:
    """The same message through mcap_ros2's generic serializer (an independent encoder)."""
    name, schema = ((ros2.FD_FRAME_TYPE, ros2.FD_FRAME_SCHEMA) if f.is_fd else
                    (ros2.FRAME_TYPE, ros2.FRAME_SCHEMA))
    msg = {"header": ros2.header(f.time_ns, ros2.frame_id_for(f.channel, f.bitrate_switch,
                                                              f.error_state_indicator)),
           "id": f.arbitration_id, "is_extended": f.is_extended, "is_error": f.is_error}
    if f.is_fd:
        msg.update(len=len(f.data), data=list(f.data))
    else:
        msg.update(is_rtr=f.is_remote, dlc=len(f.data), data=list(f.data.ljust(8, b"\0")))
    return serialize_dynamic(name, schema)[name](msg)


@settings(max_examples=300, deadline=None)
@given(frames_strategy())
def test_raw_frame_cdr_is_byte_identical_to_mcap_ros2_and_round_trips(frame):
    payload = ros2.encode_frame(frame)
    assert payload == reference_cdr(frame)
    assert ros2.decode_frame(payload, is_fd=frame.is_fd, is_rx=frame.is_rx) == frame


def test_a_frame_that_does_not_fit_is_refused_by_name():
    with pytest.raises(CaptureError, match="does not fit a ROS 2 CAN message"):
        ros2.encode_frame(CapturedFrame(2**31 * 10**9, "vcan0", 0x80, b"1234", True))


def test_topics_and_frame_id_flags():
    assert ros2.raw_topic("vcan0", True) == "/vcan0/from_can_bus_fd"
    assert ros2.raw_topic("vcan0", False) == "/vcan0/from_can_bus"
    assert ros2.raw_topic("can1", True, is_rx=False) == "/can1/to_can_bus_fd"
    assert ros2.parse_raw_topic("/can1/to_can_bus_fd") == ("can1", True, False)
    assert ros2.parse_raw_topic("/robot_emu/joint_states") is None
    assert ros2.parse_frame_id("vcan0 brs esi") == ("vcan0", True, True)
    with pytest.raises(CaptureError, match="unknown flag tokens"):
        ros2.parse_frame_id("vcan0 fast")


def _some_frames(n, t0=T0, step_ns=1000):
    ids = itertools.cycle([(0x080, 4), (0x200, 64), (0x181, 12), (0x701, 1)])
    for i, (ident, length) in zip(range(n), ids):
        yield CapturedFrame(t0 + i * step_ns, "vcan0", ident, bytes([i & 0xFF]) * length,
                            length > 8, False, length > 8)


def test_capture_reads_back_with_the_mcap_library_and_foxglove_decoders(tmp_path):
    path = tmp_path / "c.mcap"
    frames = list(_some_frames(2000))
    with CaptureWriter(path, metadata={"robot_emu.capture": {"protocol_version": "1.0"}},
                       attachments=[json_attachment("run_config.json", {"pacing": "lockstep"})],
                       chunk_size_bytes=8192) as w:
        for f in frames:
            w.write_frame(f)
        w.write_message("/robot_emu/joint_states", ros2.JOINT_STATE_TYPE, T0,
                        {"header": ros2.header(T0), "name": ["a1"], "position": [0.5],
                         "velocity": [], "effort": [1.5]})
    # the plain mcap library with its ROS 2 decoder (what rosbag2/Foxglove tooling use)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary.statistics.message_count == 2001
        got = [(c.topic, m.id, bytes(m.data)[:getattr(m, "dlc", None) or getattr(m, "len", 0)],
                m.header.frame_id)
               for _, c, _, m in reader.iter_decoded_messages(topics=["/vcan0/from_can_bus_fd",
                                                                      "/vcan0/from_can_bus"])]
        assert {s.name for s in summary.schemas.values()} == {
            ros2.FD_FRAME_TYPE, ros2.FRAME_TYPE, ros2.JOINT_STATE_TYPE}
        assert [m.metadata for m in reader.iter_metadata()] == [{"protocol_version": "1.0"}]
    assert sorted((t, i, d) for t, i, d, _ in got) == sorted(
        (ros2.raw_topic(f.channel, f.is_fd), f.arbitration_id, f.data) for f in frames)
    assert {fid for *_, fid in got} == {"vcan0 brs", "vcan0"}
    assert w._fast is not None      # the one-struct message path, not mcap's per-field one
    cap = Capture(path)
    assert not cap.truncated
    assert list(cap.frames()) == frames
    assert cap.json_attachment("run_config.json") == {"pacing": "lockstep"}
    assert cap.start_ns == T0 and cap.end_ns == frames[-1].time_ns
    (topic, t, js), = cap.decoded(["/robot_emu/joint_states"])
    assert (topic, t, js.position, js.effort) == ("/robot_emu/joint_states", T0, [0.5], [1.5])


def test_a_file_cut_anywhere_reads_back_up_to_its_last_whole_chunk(tmp_path):
    path = tmp_path / "c.mcap"
    frames = list(_some_frames(3000))
    with CaptureWriter(path, chunk_size_bytes=4096) as w:
        for f in frames:
            w.write_frame(f)
    data = path.read_bytes()
    data_end = data.rindex(b"\x0f\x04" + bytes(7))        # DataEnd: opcode, length 4
    previous = 0
    for cut in range(len(data) // 10, len(data) - 1, len(data) // 7):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        cap = Capture(cut_path)
        if cut > data_end:      # cut in the summary: every frame is there, and it says so
            assert not cap.truncated and list(cap.frames()) == frames
            assert "ends inside its summary" in cap.warnings()[0]
            continue
        assert cap.truncated and not cap.warnings()
        got = list(cap.frames())
        assert got == frames[:len(got)]            # a prefix, nothing garbled
        assert len(got) >= previous
        previous = len(got)
        # lost: what lies past the cut plus at most the chunk it cut (4 KiB, ~50 frames)
        assert len(got) >= len(frames) * cut / len(data) - 2 * 50


def test_time_bounds_the_open_chunk(tmp_path):
    """With a fake clock: a chunk is closed once it is flush_interval_s old."""
    now = [0.0]
    path = tmp_path / "c.mcap"
    w = CaptureWriter(path, chunk_size_bytes=1 << 20, flush_interval_s=0.25, clock=lambda: now[0])
    for i, f in enumerate(_some_frames(100)):
        now[0] = i * 0.01
        w.write_frame(f)
    # 0.99 s of frames: chunks closed at 0.25, 0.5, 0.75 s; the rest still open
    assert len(list(Capture(path).frames())) == 76
    now[0] = 1.0
    w.poll()
    assert len(list(Capture(path).frames())) == 100
    w.close()


def test_rotation_by_size_and_by_time(tmp_path):
    path = tmp_path / "rot.mcap"
    frames = list(_some_frames(20000))
    with CaptureWriter(path, chunk_size_bytes=4096, max_bytes=64 * 1024,
                       metadata={"robot_emu.capture": {"x": "1"}}) as w:
        for f in frames:
            w.write_frame(f)
    files = w.stats.files
    assert len(files) > 3 and files[0] == rotated_path(path, 0)
    for f in files:
        assert f.stat().st_size < 64 * 1024 + 16 * 4096
        assert Capture(f).metadata == {"robot_emu.capture": {"x": "1"}}
    assert list(Capture(path).frames()) == frames     # the set reads back as one capture
    now = [0.0]
    tpath = tmp_path / "t.mcap"
    with CaptureWriter(tpath, max_duration_s=1.0, clock=lambda: now[0]) as w:
        for i, f in enumerate(_some_frames(350)):
            now[0] = i * 0.01
            w.write_frame(f)
    assert len(w.stats.files) == 4


def test_bad_writer_settings_are_refused(tmp_path):
    with pytest.raises(CaptureError, match="ends in .mcap"):
        CaptureWriter(tmp_path / "x.log")
    with pytest.raises(CaptureError, match="compression"):
        CaptureWriter(tmp_path / "x.mcap", compression="gzip")
    with pytest.raises(CaptureError, match="four chunks"):
        CaptureWriter(tmp_path / "x.mcap", chunk_size_bytes=4096, max_bytes=8192)
    with pytest.raises(CaptureError, match="no such capture"):
        Capture(tmp_path / "missing.mcap")
