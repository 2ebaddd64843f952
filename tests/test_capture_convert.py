"""robot-emu convert and MCAP as a python-can file format.

Every conversion is checked against python-can's own readers (they read the
intermediate file), with what each format can hold written out here from
python-can's behaviour, not taken from robot_bus.capture.convert.FORMATS.
"""
import json
import subprocess
import sys
import textwrap
from importlib import resources
from importlib.metadata import entry_points
from pathlib import Path

import can
import pytest

from conftest import short_run

from robot_bus import protocol as p
from robot_bus.capture import META_CAPTURE, CaptureError
from robot_bus.capture.frames import CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.capture.writer import CaptureWriter
from robot_bus.transport import bus_config
from robot_emu.cli import main

T0_NS = 1_800_000_000_123_456_789          # a time with ns below the us
PYTHON_CAN_FORMATS = (".log", ".asc", ".blf", ".trc", ".csv", ".db")


def _f(i, channel, ident, data=b"", **kw):
    return CapturedFrame(T0_NS + i * 1_000_137, channel, ident, bytes(data), **kw)


SYNTHETIC = [
    _f(0, "vcan0", 0x123, bytes.fromhex("DEADBEEF")),
    _f(1, "vcan0", 0x1F334455, b"\x01\x02", is_extended=True),
    _f(2, "vcan1", 0x7FF, is_remote=True),
    _f(3, "vcan1", 0x1F334455, is_remote=True, is_extended=True),
    _f(4, "vcan0", 0x004, bytes([0, 4, 0, 0, 0, 0, 0, 0]), is_error=True),
    _f(5, "vcan0", 0x281, bytes(range(16)), is_fd=True),
    _f(6, "vcan0", 0x181, bytes(range(16, 32)), is_fd=True, bitrate_switch=True),
    _f(7, "vcan1", 0x200, bytes(range(64)), is_fd=True, bitrate_switch=True,
       error_state_indicator=True),
    _f(8, "vcan1", 0x12345678, bytes(range(64)), is_fd=True, is_extended=True,
       error_state_indicator=True),
    _f(9, "vcan0", 0x301, bytes(range(8)), is_fd=True, bitrate_switch=True),
    _f(10, "vcan0", 0x080),
    _f(11, "vcan0", 0x600, bytes(range(8)), is_rx=False),
    _f(12, "vcan1", 0x302, bytes(range(12)), is_fd=True, bitrate_switch=True, is_rx=False),
    _f(13, "robot_bus", 0x701, b"\x05"),
    _f(14, "vcan0", 0x282, b"", is_fd=True, bitrate_switch=True),
    _f(15, "vcan1", 0x020, b"", is_error=True, is_rx=False),
    _f(16, "vcan1", 0x7FE, is_remote=True, dlc=5),            # a remote frame asking for 5
    _f(17, "vcan0", 0x124, bytes(range(8)), dlc=13),           # 8 bytes, raw DLC 0xD
    _f(18, "vcan1", 0x00C, bytes([0, 0, 0x80, 0, 0, 0, 0, 0]), is_error=True, is_fd=True),
]

# numbered formats (.asc .blf .trc): vcan0 and vcan1 keep python-can's numbers 0, 1
# (file: 1, 2); robot_bus gets the next free one; reading back names them canN
NUMBERED_BACK = {"vcan0": "can0", "vcan1": "can1", "robot_bus": "can2"}

# |time after - time before| a format allows, ns.  python-can's float seconds are
# within 0.12 us of a time at this epoch.  .log holds whole us (0.5 + 0.12); .asc
# whole us after its first frame, a difference of two floats (0.5 + 2 x 0.12); .trc
# that after a start held as float days through a us timedelta (~1 us more); .blf ns
# through float seconds on both sides; .csv/.db the float itself.
TIME_TOLERANCE_NS = {".mcap": 0, ".log": 650, ".asc": 750, ".trc": 1750, ".blf": 300,
                     ".csv": 130, ".db": 130}


def expected_after(fmt: str, f: CapturedFrame, t0_ns: int):
    """What ``f`` is after MCAP -> fmt -> MCAP (None: fmt cannot hold it), from
    python-can's writers and readers as they are (4.x)."""
    if fmt == ".mcap":
        return f
    if fmt == ".trc" and (f.is_fd or f.is_remote or f.is_error):
        return None                    # TRCWriter writes classic data frames only
    if f.is_error and f.is_fd and fmt in (".log", ".blf"):
        f = f._replace(is_fd=False)    # candump's error frames are classic; BLF's too
    if fmt in (".asc", ".blf", ".trc"):
        f = f._replace(channel=NUMBERED_BACK[f.channel])
    if fmt == ".asc":
        # times relative to a start python-can writes to the ms
        f = f._replace(time_ns=f.time_ns - t0_ns % 1_000_000)
        if f.is_error:                 # "N ErrorFrame": channel only
            f = f._replace(arbitration_id=0, data=b"", is_rx=True, is_fd=False)
        if f.dlc and not f.is_remote:  # ASCReader reads "d 13" as an FD length (32)
            f = f._replace(dlc=None)
    if fmt == ".blf" and f.is_error:
        f = f._replace(is_rx=True)     # CAN_ERROR_EXT has no direction
    if fmt in (".csv", ".db"):
        # no channel, FD flags or direction; over 8 bytes can only be FD
        f = f._replace(channel="can0", is_fd=len(f.data) > 8, bitrate_switch=False,
                       error_state_indicator=False, is_rx=True)
    return f


def expected_from_python_can(fmt: str, f: CapturedFrame, t0_ns: int):
    """What python-can's own reader makes of what ``convert`` wrote of ``f``."""
    e = expected_after(fmt, f, t0_ns)
    if e is not None and fmt == ".asc" and f.dlc and not f.is_remote:
        return e._replace(is_fd=True)  # "d 13": ASCReader's FD length 32 of 8 bytes
    return e


def assert_frames_match(fmt, before, after, what="", expect=None):
    t0 = before[0].time_ns
    expected = [e for e in ((expect or expected_after)(fmt, f, t0) for f in before)
                if e is not None]
    assert len(after) == len(expected), f"{what}{fmt}: {len(after)} frames, expected {len(expected)}"
    tol = TIME_TOLERANCE_NS[fmt]
    for i, (a, e) in enumerate(zip(after, expected)):
        assert abs(a.time_ns - e.time_ns) <= tol, \
            f"{what}{fmt} frame {i}: time {a.time_ns} against {e.time_ns} (tolerance {tol} ns)"
        assert a._replace(time_ns=0) == e._replace(time_ns=0), f"{what}{fmt} frame {i}:\n{a}\n{e}"


def message_as_frame(msg: can.Message, fmt: str) -> CapturedFrame:
    """A message from python-can's own reader, named as expected_after names frames."""
    ch = msg.channel
    if fmt == ".trc":
        ch -= 1                        # TRCReader: the file's 1-based bus; ASC/BLF: 0-based
    name = "can0" if ch is None else f"can{ch}" if isinstance(ch, int) else ch
    data = b"" if msg.is_remote_frame else bytes(msg.data or b"")
    ext = msg.is_extended_id
    if msg.is_error_frame and fmt in (".log", ".asc"):
        ext = False                    # no id in the file: Message's default (extended) is no fact
    is_fd = msg.is_fd or len(data) > 8 or (msg.dlc > 8 and not msg.is_remote_frame and
                                           len(data) != 8)
    if msg.dlc > 15 and len(data) == 8:
        is_fd = True                   # ASCReader: "d 13" read as an FD length
    dlc = (msg.dlc or None) if msg.is_remote_frame else \
        msg.dlc if not is_fd and len(data) == 8 and 8 < msg.dlc <= 15 else None
    return CapturedFrame(round(msg.timestamp * 1e9), name, msg.arbitration_id, data, is_fd,
                         ext, msg.bitrate_switch, msg.error_state_indicator,
                         msg.is_error_frame, msg.is_remote_frame and not is_fd, msg.is_rx, dlc)


PYTHON_CAN_READERS = {".log": can.CanutilsLogReader, ".asc": can.ASCReader, ".blf": can.BLFReader,
                      ".trc": can.TRCReader, ".csv": can.CSVReader, ".db": can.SqliteReader}


def read_with_python_can(path: Path):
    fmt = path.suffix
    kw = {"relative_timestamp": False} if fmt == ".asc" else {}
    return [message_as_frame(m, fmt) for m in PYTHON_CAN_READERS[fmt](str(path), **kw)]


def write_capture(path, frames, **kw):
    with CaptureWriter(path, **kw) as w:
        for f in frames:
            w.write_frame(f)
    return path


def cli(*args) -> int:
    return main(["convert", *map(str, args)])


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return write_capture(tmp_path_factory.mktemp("syn") / "synthetic.mcap", SYNTHETIC)


@pytest.fixture(scope="module")
def run_capture(tmp_path_factory):
    """A short run of the nine nodes in process, both buses recorded."""
    from robot_emu.capture_run import record_in_process
    cfg = short_run(0.1, 0.02, 0.05, bus=bus_config("virtual"))
    path, _reports, _nodes = record_in_process(cfg, tmp_path_factory.mktemp("run") / "run.mcap")
    return path


# --- MCAP -> every format -> MCAP ------------------------------------------------------

@pytest.mark.parametrize("fmt", PYTHON_CAN_FORMATS + (".mcap",))
def test_synthetic_frames_survive_every_format_as_far_as_it_can_hold_them(tmp_path, synthetic,
                                                                          fmt, capsys):
    mid, back = tmp_path / f"mid{fmt}", tmp_path / "back.mcap"
    assert cli(synthetic, mid) == 0
    if fmt not in (".mcap", ".log"):
        # python-can's own reader reads what we wrote (.log: can-utils' own tools do, below)
        assert_frames_match(fmt, SYNTHETIC, read_with_python_can(mid), "python-can reads ",
                            expect=expected_from_python_can)
    remap = {".asc": ("--remap", "vcan0=can0,vcan1=can1,robot_bus=can2")}.get(fmt, ())
    assert cli(mid, back, *remap) == 0
    after = list(Capture(back).frames())
    if remap:
        after = [a._replace(channel={"vcan0": "can0", "vcan1": "can1",
                                     "robot_bus": "can2"}[a.channel]) for a in after]
    assert_frames_match(fmt, SYNTHETIC, after, "convert reads ")


def test_the_warnings_count_exactly_what_each_format_lost(tmp_path, synthetic, capsys):
    fd = sum(f.is_fd for f in SYNTHETIC)
    brs = sum(f.bitrate_switch for f in SYNTHETIC)
    esi = sum(f.error_state_indicator for f in SYNTHETIC)
    tx = sum(not f.is_rx for f in SYNTHETIC)
    remote = sum(f.is_remote for f in SYNTHETIC)
    errors = sum(f.is_error for f in SYNTHETIC)
    sub_us = sum(f.time_ns % 1000 != 0 for f in SYNTHETIC)

    def report(fmt):
        assert cli(synthetic, tmp_path / f"x{fmt}", "--json", "--force") == 0
        out, err = capsys.readouterr()
        return json.loads(out), err

    r, err = report(".csv")
    assert r["frames_out"] == len(SYNTHETIC) and not r["dropped"]
    assert r["lost"]["BRS"] == brs and r["lost"]["ESI"] == esi
    assert r["lost"]["direction (Tx)"] == tx
    assert sum(n for k, n in r["lost"].items() if k.startswith("the FD flag")) == fd
    assert "holds no channel: robot_bus, vcan0, vcan1" in err

    r, err = report(".trc")
    assert r["frames_out"] == len(SYNTHETIC) - len({i for i, f in enumerate(SYNTHETIC)
                                                     if f.is_fd or f.is_remote or f.is_error})
    assert r["dropped"] == {"error frames (python-can's writer does not write them)": errors,
                            "remote frames (python-can's writer does not write them)": remote,
                            "CAN FD frames (python-can's writer does not write them)":
                                sum(f.is_fd and not f.is_error for f in SYNTHETIC)}
    assert "frames not written: CAN FD frames" in err

    r, err = report(".log")
    assert r["lost"]["time below 1 us"] == sub_us
    # candump keeps every error frame whole (class bits, data, channel, direction), and
    # remote frames' and raw DLCs; its error frames are classic
    assert r["lost"] == {"time below 1 us": sub_us,
                         "the error frame's FD flag": sum(f.is_error and f.is_fd
                                                          for f in SYNTHETIC)}
    assert not r["dropped"]
    r, err = report(".asc")
    assert r["channel_numbers"] == {"vcan0": 1, "vcan1": 2, "robot_bus": 3}
    assert "--remap robot_bus=can2" in err
    assert f"absolute times are {(T0_NS % 1_000_000) / 1000:.3f} us early" in err
    assert r["lost"]["the error frame's id"] == sum(f.is_error and f.arbitration_id > 0
                                                    for f in SYNTHETIC)
    r, err = report(".blf")
    assert r["lost"] == {"the error frame's direction (Tx)":
                         sum(f.is_error and not f.is_rx for f in SYNTHETIC),
                         "the error frame's FD flag": sum(f.is_error and f.is_fd
                                                          for f in SYNTHETIC),
                         # float seconds near 1.8e9 s step by 2**-22 s (238 ns)
                         "ns time (as float seconds)":
                             sum(round(f.time_ns / 1e9 * 1e9) != f.time_ns for f in SYNTHETIC)}
    r, err = report(".mcap")
    assert r["lost"] == {} and r["dropped"] == {} and r["frames_out"] == len(SYNTHETIC)


@pytest.mark.parametrize("fmt", PYTHON_CAN_FORMATS)
def test_a_recorded_run_survives_every_format(tmp_path, run_capture, fmt):
    before = list(Capture(run_capture).frames())
    mid, back = tmp_path / f"run{fmt}", tmp_path / "back.mcap"
    assert cli(run_capture, mid) == 0
    # channels: plant_bus, robot_bus -> numbers 1, 2 in .asc/.blf/.trc
    remap = {".log": [], ".csv": ["--remap", "mixed=can0"], ".db": ["--remap", "mixed=can0"]}.get(
        fmt, ["--remap", "plant_bus=can0,robot_bus=can1"])
    assert cli(mid, back, *remap) == 0
    after = list(Capture(back).frames())
    kept = [f for f in before if not (fmt == ".trc" and f.is_fd)]
    assert len(after) == len(kept) > 0
    t0 = before[0].time_ns
    shift = t0 % 1_000_000 if fmt == ".asc" else 0
    tol = TIME_TOLERANCE_NS[fmt]
    for a, b in zip(after, kept):
        if fmt in (".csv", ".db"):
            b = b._replace(channel="mixed", is_fd=len(b.data) > 8, bitrate_switch=False)
        assert abs(a.time_ns - (b.time_ns - shift)) <= tol
        assert a._replace(time_ns=0) == b._replace(time_ns=0)


# --- candump logs ----------------------------------------------------------------------

CANDUMP = textwrap.dedent("""\
    (1700000000.123456) vcan0 181##1{status}
    (1700000000.123457) vcan0 123#DEADBEEF
    (1700000000.123500) vcan1 1F334455#R
    (1700000000.124000) vcan0 200##3{command}
    (1700000000.125000) vcan1 281##0{sensors}
    (1700000000.126001) vcan0 12345678#0102
    (1700000000.127000) vcan0 7FF#
    (1700000000.128000) vcan1 302##2{motor}
    """).format(status="11" * 12, command="22" * 48, sensors="33" * 16, motor="44" * 8)


def test_a_candump_log_converts_to_mcap_and_back_unchanged(tmp_path):
    log = tmp_path / "candump.log"
    log.write_text(CANDUMP)
    assert cli(log, tmp_path / "c.mcap") == 0
    frames = list(Capture(tmp_path / "c.mcap").frames())
    assert [f.time_ns for f in frames] == [1700000000_123456000, 1700000000_123457000,
                                           1700000000_123500000, 1700000000_124000000,
                                           1700000000_125000000, 1700000000_126001000,
                                           1700000000_127000000, 1700000000_128000000]
    status, classic, remote, command, sensors, ext, empty, motor = frames
    assert status == CapturedFrame(status.time_ns, "vcan0", 0x181, b"\x11" * 12, is_fd=True,
                                   bitrate_switch=True)
    assert classic == CapturedFrame(classic.time_ns, "vcan0", 0x123, bytes.fromhex("DEADBEEF"))
    assert remote == CapturedFrame(remote.time_ns, "vcan1", 0x1F334455, b"", is_extended=True,
                                   is_remote=True)
    assert (command.bitrate_switch, command.error_state_indicator, len(command.data)) == (True, True, 48)
    assert (sensors.is_fd, sensors.bitrate_switch, sensors.error_state_indicator) == (True, False, False)
    assert ext.is_extended and ext.arbitration_id == 0x12345678 and not ext.is_fd
    assert empty == CapturedFrame(empty.time_ns, "vcan0", 0x7FF, b"")
    assert (motor.bitrate_switch, motor.error_state_indicator) == (False, True)
    assert cli(tmp_path / "c.mcap", tmp_path / "back.log") == 0
    # python-can's CanutilsLogWriter adds the direction (R: received) candump -L leaves out
    assert (tmp_path / "back.log").read_text().splitlines() == \
        [line + " R" for line in CANDUMP.splitlines()]


def test_a_log_written_by_python_can_converts(tmp_path):
    msgs = [can.Message(timestamp=1700000001.000001 + i * 1e-3, arbitration_id=0x180 + i,
                        data=bytes([i] * 8), is_fd=bool(i % 2), bitrate_switch=bool(i % 2),
                        channel=f"vcan{i % 2}", is_rx=i != 3) for i in range(6)]
    with can.CanutilsLogWriter(str(tmp_path / "pc.log")) as w:
        for m in msgs:
            w(m)
    assert cli(tmp_path / "pc.log", tmp_path / "pc.mcap") == 0
    got = list(Capture(tmp_path / "pc.mcap").frames())
    assert [(f.time_ns, f.channel, f.arbitration_id, f.data, f.is_fd, f.bitrate_switch, f.is_rx)
            for f in got] == \
        [(round(m.timestamp * 1e6) * 1000, m.channel, m.arbitration_id, bytes(m.data), m.is_fd,
          m.bitrate_switch, m.is_rx) for m in msgs]


def test_a_candump_of_a_run_with_its_run_config_describes_itself(tmp_path, run_capture):
    """candump -L of vcan0/vcan1 -> MCAP: roles from the COB-IDs, run_config.json attached."""
    from robot_emu.wiring import RunConfig
    log = tmp_path / "run.log"
    assert cli(run_capture, log, "--remap", "vcan0=robot_bus,vcan1=plant_bus") == 0
    run_json = tmp_path / "run_config.json"
    run_json.write_bytes(Capture(run_capture).attachment("run_config.json"))
    out = tmp_path / "from_candump.mcap"
    assert cli(log, out, "--run-config", run_json) == 0
    c = Capture(out)
    channels = json.loads(c.metadata[META_CAPTURE]["channels"])
    assert {n: v["role"] for n, v in channels.items()} == {"vcan0": "robot", "vcan1": "plant"}
    cfg = RunConfig.from_json(c.attachment("run_config.json").decode())
    assert cfg.derived is not None
    assert cfg.derived.to_doc() == json.loads(run_json.read_text())["derived"]
    assert c.attachment("robot_bus.dbc") == \
        resources.files("robot_bus").joinpath("data/robot_bus.dbc").read_bytes()
    before = list(Capture(run_capture).frames())
    after = list(c.frames())
    assert len(after) == len(before)
    names = {"robot_bus": "vcan0", "plant_bus": "vcan1"}
    for a, b in zip(after, before):
        assert abs(a.time_ns - b.time_ns) <= TIME_TOLERANCE_NS[".log"]
        assert a._replace(time_ns=0) == b._replace(time_ns=0, channel=names[b.channel])


def test_cantools_decodes_the_converted_frames_with_the_projects_dbc(tmp_path, run_capture):
    """A run through candump .log and back decodes with robot_bus.dbc as the codec decodes it."""
    import cantools
    db = cantools.database.load_string(
        resources.files("robot_bus").joinpath("data/robot_bus.dbc").read_text(),
        database_format="dbc")
    assert cli(run_capture, tmp_path / "r.log") == 0
    assert cli(tmp_path / "r.log", tmp_path / "r.mcap") == 0
    syncs = sensors = 0
    for f in Capture(tmp_path / "r.mcap").frames():
        kind = p.classify(f.arbitration_id).name
        if kind == "SYNC":
            assert db.decode_message(f.arbitration_id, f.data) == {"cycle": p.decode_sync(f.data)}
            syncs += 1
        elif kind == "SENSORS":
            d, s = db.decode_message(f.arbitration_id, f.data), p.decode_sensors(f.data)
            assert (d["cycle16"], d["q1"], d["q2"], d["tau"]) == \
                (s.cycle16, s.q1_rad, s.q2_rad, s.tau_nm)
            sensors += 1
    assert syncs > 50 and sensors > 300


# --- options and errors ----------------------------------------------------------------

def test_time_window_ids_and_remap_select_what_they_say(tmp_path, run_capture):
    before = list(Capture(run_capture).frames())
    t0 = before[0].time_ns
    # from the 10th to the 40th SYNC (in-process lockstep runs slower than real time)
    syncs = [f.time_ns for f in before if f.arbitration_id == p.SYNC_ID]
    start_s, end_s = (syncs[10] - t0) / 1e9, (syncs[40] - t0) / 1e9
    lo, hi = t0 + round(start_s * 1e9), t0 + round(end_s * 1e9)
    want = [f for f in before if lo <= f.time_ns < hi and (f.arbitration_id == 0x080
                                                         or 0x181 <= f.arbitration_id <= 0x183)]
    for out in (tmp_path / "w.mcap", tmp_path / "w.log"):
        assert cli(run_capture, out, "--start-s", start_s, "--end-s", end_s,
                   "--ids", "0x080,0x181-0x183", "--remap", "can7=robot_bus") == 0
        got = list(Capture(out).frames()) if out.suffix == ".mcap" else read_with_python_can(out)
        assert len(got) == len(want) > 10
        assert all(g.channel == "can7" and g.arbitration_id == w.arbitration_id
                   for g, w in zip(got, want))


def test_mcap_to_mcap_keeps_metadata_and_attachments_renamed(tmp_path, run_capture):
    assert cli(run_capture, tmp_path / "r.mcap", "--remap", "vcan0=robot_bus") == 0
    src, dst = Capture(run_capture), Capture(tmp_path / "r.mcap")
    assert dst.attachment_names() == src.attachment_names()
    assert dst.attachment("run_config.json") == src.attachment("run_config.json")
    channels = json.loads(dst.metadata[META_CAPTURE]["channels"])
    assert set(channels) == {"vcan0", "plant_bus"} and channels["vcan0"]["role"] == "robot"
    assert dst.metadata["robot_emu.convert"]["frames_out"] == str(sum(1 for _ in src.frames()))


def test_bad_input_and_output_are_refused_by_name(tmp_path, synthetic, capsys):
    (tmp_path / "x.mcap").write_bytes(b"")
    cases = [
        ((synthetic, tmp_path / "x.mf5"), "unknown file format '.mf5'; known: .mcap"),
        ((tmp_path / "none.log", tmp_path / "y.mcap"), "no such file"),
        ((synthetic, tmp_path / "x.mcap"), "exists; pass --force"),
        ((synthetic, synthetic, "--force"), "is the input itself"),
        ((synthetic, tmp_path / "z.log", "--run-config", "nowhere.json"), "--run-config"),
        ((synthetic, tmp_path / "z.log", "--remap", "vcan0"), "OUT_CHANNEL=IN_CHANNEL"),
        ((synthetic, tmp_path / "z.log", "--remap", "a=nosuch"), "no such channel"),
        ((synthetic, tmp_path / "z.log", "--ids", "0x80-0x10"), "not a range"),
        ((synthetic, tmp_path / "z.log", "--start-s", "2", "--end-s", "1"), "not before"),
    ]
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(b"not a blf file at all" * 10)
    cases.append(((garbage, tmp_path / "g.mcap"), "not readable as Vector BLF"))
    text = tmp_path / "garbage.log"
    text.write_text("this is no candump line\n")
    cases.append(((text, tmp_path / "t.mcap"), "not readable as candump -L log"))
    cases.append(((tmp_path / "x.mcap", tmp_path / "e.log"), "is not an MCAP file (it is empty"))
    for args, message in cases:
        assert cli(*args) == 2, args
        err = capsys.readouterr().err
        assert message in err, (args, err)
    assert not (tmp_path / "g.mcap").exists() and not (tmp_path / "t.mcap").exists()
    assert cli(synthetic, tmp_path / "x.mcap", "--force") == 0


# --- the python-can plugin -------------------------------------------------------------

def test_mcap_is_registered_as_a_python_can_format():
    readers = {e.name: e.value for e in entry_points(group="can.io.message_reader")}
    writers = {e.name: e.value for e in entry_points(group="can.io.message_writer")}
    assert readers.get(".mcap") == "robot_bus.capture.plugin:McapReader"
    assert writers.get(".mcap") == "robot_bus.capture.plugin:McapWriter"


def test_can_logreader_and_logger_read_and_write_captures(tmp_path, synthetic):
    msgs = list(can.LogReader(str(synthetic)))
    assert len(msgs) == len(SYNTHETIC)
    for m, f in zip(msgs, SYNTHETIC):
        assert (m.timestamp, m.channel, m.arbitration_id, bytes(m.data), m.is_fd, m.is_extended_id,
                m.bitrate_switch, m.error_state_indicator, m.is_error_frame, m.is_remote_frame,
                m.is_rx) == (f.time_ns / 1e9, *f[1:11])
        assert m.dlc == (f.dlc if f.dlc is not None else len(f.data))
    out = tmp_path / "logged.mcap"
    with can.Logger(str(out), keep_is_rx=True) as logger:     # SYNTHETIC's Tx frames stay Tx
        for m in msgs:
            logger(m)
        last_s = msgs[-1].timestamp + 1
        logger(can.Message(timestamp=last_s, arbitration_id=0x10, data=b"\x01",
                           is_extended_id=False))                            # no channel
        logger(can.Message(timestamp=last_s, arbitration_id=0x10, data=bytes(12),
                           check=False))                                     # classic > 8 B
    got = list(Capture(out).frames())
    assert len(got) == len(msgs) + 1
    for g, m in zip(got, msgs):
        assert g == CapturedFrame.from_message(m, time_ns=round(m.timestamp * 1e9))
    assert got[-1] == CapturedFrame(round(last_s * 1e9), "can0", 0x10, b"\x01")
    channels = json.loads(Capture(out).metadata[META_CAPTURE]["channels"])
    # by the frames that decode as the protocol: on vcan0 only SENSORS 0x281 (its 0x181
    # has 16 bytes, STATUS 12; 0x080 none, SYNC 4), on vcan1 only COMMAND 0x200 (its 0x302
    # has 12 bytes, MOTOR_TORQUE 8), robot_bus a heartbeat, can0 no frame of the protocol
    assert {n: v["role"] for n, v in channels.items()} == {
        "vcan0": "plant", "vcan1": "robot", "robot_bus": "robot", "can0": "unknown"}
    assert Capture(out).metadata[META_CAPTURE]["rejected"] == "1"


def test_can_logger_refuses_appending():
    with pytest.raises(CaptureError, match="appending"):
        can.Logger("x.mcap", append=True)


def _run(args, **kw):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120,
                          **kw)


def test_python_can_player_plays_a_capture(tmp_path, run_capture):
    """python -m can.player reads the capture through the entry point (in a fresh
    interpreter) and sends every frame onto an in-process virtual bus."""
    n = sum(1 for _ in Capture(run_capture).frames())
    r = _run(["-m", "can.player", "-i", "virtual", "-c", "convert-test", "--ignore-timestamps",
              "-v", "-v", "-v", str(run_capture)])
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stdout.splitlines() if line.startswith("Timestamp:")]
    assert len(lines) == n
    assert lines[0] == str(next(iter(can.LogReader(str(run_capture)))))

    # and what it sends arrives as recorded (a listener on the same virtual channel)
    script = textwrap.dedent(f"""
        import json, sys, can, can.player
        rx = can.Bus(interface="virtual", channel="convert-test")
        sys.argv = ["can.player", "-i", "virtual", "-c", "convert-test", "--ignore-timestamps",
                    {str(run_capture)!r}]
        can.player.main()
        got = []
        while (m := rx.recv(0)) is not None:
            got.append([m.arbitration_id, m.data.hex(), m.is_fd, m.bitrate_switch])
        print(json.dumps(got))
        """)
    r = _run(["-c", script])
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.splitlines()[-1])
    assert got == [[f.arbitration_id, f.data.hex(), f.is_fd, f.bitrate_switch]
                   for f in Capture(run_capture).frames()]


def test_python_can_logger_writes_a_capture(tmp_path):
    """python -m can.logger -f x.mcap over virtual: frames sent on the same channel in its
    process are in the capture; Ctrl-C (SIGINT) closes it cleanly."""
    out = tmp_path / "logger.mcap"
    script = textwrap.dedent(f"""
        import os, signal, sys, threading, time, can, can.logger
        from can.interfaces import virtual
        CH = "convert-logger-test"
        def send():
            tx = can.Bus(interface="virtual", channel=CH)
            while len(virtual.channels.get(CH, ())) < 2:     # wait for the logger's bus
                time.sleep(0.01)
            for i in range(50):
                tx.send(can.Message(arbitration_id=0x180 + i % 7, data=bytes([i] * 16),
                                    is_fd=True, bitrate_switch=True, is_extended_id=False))
            q = [q for q in virtual.channels[CH] if q is not tx.queue][0]
            while not q.empty():                            # wait until the logger has all
                time.sleep(0.01)
            time.sleep(0.3)
            os.kill(os.getpid(), signal.SIGINT)
        threading.Thread(target=send, daemon=True).start()
        sys.argv = ["can.logger", "-i", "virtual", "-c", CH, "--fd", "-f", {str(out)!r}]
        can.logger.main()
        """)
    r = _run(["-c", script])
    assert r.returncode == 0, r.stderr
    c = Capture(out)
    assert not c.truncated
    got = list(c.frames())
    assert [(f.channel, f.arbitration_id, f.data, f.is_fd, f.bitrate_switch) for f in got] == \
        [("convert-logger-test", 0x180 + i % 7, bytes([i] * 16), True, True) for i in range(50)]


def test_asc_start_in_the_first_100_ms_of_a_second_reads_back_at_the_right_time(tmp_path):
    """python-can 4.6's ASCWriter writes 32 ms as '.32' (read back as 320 ms); ours pads."""
    src = tmp_path / "early.mcap"
    t0 = 1_765_000_000_032_084_992          # 32 ms into its second
    with CaptureWriter(src) as w:
        for i in range(3):
            w.write_frame(CapturedFrame(t0 + i * 1_000_000, "can0", 0x123, b"\x01\x02", False))
    asc = tmp_path / "early.asc"
    assert cli(src, asc) == 0
    trigger = next(l for l in asc.read_text().splitlines() if l.startswith("Begin Triggerblock"))
    assert ".032 " in trigger, trigger
    back = list(can.ASCReader(str(asc), relative_timestamp=False))
    assert abs(back[0].timestamp - t0 / 1e9) < 1e-3        # the file holds its start to 1 ms
    assert [round((m.timestamp - back[0].timestamp) * 1e6) for m in back] == [0, 1000, 2000]


def test_the_plugin_flushes_an_idle_bus_files_local_frames_as_received_and_rotation(tmp_path):
    """A python-can logger killed while the bus is idle has its frames in the file; a frame
    python-can marks is_rx=False (SocketCAN: made on this host, e.g. by another process on
    vcan0) is filed as received unless keep_is_rx; python-can's rotating logger takes no
    plugin suffix (it lists its own)."""
    import shutil
    import time
    from robot_bus.capture.plugin import McapWriter
    path = tmp_path / "idle.mcap"
    writer = McapWriter(str(path))
    writer.on_message_received(can.Message(timestamp=1.7e9, arbitration_id=0x123, data=b"\x01",
                                           is_extended_id=False, channel="vcan0", is_rx=False))
    deadline = time.monotonic() + 2 * writer.writer.flush_interval_s + 0.5
    while time.monotonic() < deadline:      # nothing else arrives: the bus is idle
        time.sleep(0.05)
    snapshot = tmp_path / "killed.mcap"      # what a SIGKILL would leave: the file as it is
    shutil.copyfile(path, snapshot)
    got = list(Capture(snapshot).frames())
    assert got == [CapturedFrame(1_700_000_000_000_000_000, "vcan0", 0x123, b"\x01")]  # rx
    writer.stop()
    meta = Capture(path).metadata[META_CAPTURE]
    assert "1 frames python-can marked is_rx=False" in meta["direction"]
    kept = McapWriter(str(tmp_path / "kept.mcap"), keep_is_rx=True)
    kept.on_message_received(can.Message(timestamp=1.7e9, arbitration_id=0x10, is_rx=False,
                                         is_extended_id=False))
    kept.stop()
    assert [f.is_rx for f in Capture(tmp_path / "kept.mcap").frames()] == [False]
    with pytest.raises(ValueError, match="not supported by SizedRotatingLogger"):
        can.SizedRotatingLogger(str(tmp_path / "rotating.mcap"), max_bytes=1 << 20)
