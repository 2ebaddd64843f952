"""Replay of captures onto live buses (robot_bus.capture.replay, `robot-emu replay`).

A capture of a real in-process run is replayed onto virtual and udp_multicast
buses while listeners in this process take every frame; what arrives must be
the selected frames (IDs, data, flags, order).  Timing is asserted on the
schedule the core computes, never on the wall clock.
"""
from __future__ import annotations

import os
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import short_run

from robot_bus import protocol as p
from robot_bus.capture import CaptureError
from robot_bus.capture.frames import CapturedFrame
from robot_bus.capture.reader import Capture
from robot_bus.capture import replay as rp
from robot_bus.capture.writer import CaptureWriter
from robot_bus.transport import BusEndpoint, bus_config, open_bus
from robot_emu.capture_run import record_in_process
from robot_emu.wiring import RunConfig, prepare

ROOT = Path(__file__).resolve().parents[1]
T0 = 1_765_000_000_000_000_000
FAST = 50.0          # replay speed in tests that check content, not pacing


def short_config(duration_s=0.1) -> RunConfig:
    """As tests/test_bus_emulator.py: a short move over virtual buses."""
    return short_run(duration_s, 0.02, 0.05, bus=bus_config("virtual"))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    _, reports, _ = record_in_process(prepare(short_config()), path)
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    return path


def unique_port() -> int:
    return random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000, 2)


def key(x) -> tuple:
    """What must survive the replay, from a CapturedFrame or a received can.Message."""
    if isinstance(x, CapturedFrame):
        return (x.arbitration_id, bytes(x.data), x.is_fd, x.bitrate_switch,
                x.error_state_indicator, x.is_remote, x.is_extended)
    return (x.arbitration_id, bytes(x.data), x.is_fd, x.bitrate_switch,
            x.error_state_indicator, x.is_remote_frame, x.is_extended_id)


def drain(bus, expected: int, timeout_s: float = 5.0) -> list:
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < expected and time.monotonic() < deadline:
        msg = bus.recv(0.2)
        if msg is not None:
            out.append(msg)
    while (msg := bus.recv(0.05)) is not None:   # anything beyond what was expected
        out.append(msg)
    return out


def replay_and_listen(frames, cfg, *, remap=None, roles=None, speed=FAST, loops=1, **play_kw):
    """Plan ``frames`` onto ``cfg``'s buses, play it, return (plan, report, {endpoint: msgs})."""
    selected = rp.select_frames(frames, rp.Selection())
    targets = rp.resolve_targets(sorted({f.channel for f in frames}), remap or {},
                                 roles if roles is not None else {}, cfg)
    plan = rp.Plan.build(selected, targets, speed=speed, loops=loops)
    endpoints = {t.endpoint for t in targets.values()}
    listeners = {ep: open_bus(ep, fd=True) for ep in endpoints}
    buses = rp.open_buses(targets)
    try:
        report = rp.play(plan, buses, **play_kw)
        counts = {ep: sum(n for ch, n in report.sent.items() if targets[ch].endpoint == ep)
                  for ep in endpoints}
        received = {ep: drain(bus, counts[ep]) for ep, bus in listeners.items()}
    finally:
        rp.close_buses(buses.values())
        for b in listeners.values():
            b.shutdown()
    return plan, report, received


def virtual_config(tag: str):
    return bus_config("virtual", f"replay-{tag}-robot-{os.getpid()}", f"replay-{tag}-plant-{os.getpid()}")


def synthetic(n=20, spacing_ns=1_000_000, channel="robot_bus", gap_at=None, gap_ns=0):
    frames, t = [], T0
    for i in range(n):
        if i == gap_at:
            t += gap_ns
        frames.append(CapturedFrame(t, channel, p.SYNC_ID, p.encode_sync(i), True, False, True))
        t += spacing_ns
    return frames


def write_capture(path, frames, channels_meta=None):
    import json
    meta = {}
    if channels_meta is not None:
        meta = {"robot_emu.capture": {"channels": json.dumps(channels_meta)}}
    with CaptureWriter(path, metadata=meta) as w:
        for f in frames:
            w.write_frame(f)
    return path


# --- what arrives -------------------------------------------------------------------------

def test_every_frame_arrives_with_its_data_flags_and_order_over_virtual(recorded):
    cap = Capture(recorded)
    frames = list(cap.frames())
    cfg = virtual_config("all")
    roles = rp.capture_channel_roles(cap.metadata)
    assert roles == {"robot_bus": "robot", "plant_bus": "plant"}
    plan, report, received = replay_and_listen(frames, cfg, roles=roles)
    assert report.total_failed == 0 and not report.interrupted
    for channel, ep in (("robot_bus", cfg.robot), ("plant_bus", cfg.plant)):
        want = [key(f) for f in frames if f.channel == channel]
        assert [key(m) for m in received[ep]] == want, channel
        assert report.sent[channel] == len(want)
    # the run's FD frames carry BRS, its service frames are classic: both kinds went through
    kinds = {(m.is_fd, m.bitrate_switch) for msgs in received.values() for m in msgs}
    assert kinds == {(True, True), (False, False)}
    assert report.timing.count == len(frames)


def expected_sender_ids(node: int) -> set[int]:
    """The COB-IDs node ``node`` sends, written out from docs/protocol.md's table."""
    own = {p.EMCY_BASE + node, p.HEARTBEAT_BASE + node}
    if node == p.CONTROLLER_NODE_ID:   # the master: broadcasts and every SDO request
        return own | {p.NMT_ID, p.SYNC_ID, p.COMMAND_ID} | {p.SDO_REQUEST_BASE + j
                                                            for j in p.JOINT_NODE_IDS}
    if node == p.PLANT_NODE_ID:
        return own | {p.SENSORS_BASE + j for j in p.JOINT_NODE_IDS}
    # a joint DSP: its cyclic answers and, as the SDO server, its SDO responses
    return own | {p.STATUS_BASE + node, p.MOTOR_TORQUE_BASE + node, p.SDO_RESPONSE_BASE + node}


def test_nodes_joint_3_over_udp_multicast_sends_exactly_joint_3s_frames(recorded):
    cap = Capture(recorded)
    all_frames = list(cap.frames())
    selected = rp.select_from_capture(cap, rp.Selection(nodes=rp.parse_nodes("joint-3")))
    ids = {f.arbitration_id for f in selected.frames}
    assert ids == {0x183, 0x303, 0x583, 0x703}      # no EMCY (0x083) in a run without faults
    want = [f for f in all_frames if f.arbitration_id in expected_sender_ids(3)]
    assert selected.frames == want
    assert selected.skipped == {rp.SKIP_NODE: len(all_frames) - len(want)}
    cfg = bus_config("udp_multicast", robot_port=unique_port())
    plan, report, received = replay_and_listen(selected.frames, cfg,
                                               roles=rp.capture_channel_roles(cap.metadata))
    assert {t.endpoint for t in plan.targets.values()} == {cfg.robot, cfg.plant}
    for channel, ep in (("robot_bus", cfg.robot), ("plant_bus", cfg.plant)):
        assert [key(m) for m in received[ep]] == [key(f) for f in want if f.channel == channel]


def test_node_filters_follow_the_protocols_senders():
    every_id = [i for i in range(0x800) if _known(i)]
    frames = [CapturedFrame(T0 + n, "robot_bus", i, b"") for n, i in enumerate(every_id)]
    for name, node in (("robot-controller", p.CONTROLLER_NODE_ID), ("plant", p.PLANT_NODE_ID),
                       ("joint-3", 3), ("7", 7)):
        got = {f.arbitration_id for f in rp.select_frames(frames, rp.Selection(
            nodes=rp.parse_nodes(name))).frames}
        assert got == expected_sender_ids(node), name
    joints = rp.select_frames(frames, rp.Selection(nodes=rp.parse_nodes("joints"))).frames
    assert {f.arbitration_id for f in joints} == set().union(
        *(expected_sender_ids(j) for j in p.JOINT_NODE_IDS))
    # EMCY of joint 3 is joint 3's; its SDO request and its SENSORS are not
    j3 = {f.arbitration_id for f in rp.select_frames(frames, rp.Selection(nodes=frozenset({3}))).frames}
    assert 0x083 in j3 and 0x603 not in j3 and 0x283 not in j3


def _known(i: int) -> bool:
    try:
        p.classify(i)
        return True
    except p.UnknownFrameError:
        return False


def test_ids_and_time_window_and_channels_select_as_asked():
    frames = []
    for n in range(100):   # 1 ms apart, alternating STATUS 1..7 and COMMAND
        ident = p.COMMAND_ID if n % 2 else p.STATUS_BASE + 1 + (n // 2) % 7
        frames.append(CapturedFrame(T0 + n * 1_000_000, "vcan0" if n % 3 else "vcan1", ident, b"x"))
    sel = rp.Selection(ids=rp.parse_ids("0x200, 0x181-0x183"), start_s=0.010, end_s=0.050,
                       channels=frozenset({"vcan0"}))
    got = rp.select_frames(frames, sel)
    want = [f for n, f in enumerate(frames)
            if 10 <= n < 50 and n % 3 and (f.arbitration_id == 0x200 or 0x181 <= f.arbitration_id <= 0x183)]
    assert got.frames == want
    assert sum(got.skipped.values()) + len(want) == 100 == got.total
    assert got.skipped[rp.SKIP_TIME] == 60
    assert rp.parse_ids("128,0x7FF") == ((128, 128), (0x7FF, 0x7FF))


def test_error_frames_are_skipped_and_counted_remote_frames_are_sent():
    frames = [CapturedFrame(T0, "robot_bus", 0x701, b"", is_remote=True),
              CapturedFrame(T0 + 1000, "robot_bus", 0x0A0, b"\x01\x02", is_error=True),
              CapturedFrame(T0 + 2000, "robot_bus", 0x12345, b"\x05", is_extended=True),
              CapturedFrame(T0 + 3000, "robot_bus", 0x080, bytes(12), True, False, True, True)]
    sel = rp.select_frames(frames, rp.Selection())
    assert sel.skipped == {rp.SKIP_ERROR: 1}
    cfg = virtual_config("flags")
    _, report, received = replay_and_listen(sel.frames, cfg)
    got = received[cfg.robot]
    assert [key(m) for m in got] == [key(f) for f in sel.frames]
    assert got[0].is_remote_frame and got[1].is_extended_id and got[2].error_state_indicator
    assert report.sent == {"robot_bus": 3}


# --- where ---------------------------------------------------------------------------------

def test_remap_sends_a_channel_to_another_bus(recorded):
    cap = Capture(recorded)
    frames = list(cap.frames())
    cfg = virtual_config("remap")
    roles = rp.capture_channel_roles(cap.metadata)
    plan, report, received = replay_and_listen(frames, cfg, remap={"plant_bus": "robot_bus"},
                                               roles=roles)
    assert set(received) == {cfg.robot}
    assert [key(m) for m in received[cfg.robot]] == [key(f) for f in frames]   # one bus, time order
    assert report.sent == {"robot_bus": sum(f.channel == "robot_bus" for f in frames),
                           "plant_bus": sum(f.channel == "plant_bus" for f in frames)}


def test_remap_targets_resolve_like_canplayer_with_roles_from_the_capture():
    cfg = bus_config("udp_multicast", robot_port=47000)
    roles = {"vcan0": "robot", "vcan1": "plant"}       # a capture recorded on SocketCAN
    t = rp.resolve_targets(["vcan0", "vcan1", "can7"], rp.parse_remap(["can0=vcan1"]), roles, cfg)
    assert t["vcan0"].endpoint == cfg.robot                       # listed: its role's bus here
    assert t["vcan1"].endpoint == BusEndpoint("socketcan", "can0")    # a device name
    assert t["can7"].endpoint == BusEndpoint("socketcan", "can7")     # no metadata: a device
    t = rp.resolve_targets(["can7"], rp.parse_remap(["plant_bus=can7"]), {}, cfg)
    assert t["can7"].endpoint == cfg.plant
    t = rp.resolve_targets(["robot_bus"], rp.parse_remap(["vcan1=robot_bus"]), roles, cfg)
    assert t["robot_bus"].endpoint == cfg.plant                   # vcan1 is the capture's plant bus
    with pytest.raises(CaptureError, match=r"vcan9 is not a channel .* vcan0, vcan1"):
        rp.resolve_targets(["vcan0", "vcan1"], {"vcan9": "can0"}, roles, cfg)


@pytest.mark.parametrize("bad", ["vcan0", "=can0", "vcan0=", "a=b=c"])
def test_bad_remap_syntax_is_named(bad):
    with pytest.raises(CaptureError, match=r"remap .*BUS_CHANNEL=CAPTURE_CHANNEL"):
        rp.parse_remap([bad])
    with pytest.raises(CaptureError, match="remapped twice"):
        rp.parse_remap(["b=a", "c=a"])


# --- when ----------------------------------------------------------------------------------

def test_speed_divides_the_schedule_and_one_x_keeps_the_capture_spacing(recorded):
    times = [f.time_ns for f in Capture(recorded).frames()]
    one = rp.schedule_ns(times, 1.0)
    assert one == [t - times[0] for t in times]
    two = rp.schedule_ns(times, 2.0)
    assert two == [round((t - times[0]) / 2) for t in times]
    assert two[-1] * 2 == pytest.approx(one[-1], abs=1)
    half = rp.schedule_ns(times, 0.5)
    assert half == [(t - times[0]) * 2 for t in times]


def test_skip_gaps_shortens_only_the_long_gap_in_a_capture(tmp_path):
    frames = synthetic(100, gap_at=40, gap_ns=5_000_000_000)   # a 5 s pause after frame 39
    path = write_capture(tmp_path / "gap.mcap", frames)
    times = [f.time_ns for f in Capture(path).frames()]
    plain = rp.schedule_ns(times)
    assert plain[40] - plain[39] == 5_001_000_000
    skipped = rp.schedule_ns(times, skip_gaps_s=0.010)
    gaps = [b - a for a, b in zip(skipped, skipped[1:])]
    assert gaps[39] == 10_000_000 and all(g == 1_000_000 for i, g in enumerate(gaps) if i != 39)
    fast = rp.schedule_ns(times, 4.0, skip_gaps_s=0.010)   # the cap is capture time
    assert fast[40] - fast[39] == 2_500_000


def test_loop_repeats_the_selection_back_to_back(tmp_path):
    frames = synthetic(15, spacing_ns=200_000)
    cfg = virtual_config("loop")
    plan, report, received = replay_and_listen(frames, cfg, speed=1.0, loops=3)
    assert [key(m) for m in received[cfg.robot]] == [key(f) for f in frames] * 3
    assert report.loops_done == 3 and report.attempts == 45 and report.sent == {"robot_bus": 45}
    assert plan.period_ns == 14 * 200_000
    csv = tmp_path / "timing.csv"
    rp.write_timing_csv(csv, plan, report)
    rows = [line.split(",") for line in csv.read_text().splitlines()[1:]]
    due = [int(r[4]) for r in rows]
    assert due == [k * plan.period_ns + o for k in range(3) for o in plan.offsets_ns]
    assert all(int(r[5]) >= 0 for r in rows)        # never sent before its due instant


def test_a_stop_ends_an_endless_loop_with_a_complete_report():
    frames = synthetic(10, spacing_ns=1_000_000)
    cfg = virtual_config("stop")
    stop = rp._Stop()

    def progress(sent, total, loop):   # as Ctrl-C would, from outside the send loop
        assert total is None
        if sent >= 25:
            stop.reason = "test stop"
    plan, report, received = replay_and_listen(frames, cfg, speed=1.0, loops=0, stop=stop,
                                               on_progress=progress, progress_interval_s=0.002)
    assert report.interrupted and report.stopped_by == "test stop"
    n = len(received[cfg.robot])
    assert n == report.total_sent == report.attempts >= 25 and report.loops_done >= 2
    assert [key(m) for m in received[cfg.robot]] == [key(frames[i % 10]) for i in range(n)]


def test_frames_that_cannot_be_sent_are_counted_with_the_error():
    frames = synthetic(5)
    cfg = bus_config("udp_multicast", robot_port=unique_port())
    targets = rp.resolve_targets(["robot_bus"], {}, {}, cfg)
    plan = rp.Plan.build(rp.select_frames(frames, rp.Selection()), targets, speed=FAST)
    classic = open_bus(cfg.robot, fd=False)          # python-can refuses FD frames on it
    try:
        report = rp.play(plan, {"robot_bus": classic})
    finally:
        classic.shutdown()
    assert report.failed == {"robot_bus": 5} and report.sent == {"robot_bus": 0}
    assert "CAN FD disabled" in report.errors["robot_bus"]
    assert "080##" in report.errors["robot_bus"]      # names the frame


def test_timing_stats_percentiles():
    stats = rp.TimingStats.of(list(range(1, 101)))
    assert (stats.count, stats.p50_ns, stats.p99_ns, stats.max_ns) == (100, 50.5, 99.01, 100)


# --- bad input ----------------------------------------------------------------------------

@pytest.mark.parametrize("call, message", [
    (lambda: rp.schedule_ns([1, 2], 0), r"speed 0: must be a number > 0"),
    (lambda: rp.schedule_ns([1, 2], -2.0), r"speed -2.0"),
    (lambda: rp.schedule_ns([1, 2], float("nan")), r"speed nan"),
    (lambda: rp.schedule_ns([1, 2], 1.0, -1.0), r"skip_gaps_s -1.0: must be a time >= 0"),
    (lambda: rp.Selection(start_s=2.0, end_s=1.0).check(), r"start_s 2.0 is not before end_s 1.0"),
    (lambda: rp.parse_ids("0x80,zz"), r"'zz' is not an identifier or a range"),
    (lambda: rp.parse_ids("0x187-0x181"), r"'0x187-0x181' is not a range"),
    (lambda: rp.parse_nodes("joint-9"), r"'joint-9' is not a node; nodes: robot-controller"),
])
def test_bad_input_names_the_problem(call, message):
    with pytest.raises(CaptureError, match=message):
        call()


@pytest.mark.parametrize("argv, message", [
    (["--speed", "0"], "--speed 0.0: must be a number > 0"),
    (["--loop", "-1"], "--loop -1: must be >= 0"),
    (["--start-s", "3", "--end-s", "1"], "--start-s 3.0 is not before --end-s 1.0"),
    (["--start-s", "30"], r"--start-s 30.0 is after the capture's last frame"),
    (["--ids", "0x7F0"], r"no frame is left after the filters .* ID not selected"),
    (["--remap", "vcan0"], "write BUS_CHANNEL=CAPTURE_CHANNEL"),
    (["--channels", "vcan3"], r"vcan3 not in .*\(its channels: plant_bus, robot_bus\)"),
    (["--rt-priority", "120"], r"--rt-priority 120: SCHED_FIFO priorities are 1-99"),
])
def test_cli_bad_input_exits_2_naming_the_problem(recorded, capsys, argv, message):
    from robot_emu.cli import main
    rc = main(["replay", str(recorded), "--interface", "virtual", "--quiet", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error: ") and __import__("re").search(message, err), err


def test_cli_names_the_remap_when_a_channel_is_no_bus_here(tmp_path, capsys):
    from robot_emu.cli import main
    path = write_capture(tmp_path / "dump.mcap", synthetic(5, channel="replaytest9"))
    rc = main(["replay", str(path), "--interface", "udp_multicast", "--port", str(unique_port()),
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot open socketcan replaytest9" in err
    assert "--remap robot_bus=replaytest9" in err


def test_an_endless_loop_of_one_instant_is_refused():
    frames = synthetic(1)
    targets = rp.resolve_targets(["robot_bus"], {}, {}, virtual_config("one"))
    with pytest.raises(CaptureError, match="give loop_gap_s"):
        rp.Plan.build(rp.select_frames(frames, rp.Selection()), targets, loops=0)
    assert rp.Plan.build(rp.select_frames(frames, rp.Selection()), targets, loops=0,
                         loop_gap_s=0.001).period_ns == 1_000_000


def test_cli_dry_run_shows_the_plan_and_sends_nothing(recorded, capsys):
    from robot_emu.cli import main
    assert main(["replay", str(recorded), "--interface", "virtual", "--dry-run",
                 "--nodes", "plant"]) == 0
    err = capsys.readouterr().err
    n_plant = sum(1 for f in Capture(recorded).frames() if f.arbitration_id in expected_sender_ids(p.PLANT_NODE_ID))
    assert f"{n_plant} of " in err and "plant_bus -> virtual plant [the plant bus]" in err


# --- end to end ------------------------------------------------------------------------------

def test_cli_replays_onto_udp_multicast_end_to_end(recorded, tmp_path):
    cap = Capture(recorded)
    want = [f for f in cap.frames() if f.arbitration_id in expected_sender_ids(p.CONTROLLER_NODE_ID)]
    assert {f.channel for f in want} == {"robot_bus"} and len(want) > 200
    port = unique_port()
    cfg = bus_config("udp_multicast", robot_port=port)
    listener = open_bus(cfg.robot, fd=True)
    csv = tmp_path / "t.csv"
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "robot_emu", "replay", str(recorded), "--interface",
             "udp_multicast", "--port", str(port), "--nodes", "robot-controller", "--speed", "5",
             "--timing-csv", str(csv)],
            cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        got = drain(listener, len(want))
    finally:
        listener.shutdown()
    assert [key(m) for m in got] == [key(f) for f in want]
    assert "robot_bus" in proc.stdout and f"{len(want)}" in proc.stdout
    assert "timing error (before bus.send - due): p50" in proc.stdout
    assert "SCHED_FIFO" in proc.stdout       # tried by default; granted or refused, it is said
    assert len(csv.read_text().splitlines()) == len(want) + 1


def test_ctrl_c_stops_an_endless_cli_replay_with_the_report(recorded):
    import re
    import signal
    port = unique_port()
    cfg = bus_config("udp_multicast", robot_port=port)
    listener = open_bus(cfg.robot, fd=True)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "robot_emu", "replay", str(recorded), "--interface",
             "udp_multicast", "--port", str(port), "--channels", "robot_bus", "--loop", "0",
             "--speed", "5", "--quiet", "--rt-priority", "0"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            got = [listener.recv(60)]
            assert got[0] is not None, "the replay sent nothing"
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        got += drain(listener, 0, 0.5)
    finally:
        listener.shutdown()
    assert proc.returncode == 130, err
    assert "stopped by SIGINT" in out and "interrupted (SIGINT)" in err
    sent = int(re.search(r"^all\s+(\d+)\s+0$", out, re.M).group(1))
    assert sent == len(got) > 0
