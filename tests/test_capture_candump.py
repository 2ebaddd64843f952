"""candump -L logs against can-utils' own tools: every frame kind written as
can-utils parses it (``log2long``, which reads a log with lib.c's parser), logs
that can-utils writes (``asc2log``) and lines spelled as lib.c spells them read
back whole, and what python-can's reader would change kept.
"""
import gzip
import json
import re
import shutil
import subprocess

import can
import pytest

from conftest import require

from robot_bus.capture.candump import LineError, format_frame, parse_frame
from robot_bus.capture.frames import CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.capture.writer import CaptureWriter
from robot_emu.cli import main

T0_NS = 1_700_000_000_000_000_000


def _f(i, channel, ident, data=b"", **kw):
    return CapturedFrame(T0_NS + i * 1000, channel, ident, bytes(data), **kw)


FRAMES = [
    _f(0, "vcan0", 0x123, bytes.fromhex("DEADBEEF")),
    _f(1, "vcan0", 0x1F334455, b"\x01\x02", is_extended=True),
    _f(2, "vcan1", 0x7FF, is_remote=True),
    _f(3, "vcan1", 0x7FE, is_remote=True, dlc=5),
    _f(4, "vcan1", 0x12345678, is_remote=True, is_extended=True, dlc=8),
    _f(5, "vcan0", 0x124, bytes(range(8)), dlc=13),
    # error frames: controller problem (class 0x004, RX overflow in data[1]), bus error
    _f(6, "vcan0", 0x004, bytes([0, 0x01, 0, 0, 0, 0, 0, 0]), is_error=True),
    _f(7, "vcan1", 0x088, bytes([0, 0, 0x08, 0, 0, 0, 0x20, 0x40]), is_error=True),
    _f(8, "vcan0", 0x281, bytes(range(16)), is_fd=True),
    _f(9, "vcan0", 0x181, bytes(range(12)), is_fd=True, bitrate_switch=True),
    _f(10, "vcan1", 0x302, bytes(range(64)), is_fd=True, bitrate_switch=True,
       error_state_indicator=True, is_rx=False),
    _f(11, "vcan0", 0x080),
]


def cli(*args) -> int:
    return main(["convert", *map(str, args)])


def write_capture(path, frames):
    with CaptureWriter(path) as w:
        for f in frames:
            w.write_frame(f)
    return path


def log2long(path) -> list[str]:
    """can-utils' log2long: each line of a candump log as lib.c parsed it."""
    require(shutil.which("log2long") is not None,
            "can-utils' log2long is not installed (apt install can-utils)")
    with open(path) as f:
        out = subprocess.run(["log2long"], stdin=f, capture_output=True, text=True, timeout=30,
                             check=True).stdout
    return [line for line in out.splitlines() if line.strip()]


def long_form(f: CapturedFrame) -> tuple:
    """What log2long prints of ``f``: (channel, id, [length], rest), worked out from
    lib.c's rules, not from robot_bus.capture.candump."""
    if f.is_error:
        ident = f"{0x20000000 | f.arbitration_id:08X}"
    elif f.is_extended:
        ident = f"{f.arbitration_id:08X}"
    else:
        ident = f"{f.arbitration_id:03X}"
    if f.is_remote:
        length = min(f.dlc or 0, 8)
        return (f.channel, ident, f"[{length}]", "remote request")
    data = " ".join(f"{b:02X}" for b in f.data)
    length = f"[{len(f.data):02d}]" if f.is_fd else f"[{len(f.data)}]"
    return (f.channel, ident, length, data + ("   ERRORFRAME" if f.is_error else ""))


def test_every_frame_kind_is_written_as_can_utils_parses_it(tmp_path):
    src = write_capture(tmp_path / "in.mcap", FRAMES)
    log = tmp_path / "out.log"
    assert cli(src, log) == 0
    lines = log2long(log)
    assert len(lines) == len(FRAMES)
    for line, f in zip(lines, FRAMES):
        m = re.match(r"\((\d+\.\d{6})\)\s+(\S+)\s+(\S+)\s+(\[\s*\d+\])\s+(.*?)\s*(?:'.*')?$", line)
        assert m, line
        stamp, channel, ident, length, rest = m.groups()
        assert round(float(stamp) * 1e6) * 1000 == f.time_ns, line
        want = long_form(f)
        assert (channel, ident, length.replace(" ", "")) == want[:3], (line, want)
        assert rest.startswith(want[3]) or rest == want[3], (line, want)
    # direction and the raw DLC are in the log itself (log2long prints neither)
    text = log.read_text().splitlines()
    assert text[5].split()[2] == "124#0001020304050607_D"
    assert text[3].split()[2] == "7FE#R5" and text[4].split()[2] == "12345678#R8"
    assert text[6].split()[2] == "20000004#0001000000000000"
    assert text[10].split()[-1] == "T" and text[0].split()[-1] == "R"


def test_lines_as_lib_c_spells_them_read_back_whole(tmp_path):
    log = tmp_path / "foreign.log"
    log.write_text("\n".join([
        "(1700000000.000001) vcan0 20000004#0004000000000000",     # controller problem
        "(1700000000.000002) vcan0 20000080#0000080000000000",     # bus error, on vcan0
        "(1700000000.000003) vcan1 123#R5",                        # remote, asks for 5
        "(1700000000.000004) vcan1 124#11.22.33.44.55.66.77.88_D", # separators, raw DLC
        "(1700000000.000005) vcan0 1F334455#R",
        "(1700000000.000006) vcan0 200##5" + "AB" * 12,            # FD: BRS + FDF flags
        "(1700000000.000007) vcan0 201##2",                        # FD, ESI, no data
        "",
        "(1700000000.000008) vcan0 080# T",
    ]) + "\n")
    out = tmp_path / "foreign.mcap"
    assert cli(log, out) == 0
    got = list(Capture(out).frames())
    t = [1_700_000_000_000_000_000 + i * 1000 for i in range(1, 9)]
    assert got == [
        CapturedFrame(t[0], "vcan0", 0x004, bytes([0, 4, 0, 0, 0, 0, 0, 0]), is_error=True),
        CapturedFrame(t[1], "vcan0", 0x080, bytes([0, 0, 8, 0, 0, 0, 0, 0]), is_error=True),
        CapturedFrame(t[2], "vcan1", 0x123, b"", is_remote=True, dlc=5),
        CapturedFrame(t[3], "vcan1", 0x124, bytes.fromhex("1122334455667788"), dlc=13),
        CapturedFrame(t[4], "vcan0", 0x1F334455, b"", is_extended=True, is_remote=True),
        CapturedFrame(t[5], "vcan0", 0x200, b"\xab" * 12, is_fd=True, bitrate_switch=True),
        CapturedFrame(t[6], "vcan0", 0x201, b"", is_fd=True, error_state_indicator=True),
        CapturedFrame(t[7], "vcan0", 0x080, b"", is_rx=False),
    ]
    # and back: the same lines (canonical spelling: no separators; direction added)
    back = tmp_path / "back.log"
    assert cli(out, back) == 0
    lines = [ln.split()[2] for ln in back.read_text().splitlines()]
    assert lines == ["20000004#0004000000000000", "20000080#0000080000000000", "123#R5",
                     "124#1122334455667788_D", "1F334455#R", "200##1" + "AB" * 12, "201##2",
                     "080#"]
    assert [ln.split()[1] for ln in back.read_text().splitlines()] == \
        ["vcan0", "vcan0", "vcan1", "vcan1", "vcan0", "vcan0", "vcan0", "vcan0"]


def test_a_log_can_utils_asc2log_wrote_from_an_asc_reads_back(tmp_path):
    require(shutil.which("asc2log") is not None,
            "can-utils' asc2log is not installed (apt install can-utils)")
    frames = [f for f in FRAMES if not f.is_error and not f.dlc]   # ASC keeps these whole
    src = write_capture(tmp_path / "in.mcap", frames)
    asc = tmp_path / "in.asc"
    assert cli(src, asc) == 0
    log = tmp_path / "asc2log.log"
    subprocess.run(["asc2log", "-I", str(asc), "-O", str(log)], check=True, timeout=30)
    back = tmp_path / "back.mcap"
    assert cli(log, back) == 0
    got = list(Capture(back).frames())
    assert len(got) == len(frames)
    for g, f in zip(got, frames):
        # asc2log names ASC's bus n "canN-1"; it writes times relative to the file's start
        assert g._replace(time_ns=0, channel="", is_rx=True) == \
            f._replace(time_ns=0, channel="", is_rx=True), (g, f)
    assert [g.channel for g in got] == [{"vcan0": "can0", "vcan1": "can1"}[f.channel]
                                        for f in frames]


def test_bad_lines_are_counted_and_skipped_a_gzip_log_reads_and_2040_is_skipped(tmp_path,
                                                                                capsys):
    text = "\n".join([
        "(1700000000.000001) vcan0 123#11",
        "(1700000000.000002) vcan0 12#11",              # a 2-digit id
        "(1700000000.000003) vcan0 123#1",              # odd hex digits
        "(2209032000.000004) vcan0 123#22",             # 2040: a ROS 2 time cannot hold it
        "(1700000000.000005) vcan0 123#33",
    ]) + "\n"
    log = tmp_path / "mixed.log.gz"
    with gzip.open(log, "wt") as f:
        f.write(text)
    out = tmp_path / "mixed.mcap"
    assert cli(log, out, "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert [f.data for f in Capture(out).frames()] == [b"\x11", b"\x33"]
    dropped = report["dropped"]
    assert sum(n for k, n in dropped.items() if k.startswith("lines that are no")) == 2
    assert sum(n for k, n in dropped.items() if "2038" in k) == 1
    assert report["frames_in"] == 3 and report["frames_out"] == 2


@pytest.mark.parametrize("text, why", [
    ("123", "no '#'"), ("12#11", "3 hex digits"), ("123#R9", "0..8"),
    ("123#11_D", "8 data bytes only"), ("123#R5_D", "length of 8 only"),
    ("20000004##1", "classic"), ("123#001122334455667788", "at most 8"),
    ("C0000123#11", "flag bits"), ("123#GG", "hex"),
])
def test_a_frame_lib_c_would_refuse_is_refused_with_the_reason(text, why):
    with pytest.raises(LineError, match=re.escape(why)):
        parse_frame(text)


def test_format_and_parse_are_inverse_for_every_kind():
    for f in FRAMES:
        msg = f.to_message()
        again = CapturedFrame.from_message(can.Message(**parse_frame(format_frame(msg)),
                                                       timestamp=msg.timestamp,
                                                       channel=f.channel, is_rx=f.is_rx,
                                                       check=False),
                                           time_ns=f.time_ns)
        assert again == f, (format_frame(msg), again, f)
