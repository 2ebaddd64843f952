"""The distributed emulator on real SocketCAN, in a QEMU guest (tools/vcan_guest.py).

One guest boot per module runs tests/guest/socketcan_scenario.py: the nine
processes in lockstep on vcan0/vcan1 while can-utils' candump records both
buses and cansend/cangen inject bad frames.  The tests here read what came
back:

- the trace of the move equals, bit for bit, the same run configuration in
  one process (virtual) and over nine udp_multicast processes on the host;
- every frame of the candump capture decodes with the codec and with
  cantools, and every cycle is complete (SYNC, COMMAND, seven STATUS on
  vcan0; seven SENSORS and seven MOTOR_TORQUE on vcan1);
- the injected frames were rejected and counted, and the robot stayed safe.

In CI these must run (conftest.require fails instead of skipping).
"""
import json
import subprocess
import os
import random
import sys
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from conftest import IN_CI, assert_traces_identical, require
from robot_bus import protocol as p
from robot_bus.transport import bus_config
from robot_emu.closed_loop import Trace
from robot_emu.launcher import Launcher
from robot_emu.config import parse_scenario, read_yaml
from robot_emu.wiring import RunConfig, load_node_traces, merge_traces, prepare, run_in_process, \
    trace_from_nodes

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "robot_bus" / "data" / "robot_bus.dbc"


@pytest.fixture(scope="module")
def guest_run(tmp_path_factory):
    reuse = os.environ.get("ROBOT_EMU_GUEST_RESULTS")   # a kept earlier run (development only)
    if reuse and not IN_CI:
        return Path(reuse)
    from robot_emu import guest as vg
    ok, reason = vg.guest_available(prepare_if_missing=True)
    require(ok, reason)
    out = tmp_path_factory.mktemp("guest")
    scenario = parse_scenario(read_yaml(ROOT / "tests" / "guest" / "short_move.yaml", "scenario"),
                              p.N_AXES, "short_move.yaml")
    cfg = prepare(RunConfig(scenario=scenario,
                            bus=bus_config("socketcan"), pacing="lockstep",
                            timeout_s=30.0, startup_timeout_s=900.0))
    run_config = out / "run_config.prepared.json"
    run_config.write_text(cfg.to_json())
    play_log = make_play_log(out)
    t0 = time.monotonic()
    result = vg.run_in_guest([sys.executable, str(ROOT / "tests" / "guest" / "socketcan_scenario.py")],
                             timeout_s=1800, cwd=str(ROOT), keep_logs=out,
                             env={"GUEST_RUN_CONFIG": str(run_config),
                                  "GUEST_PLAY_LOG": str(play_log)})
    (out / "guest.stdout").write_text(result.stdout)
    (out / "guest.stderr").write_text(result.stderr)
    print(f"guest run: {time.monotonic() - t0:.0f} s (boot {result.boot_s:.1f} s)")
    launch_err = (out / "launch.stderr").read_text() if (out / "launch.stderr").exists() else ""
    assert result.returncode == 0, (f"guest scenario exited {result.returncode}\n"
                                    f"{result.stderr[-3000:]}\nlaunch:\n{launch_err[-3000:]}")
    return out


def make_play_log(out: Path) -> Path:
    """A short run recorded on the host, converted by robot-emu to a candump log for canplayer."""
    from robot_emu.capture_run import record_in_process
    cap = out / "play.mcap"
    record_in_process(prepare(RunConfig(scenario=parse_scenario(
        {"duration_s": 0.05}, p.N_AXES, "play"), bus=bus_config("virtual"))), cap)
    log = out / "play.log"
    r = subprocess.run([sys.executable, "-m", "robot_emu", "convert", str(cap), str(log),
                        "--remap", "vcan0=robot_bus,vcan1=plant_bus", "--quiet"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return log


def run_config_of(guest_dir: Path) -> RunConfig:
    return RunConfig.from_json((guest_dir / "run_config.json").read_text())


def test_socketcan_lockstep_tracks_the_move_on_all_axes(guest_run):
    cfg = run_config_of(guest_run)
    assert cfg.bus.robot.interface == "socketcan" and cfg.pacing == "lockstep"
    trace = Trace.load(guest_run / "trace.npz")
    assert trace.n_cycles == cfg.n_cycles
    q2, q2d = trace["q2_rad"], trace["q2d_rad"]
    move = q2d[-1] - q2d[0]
    assert np.all(np.abs(move) > np.radians(2.5))                      # every axis was moved
    went = (q2[-1] - q2[0]) / move
    assert np.all(went > 0.7), went                                    # and followed (0.35 s
    assert np.all(np.abs(q2[-1] - q2d[-1]) < 0.3 * np.abs(move))      # of 3-10 Hz joints)
    reports = json.loads((guest_run / "reports.json").read_text())
    assert all(r["exit_code"] == 0 for r in reports.values()), reports


def test_socketcan_trace_matches_one_process_and_udp_multicast(guest_run, tmp_path):
    guest = Trace.load(guest_run / "trace.npz")
    cfg = run_config_of(guest_run)
    local = replace(RunConfig.from_json(cfg.to_json()), bus=bus_config("virtual"),
                    trace_dir=None)
    reports, nodes = run_in_process(local)
    assert_traces_identical(guest, trace_from_nodes(nodes, local.period_s), "socketcan vs virtual")
    udp = replace(RunConfig.from_json(cfg.to_json()), timeout_s=2.0,
                  bus=bus_config("udp_multicast",
                                 robot_port=random.Random().randrange(40000, 60000, 2)),
                  trace_dir=str(tmp_path / "nodes"))
    launcher = Launcher(udp, run_dir=tmp_path / "logs")
    launcher.start()
    result = launcher.wait(max_wall_s=300)
    assert result.ok, result.failures
    assert_traces_identical(guest, merge_traces(*load_node_traces(udp.trace_dir), udp.period_s),
                     "socketcan vs udp_multicast")


def read_capture(path: Path) -> list[can.Message]:
    return list(can.LogReader(str(path)))


INJECTED_UNKNOWN = {0x123, 0x7F0}


def codec_fields(kind, value) -> dict:
    """The codec's physical values under the DBC's signal names."""
    n = kind.name
    if n == "SYNC":
        return {"cycle": value}
    if n == "COMMAND":
        d = {"cycle16": value.cycle16, "mode": int(value.mode)}
        for a in p.JOINT_NODE_IDS:
            d[f"q2d_{a}"] = value.q2d_rad[a - 1]
            d[f"gravity_{a}"] = value.gravity_nm[a - 1]
            d[f"enable_{a}"] = int(value.enabled(a))
        return d
    if n == "STATUS":
        return {"cycle16": value.cycle16, "state": int(value.state), "flags": value.flags,
                "q2": value.q2_rad, "tau": value.tau_nm, "tau_m": value.tau_m_nm}
    if n == "SENSORS":
        return {"cycle16": value.cycle16, "q1": value.q1_rad, "q2": value.q2_rad,
                "tau": value.tau_nm}
    if n == "MOTOR_TORQUE":
        return {"cycle16": value.cycle16, "flags": value.flags, "tau_m": value.tau_m_nm,
                "brake": int(value.brake)}
    return {}


def test_every_captured_frame_decodes_with_the_codec_and_cantools(guest_run):
    cantools = pytest.importorskip("cantools")
    db = cantools.database.load_file(str(DBC))
    frames = read_capture(guest_run / "vcan0.log") + read_capture(guest_run / "vcan1.log")
    assert len(frames) > 16 * run_config_of(guest_run).n_cycles
    undecodable = []
    checked = defaultdict(int)
    for msg in frames:
        data = bytes(msg.data)
        try:
            kind, value = p.decode(msg.arbitration_id, data)
        except p.ProtocolError:
            undecodable.append((msg.arbitration_id, len(data)))
            continue
        decoded = db.decode_message(msg.arbitration_id, data, decode_choices=False)
        for name, expected in codec_fields(kind, value).items():
            assert decoded[name] == expected, (kind.name, name, decoded[name], expected)
        if kind.fd:
            assert msg.is_fd and msg.bitrate_switch, msg
        checked[kind.name] += 1
    assert {"SYNC", "COMMAND", "STATUS", "SENSORS", "MOTOR_TORQUE", "HEARTBEAT", "NMT",
            "SDO_REQUEST", "SDO_RESPONSE"} <= set(checked), checked
    # exactly the injected frames do not decode: 0x123, 5 x 0x7F0, 1+3 short COMMANDs,
    # one short STATUS (the out-of-range COMMAND decodes: its values are refused later)
    assert sorted(undecodable) == sorted([(0x123, 4)] + [(0x7F0, 8)] * 5 + [(0x200, 3)]
                                         + [(0x200, 5)] * 3 + [(0x181, 1)]), undecodable


def test_capture_has_complete_cycles(guest_run):
    cfg = run_config_of(guest_run)
    robot = [m for m in read_capture(guest_run / "vcan0.log")]
    plant = [m for m in read_capture(guest_run / "vcan1.log")]
    per_cycle = defaultdict(list)
    sync_cycles = []
    hostile = []
    current = None
    for m in robot:
        try:
            kind, value = p.decode(m.arbitration_id, bytes(m.data))
        except p.ProtocolError:
            continue
        if kind.name == "SYNC":
            current = value
            sync_cycles.append(value)
            per_cycle[current].append("SYNC")
        elif kind.name == "COMMAND" and current is not None:
            if max(abs(q) for q in value.q2d_rad) > 100:    # the injected out-of-range one
                hostile.append(value)
                continue
            assert value.cycle16 == p.cycle16(current)
            per_cycle[current].append("COMMAND")
        elif kind.name == "STATUS" and current is not None:
            assert value.cycle16 == p.cycle16(current), "STATUS of another cycle"
            per_cycle[current].append(f"STATUS{kind.node_id}")
    assert len(hostile) == 1
    assert sync_cycles == list(range(cfg.n_cycles))             # consecutive, none lost
    expected = ["SYNC", "COMMAND"] + [f"STATUS{a}" for a in p.JOINT_NODE_IDS]
    for k in sync_cycles:
        got = per_cycle[k]
        assert got[:2] == ["SYNC", "COMMAND"], (k, got)
        assert sorted(got) == sorted(expected), (k, got)
    counts = defaultdict(int)
    for m in plant:
        kind, value = p.decode(m.arbitration_id, bytes(m.data))
        counts[kind.name] += 1
    assert counts["SENSORS"] == 7 * cfg.n_cycles
    assert counts["MOTOR_TORQUE"] >= 7 * cfg.n_cycles


def test_injected_frames_are_rejected_counted_and_the_robot_stays_safe(guest_run):
    injected = (guest_run / "injected.txt").read_text().splitlines()
    assert len(injected) == 6
    reports = json.loads((guest_run / "reports.json").read_text())
    ctrl = reports["robot-controller"]["rejected_by_reason"]
    assert ctrl.get("unknown COB-ID", 0) == 1 + 5, ctrl          # 0x123 and five 0x7F0
    assert ctrl.get("STATUS length", 0) == 1, ctrl
    # on socketcan the master sees no echo of its own frames: the injected COMMANDs
    # (three cangen, two cansend) are counted as coming from another master
    assert ctrl.get("COMMAND from another master", 0) == 5, ctrl
    for a in p.JOINT_NODE_IDS:
        j = reports[f"joint-{a}"]["rejected_by_reason"]
        assert j.get("COMMAND length", 0) == 1 + 3, j              # cansend + cangen x3
        # the out-of-range COMMAND carries cycle 1, long past by then: refused as stale
        # before its set-points matter (those of the live cycle: test_hostile_frames.py)
        assert j.get("COMMAND stale", 0) == 1, j
    # safe: nobody faulted, every joint stayed OPERATIONAL to the end (STATUS in the trace)
    ctrl_trace = np.load(guest_run / "robot-controller.npz") \
        if (guest_run / "robot-controller.npz").exists() else None
    if ctrl_trace is not None:
        assert (ctrl_trace["status_state"] == int(p.JointState.OPERATIONAL)).all()
    assert reports["robot-controller"]["failure"] is None
    assert all(reports[f"joint-{a}"]["state"] == "STOPPED" for a in p.JOINT_NODE_IDS)


# --- captures on real SocketCAN -----------------------------------------------------

def candump_frames(path: Path) -> list[can.Message]:
    """A candump -L log read by python-can's own reader."""
    return list(can.io.CanutilsLogReader(str(path)))


def frame_key(f) -> tuple:
    return (f.arbitration_id, bytes(f.data), f.is_fd, f.bitrate_switch, f.error_state_indicator,
            f.is_extended_id if isinstance(f, can.Message) else f.is_extended)


def test_launch_record_on_socketcan_holds_what_candump_saw_with_the_same_kernel_time(guest_run):
    from robot_bus.capture.reader import Capture
    from robot_bus.capture import META_RECORDER
    cap = Capture(guest_run / "launch.mcap")
    assert not cap.truncated
    assert set(cap.channel_names()) == {"vcan0", "vcan1"}
    for channel in ("vcan0", "vcan1"):
        # Capture.frames() is in receive-time order; candump prints in socket order, and
        # frames from different senders need not reach the socket in timestamp order
        dumped = sorted(((round(m.timestamp * 1e6), frame_key(m))
                         for m in candump_frames(guest_run / f"{channel}.log")))
        recorded = [(f.time_ns // 1000, frame_key(f)) for f in cap.frames(channels=[channel])]
        times_us = [t for t, _ in recorded]
        assert times_us == sorted(times_us)
        # two frames within one microsecond are in ns order here, which candump's us cannot
        # tell: both sides compare sorted by (time, frame)
        recorded.sort()
        # candump started before and stopped after the recorder: the recording is a
        # contiguous run of candump's frames, with the same kernel receive time of each
        # (candump in us, the recorder in ns)
        start = dumped.index(recorded[0])
        assert dumped[start:start + len(recorded)] == recorded, channel
        assert len(recorded) > 16 * run_config_of(guest_run).n_cycles // 2
    rec = json.loads(cap.metadata[META_RECORDER]["interface_drops"])
    assert rec == {"vcan0": 0, "vcan1": 0}
    assert cap.json_attachment("run_config.json")["bus"]["interface"] == "socketcan"


def test_canplayer_playback_is_recorded_frame_for_frame_also_remapped(guest_run):
    """canplayer plays the log as logged (vcan0, vcan1), then vcan1=vcan0 (the log's vcan0
    frames onto vcan1); robot-emu record records both buses."""
    from robot_bus.capture.reader import Capture
    played = candump_frames(guest_run / "play.log")
    logged = {ch: [m for m in played if m.channel == ch] for ch in ("vcan0", "vcan1")}
    assert len(logged["vcan0"]) > 300 and len(logged["vcan1"]) > 500
    cap = Capture(guest_run / "played.mcap")
    assert not cap.truncated
    assert (guest_run / "played.exit").read_text().strip() == "0", \
        (guest_run / "played.record.stderr").read_text()               # no socket drops
    # the kernel's backlog drops (no socket sees them), in case frames are missing
    softnet = (guest_run / "softnet_stat.txt").read_text()
    got = {ch: list(cap.frames(channels=[ch])) for ch in ("vcan0", "vcan1")}
    assert [frame_key(f) for f in got["vcan0"]] == [frame_key(m) for m in logged["vcan0"]], softnet
    assert [frame_key(f) for f in got["vcan1"]] == [frame_key(m) for m in
                                                    logged["vcan1"] + logged["vcan0"]], softnet
    # canplayer keeps the log's timing: gaps within 20 ms of the log's (median; TCG guest)
    gaps_log = np.diff([m.timestamp for m in logged["vcan0"]])
    gaps_rec = np.diff([f.time_ns for f in got["vcan0"]]) / 1e9
    assert np.median(np.abs(gaps_rec - gaps_log)) < 0.02


def test_a_stalled_recorder_counts_the_frames_its_socket_dropped(guest_run):
    from robot_bus.capture.reader import Capture
    from robot_bus.capture import META_RECORDER
    assert (guest_run / "drops.exit").read_text().strip() == "1"     # record exits 1 on drops
    cap = Capture(guest_run / "drops.mcap")
    meta = cap.metadata[META_RECORDER]
    drops = json.loads(meta["interface_drops"])["vcan0"]
    recorded = sum(1 for f in cap.frames() if f.arbitration_id == 0x7F1)
    assert drops > 0 and recorded > 0
    assert recorded + drops == 5000, (recorded, drops)
    err = (guest_run / "drops.record.stderr").read_text()
    assert "dropped frames" in err and f"vcan0 {drops}" in err


def test_candump_of_a_live_run_converts_to_mcap_and_passes_replay_check(guest_run, tmp_path):
    mcap_path = tmp_path / "candump.mcap"
    r = subprocess.run([sys.executable, "-m", "robot_emu", "convert", str(guest_run / "both.log"),
                        str(mcap_path), "--run-config", str(guest_run / "run_config.json")],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "robot_emu", "replay", str(mcap_path), "--as",
                        "robot-controller", "--check"],
                       capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "identical" in (r.stdout + r.stderr)


def test_frames_from_another_process_keep_their_meaning_in_every_recording(guest_run):
    """cansend's remote frame asking for 5 bytes, 8 bytes sent with raw DLC 0xD, an
    extended frame and a controller-problem error frame: candump's own log (read by robot_bus.capture.candump), robot-emu record's
    capture and python-can's logger writing .mcap through the plugin all hold the same
    frames with the same kernel time; the logger files them as received (another
    process sent them), not as its own."""
    from robot_bus.capture.candump import CandumpReader
    from robot_bus.capture.frames import CapturedFrame
    from robot_bus.capture.reader import Capture
    for name in ("foreign_candump", "foreign_logger", "foreign"):
        assert (guest_run / f"{name}.exit").read_text().strip() in ("0", "130"), name
    dumped = [CapturedFrame.from_message(m, time_ns=round(m.timestamp * 1e6) * 1000)
              for m in CandumpReader(guest_run / "foreign.log")]
    # the raw DLC reaches the bus only where cansend and the kernel carry len8_dlc
    # (can-utils 2020.11 here does not): whatever candump saw, the others must hold too
    raw_dlc = dumped[1].dlc
    assert raw_dlc in (None, 13)
    want = [("123", True, 5, b""), ("124", False, raw_dlc, bytes.fromhex("0011223344556677")),
            ("1F334455", False, None, b"\x01\x02"), ("4", False, None, bytes([0, 1]) + bytes(6))]
    assert [(f"{f.arbitration_id:X}", f.is_remote, f.dlc, f.data) for f in dumped] == want
    assert [f.is_error for f in dumped] == [False, False, False, True]
    recorded = list(Capture(guest_run / "foreign.mcap").frames())
    logged = list(Capture(guest_run / "foreign_logger.mcap").frames())
    for frames in (recorded, logged):
        assert [f._replace(time_ns=0) for f in frames] == \
            [f._replace(time_ns=0) for f in dumped], frames
        # the same kernel receive time: candump in us, the others in ns (float s: ~0.24 us)
        assert all(abs(a.time_ns - b.time_ns) < 1000 for a, b in zip(frames, dumped))
    assert all(f.is_rx for f in logged)
