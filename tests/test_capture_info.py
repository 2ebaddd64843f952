"""`robot-emu capture info` and `capture plot`: numbers against an independent
count of the frames read back with the mcap library, bus load against
robot_bus.bustime, truncated and rotated captures, the PNG, and clear errors."""
from __future__ import annotations

import json
from collections import Counter, defaultdict

import numpy as np
import pytest

from conftest import short_run
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from robot_bus import protocol as p
from robot_bus.bustime import BusTiming, frame_time_s
from robot_bus.capture.reader import Capture
from robot_bus.transport import bus_config
from robot_emu.capture_run import record_in_process
from robot_emu.cli import main
from robot_emu.commands.capture import NOT_CLEAN, capture_info, joint_signals
from robot_emu.wiring import RunConfig

RAW = ("from_can_bus", "from_can_bus_fd")


def short_config(duration_s: float = 0.15) -> RunConfig:
    return short_run(duration_s, 0.03, 0.1, bus=bus_config("virtual"))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    cfg = short_config()
    path, reports, _nodes = record_in_process(cfg, tmp_path_factory.mktemp("info") / "run.mcap")
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    return cfg, path


def independent_count(path):
    """Raw frames per channel and COB-ID, times and wire time, by the mcap library alone."""
    per_id = defaultdict(Counter)
    wire = Counter()
    times = []
    timing = BusTiming()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, channel, message, m in reader.iter_decoded_messages():
            channel_name, leaf = channel.topic.strip("/").split("/")
            if leaf not in RAW:
                continue
            is_fd = leaf.endswith("_fd")
            n = m.len if is_fd else m.dlc
            assert not is_fd or "brs" in m.header.frame_id.split()
            per_id[channel_name][m.id] += 1
            wire[channel_name] += frame_time_s(n, timing, fd=is_fd)
            times.append(message.log_time)
    return per_id, wire, (max(times) - min(times)) / 1e9


def test_info_counts_frames_per_channel_and_id_and_the_bus_load(recorded):
    cfg, path = recorded
    info = capture_info(path)
    per_id, wire, duration_s = independent_count(path)
    assert info["truncated"] is False and info["recovered"] is None
    assert info["duration_s"] == pytest.approx(duration_s, abs=1e-9)
    assert info["frames"] == sum(sum(c.values()) for c in per_id.values())
    assert set(info["channels"]) == set(per_id) == {"robot_bus", "plant_bus"}
    for name, ch in info["channels"].items():
        assert ch["frames"] == sum(per_id[name].values())
        assert {int(r["id"], 16): r["frames"] for r in ch["ids"]} == dict(per_id[name])
        assert ch["frames_per_s"] == pytest.approx(ch["frames"] / duration_s)
        assert ch["bus_load"] == pytest.approx(wire[name] / duration_s, rel=1e-12)
    robot = {r["message"]: r for r in info["channels"]["robot_bus"]["ids"]}
    assert robot["SYNC"]["frames"] == robot["COMMAND"]["frames"] == cfg.n_cycles
    assert (robot["STATUS_3"]["node"], robot["STATUS_3"]["sender"]) == ("joint 3", "joint 3")
    assert (robot["HEARTBEAT_PLANT"]["node"], robot["SDO_REQUEST_5"]["sender"]) \
        == ("plant", "robot controller")
    plant = {r["message"]: r for r in info["channels"]["plant_bus"]["ids"]}
    assert (plant["SENSORS_7"]["frames"], plant["SENSORS_7"]["sender"]) == (cfg.n_cycles, "plant")
    assert info["channels"]["plant_bus"]["role"] == "plant"


def test_info_reports_recorder_configuration_topics_and_attachments(recorded):
    cfg, path = recorded
    info = capture_info(path)
    rec = info["recorder"]
    assert rec["clean"] and rec["interface_drops"] == {"robot_bus": 0, "plant_bus": 0}
    assert rec["rejected"] == 0 and rec["stopped_by"] == "end of run"
    conf = info["configuration"]
    assert conf["protocol_version"] == p.PROTOCOL_VERSION
    assert set(conf["channels"]) == {"robot_bus", "plant_bus"}
    run = conf["run_config"]
    assert (run["pacing"], run["variant"], run["n_cycles"], run["period_s"]) == (
        "lockstep", cfg.scenario.variant, cfg.n_cycles, cfg.period_s)
    assert run["duration_s"] == cfg.scenario.duration_s
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {summary.channels[cid].topic: n
              for cid, n in summary.statistics.channel_message_counts.items()}
    assert {t: v["messages"] for t, v in info["topics"].items()} == counts
    assert counts["/robot_emu/set_points"] == cfg.n_cycles
    assert {a["name"] for a in info["attachments"]} == {"run_config.json", "robot_bus.dbc",
                                                        "robot_model.urdf", "drives.yaml",
                                                        "gains.yaml"}


def test_info_text_and_json_on_the_command_line(recorded, capsys):
    _cfg, path = recorded
    assert main(["capture", "info", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads(json.dumps(capture_info(path)))
    assert main(["capture", "info", str(path)]) == 0
    text = capsys.readouterr().out
    load = capture_info(path)["channels"]["robot_bus"]["bus_load"]
    assert f"bus load {100 * load:.1f} %" in text
    assert "complete" in text and "interface drops plant_bus 0, robot_bus 0" in text
    assert "0x080      SYNC" in text and "pacing lockstep" in text


def raw_messages_in_prefix(path) -> int:
    """Raw-frame messages the mcap library reads from a file up to where it breaks."""
    n, topics = 0, {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and topics[record.channel_id].split("/")[-1] in RAW:
                    n += 1
        except Exception:
            pass
    return n


def test_a_truncated_capture_is_reported_with_what_was_recovered(tmp_path, capsys):
    # small chunks, so that a cut amid the frames leaves many whole ones
    path, _r, _n = record_in_process(short_config(0.1), tmp_path / "whole.mcap",
                                     chunk_size_bytes=8192)
    data = path.read_bytes()
    # cut where a killed recorder would have stopped: amid the frames, before the
    # recorder's closing metadata (its first mention; the summary's index comes later)
    end_of_run = data.index(b"robot_emu.recorder")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: end_of_run * 2 // 3])
    info = capture_info(cut)
    assert info["truncated"] is True
    expected = raw_messages_in_prefix(cut)
    assert capture_info(path)["frames"] // 4 < expected < capture_info(path)["frames"]
    assert info["recovered"]["frames"] == info["frames"] == expected
    assert info["recorder"]["clean"] is False and info["recorder"]["interface_drops"] == NOT_CLEAN
    assert main(["capture", "info", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "TRUNCATED" in text and f"recovered: {expected} frames" in text and NOT_CLEAN in text
    # and it still plots
    assert main(["capture", "plot", str(cut), "--axes", "2"]) == 0
    assert (tmp_path / "cut.png").stat().st_size > 0


def test_a_rotated_set_is_one_capture(tmp_path):
    path, _reports, _nodes = record_in_process(short_config(0.1), tmp_path / "rot.mcap",
                                               chunk_size_bytes=4096, max_bytes=32768)
    files = sorted(tmp_path.glob("rot_*.mcap"))
    assert len(files) > 1 and not (tmp_path / "rot.mcap").exists()
    info = capture_info(tmp_path / "rot.mcap")
    assert [f["path"] for f in info["files"]] == [str(f) for f in files]
    assert info["frames"] == sum(capture_info(f)["frames"] for f in files)
    assert info["channels"]["robot_bus"]["ids"][1]["message"] == "SYNC"
    assert info["channels"]["robot_bus"]["ids"][1]["frames"] == 100


def png_pixels(path):
    import matplotlib.image as mpimg
    return mpimg.imread(path)


def test_plot_writes_a_png_of_the_joint_signals(recorded, tmp_path, capsys):
    _cfg, path = recorded
    out = tmp_path / "axes.png"
    assert main(["capture", "plot", str(path), "-o", str(out), "--axes", "1,3"]) == 0
    assert str(out) in capsys.readouterr().out
    img = png_pixels(out)
    # figure: 3 columns of 4.6 in, 1.9 in per axis + 0.9 in, at 110 dpi
    assert img.shape[:2] == (round((1.9 * 2 + 0.9) * 110), round(3 * 4.6 * 110))
    rgb = img[..., :3]
    assert (rgb < 0.9).any(axis=-1).mean() > 0.02            # lines and text, not blank
    # coloured pixels: the q2 (C0 blue) and tau_m (C3 red) lines are drawn
    blue = (rgb[..., 2] > 0.6) & (rgb[..., 0] < 0.3)
    red = (rgb[..., 0] > 0.7) & (rgb[..., 1] < 0.3)
    assert blue.sum() > 200 and red.sum() > 200
    # default output: next to the input
    assert main(["capture", "plot", str(path)]) == 0
    assert png_pixels(path.with_suffix(".png")).shape[:2] == (round((1.9 * 7 + 0.9) * 110),
                                                              round(3 * 4.6 * 110))


def test_plot_signals_from_decoded_topics_equal_those_decoded_from_raw_frames(recorded):
    cfg, path = recorded
    cap = Capture(path)
    topics = joint_signals(cap)
    raw = joint_signals(cap, decode=True)
    assert topics["source"] == "decoded topics" and raw["source"] == "raw frames, decoded"
    assert topics["cycles"] and raw["cycles"]
    for key in ("q2", "tau", "tau_m", "q2d"):
        assert np.array_equal(topics[key][0], raw[key][0]), key
        assert np.array_equal(topics[key][1], raw[key][1]), key
    assert topics["q2"][0].tolist() == list(range(cfg.n_cycles))


def test_plot_of_a_raw_only_capture_decodes_on_the_fly(tmp_path):
    path, _r, _n = record_in_process(short_config(0.05), tmp_path / "raw.mcap", decoded=False)
    cap = Capture(path)
    assert not any(t.startswith("/robot_emu/joint") for t in cap.topic_counts())
    sig = joint_signals(cap)
    assert sig["source"] == "raw frames, decoded" and sig["q2"][1].shape == (50, 7)
    assert main(["capture", "plot", str(path)]) == 0
    assert png_pixels(tmp_path / "raw.png").shape[2] in (3, 4)


def test_errors_name_the_file_and_what_is_wrong(tmp_path, capsys):
    assert main(["capture", "info", str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap: no such capture" in capsys.readouterr().err
    text = tmp_path / "log.mcap"
    text.write_text("(1.0) vcan0 080##0000000\n")
    assert main(["capture", "info", str(text)]) == 2
    err = capsys.readouterr().err
    assert "log.mcap is not an MCAP file" in err and "MCAP0" in err
    assert main(["capture", "plot", str(text)]) == 2
    assert "is not an MCAP file" in capsys.readouterr().err
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["capture", "info", str(empty)]) == 2
    assert "it is empty" in capsys.readouterr().err


def test_bad_plot_axes_are_refused(recorded, capsys):
    _cfg, path = recorded
    assert main(["capture", "plot", str(path), "--axes", "0,9"]) == 2
    assert "--axes" in capsys.readouterr().err


def test_roles_come_from_frames_that_decode_and_error_frames_are_named_as_such(tmp_path,
                                                                               capsys):
    """A candump log of a plant bus with one bus-error frame (class 0x080, the SYNC COB-ID)
    and a foreign bus whose CANopen device sends TPDO1 on 0x181 (STATUS_1's ID, but 8
    classic bytes): the plant bus is 'plant', the foreign one 'unknown', the error frame
    is listed as one, and replay keeps the foreign bus on its own device."""
    from robot_bus.capture.replay import capture_channel_roles, resolve_targets
    sensors = p.encode_sensors(5, 1, 0.5, 0.25, -3.0).hex().upper()
    log = tmp_path / "foreign.log"
    log.write_text("\n".join([
        f"(1700000000.000100) vcan1 281##1{sensors}",
        "(1700000000.000200) vcan1 20000080#0000080000000000",
        f"(1700000000.000300) vcan1 282##1{p.encode_sensors(5, 2, 0.5, 0.25, -3.0).hex()}",
        "(1700000000.000400) vcan2 181#1122334455667788",
        "(1700000000.000500) vcan2 181#1122334455667789",
    ]) + "\n")
    out = tmp_path / "foreign.mcap"
    assert main(["convert", str(log), str(out)]) == 0
    info = capture_info(out)
    assert info["channels"]["vcan1"]["role"] == "plant"
    assert info["channels"]["vcan2"]["role"] is None          # no bus of this protocol
    rows = {r["id"]: r for r in info["channels"]["vcan1"]["ids"]}
    assert rows["0x00000080"]["message"] == "error frame (bus error)"
    assert rows["0x281"]["message"] == "SENSORS_1" and rows["0x282"]["message"] == "SENSORS_2"
    (tpdo,) = info["channels"]["vcan2"]["ids"]
    assert tpdo["message"].startswith("unknown (not STATUS_1") and tpdo["frames"] == 2
    roles = capture_channel_roles(Capture(out).metadata)
    targets = resolve_targets(["vcan1", "vcan2"], {}, roles, bus_config("socketcan"))
    assert targets["vcan2"].endpoint.channel == "vcan2"      # not onto the robot bus vcan0
    assert targets["vcan1"].endpoint.channel == bus_config("socketcan").plant.channel
