"""python-can's own test captures (tests/data/python_can, from python-can's repository)
through `robot-emu convert`: what python-can's test suite says each file holds is what
the capture holds, except where this project reads a frame more faithfully than
python-can's reader (said at each such place)."""
import json
from pathlib import Path

import pytest

from robot_bus.capture.frames import CapturedFrame
from robot_bus.capture.reader import Capture
from robot_emu.cli import main

DATA = Path(__file__).resolve().parent / "data" / "python_can"


def convert(tmp_path, name, capsys):
    out = tmp_path / (name.replace(".", "_") + ".mcap")
    assert main(["convert", str(DATA / name), str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    return (list(Capture(out).frames()) if report["frames_out"] else []), report


def strip_time(frames):
    return [f._replace(time_ns=0) for f in frames]


def test_remote_frames_keep_their_dlc_and_a_classic_remote_frame_in_a_canfd_line_is_classic(
        tmp_path, capsys):
    frames, _ = convert(tmp_path, "test_CanRemoteMessage.asc", capsys)
    # python-can's test: 0x100 on channel 1 (the file's 2), 0x200 Tx on 2, 0x300 with DLC 8
    assert strip_time(frames) == [
        CapturedFrame(0, "can1", 0x100, b"", is_remote=True),
        CapturedFrame(0, "can2", 0x200, b"", is_remote=True, is_rx=False),
        CapturedFrame(0, "can3", 0x300, b"", is_remote=True, dlc=8)]
    assert [f.time_ns - frames[0].time_ns for f in frames] == [0, 10_001_000, 74_920_000]
    frames, report = convert(tmp_path, "test_CanFdRemoteMessage.asc", capsys)
    # python-can's test reads an FD remote frame with DLC 5 and ESI; CAN FD has none: the
    # line is Vector's CANFD spelling of a classic remote frame (its flags 0x200050: RTR,
    # no EDL), so it is one here
    assert strip_time(frames) == [CapturedFrame(0, "can2", 0x50005, b"", is_extended=True,
                                                is_remote=True, is_rx=False, dlc=5)]


def test_error_frames_keep_their_channel_and_fd_flag(tmp_path, capsys):
    frames, _ = convert(tmp_path, "test_CanErrorFrames.asc", capsys)
    # python-can's test: channels 0, 0, 1 and an FD error frame on 4
    assert [(f.channel, f.is_error, f.is_fd) for f in frames] == [
        ("can0", True, False), ("can0", True, False), ("can1", True, False),
        ("can4", True, True)]


def test_a_gzip_asc_reads_as_the_asc(tmp_path, capsys):
    plain, _ = convert(tmp_path, "test_CanMessage.asc", capsys)
    packed, _ = convert(tmp_path, "test_CanMessage.asc.gz", capsys)
    assert plain == packed and len(plain) == 2
    assert [(f.channel, f.arbitration_id, f.data, f.is_rx) for f in plain] == [
        ("can1", 0xC8, bytes([9, 8, 7, 6, 5, 4, 3, 2]), False),      # python-can's test
        ("can0", 0x6F9, bytes([5, 0xC, 0, 0, 0, 0, 0, 0]), True)]


def test_fd_frames_of_64_bytes_read_whole(tmp_path, capsys):
    frames, _ = convert(tmp_path, "test_CanFdMessage64.asc", capsys)
    assert [(f.arbitration_id, f.is_fd, len(f.data), f.bitrate_switch) for f in frames][:2] == [
        (0x4EE, True, 64, False), (0x1C4D80A7, True, 64, True)]
    # python-can's test: two FD frames with ID 0x4444444 but not extended, which no
    # controller sends (11 bits): counted as invalid and skipped, with the reason
    log = tmp_path / "fd.log"
    assert main(["convert", str(DATA / "test_CanFdMessage.blf"), str(log), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames_in"] == 2 and report["frames_out"] == 0
    assert report["dropped"] == {"invalid frames (no CAN controller sends them)": 2}
    assert any("does not fit 11 bits" in n for n in report["notes"])


def test_a_frame_dated_after_2038_is_counted_and_skipped_not_fatal(tmp_path, capsys):
    # python-can's test: two error frames at 2459565876.494607 s (the year 2047), extended
    # id 0x19999999, DLC 0x66, 8 data bytes; a ROS 2 time holds int32 seconds
    frames, report = convert(tmp_path, "test_CanErrorFrameExt.blf", capsys)
    assert frames == [] and report["frames_in"] == 2 and report["frames_out"] == 0
    (why,) = report["dropped"]
    assert "2038" in why and report["dropped"][why] == 2
    log = tmp_path / "ext.log"          # a candump log has no such limit: both go through
    assert main(["convert", str(DATA / "test_CanErrorFrameExt.blf"), str(log)]) == 0
    capsys.readouterr()
    lines = log.read_text().splitlines()
    assert [ln.split()[2] for ln in lines] == ["39999999#CCDDEEFF11223344"] * 2


@pytest.mark.parametrize("name", ["test_CanMessage.trc", "test_CanMessage_V2_1.trc",
                                  "logfile_errorframes.asc"])
def test_other_captures_convert_with_every_frame_accounted_for(tmp_path, capsys, name):
    frames, report = convert(tmp_path, name, capsys)
    assert report["frames_in"] > 0
    assert report["frames_out"] + sum(report["dropped"].values()) == report["frames_in"]
    assert len(frames) == report["frames_out"]
