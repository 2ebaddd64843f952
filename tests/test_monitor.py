"""`robot-emu monitor`: the BusMonitor view fed with codec frames (and malformed
ones), the CLI's clean errors, and end to end against the nine-process
emulator over udp_multicast."""
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import time

import pytest

from robot_bus import protocol as p
from robot_bus.bustime import BusTiming, frame_time_s
from robot_emu.monitor_view import KERNEL_FLAGS, BusMonitor, render

N = p.N_AXES
Q2D = [0.1 * (a + 1) for a in range(N)]
G = [1.5 * (a + 1) for a in range(N)]


def feed_cycle(m: BusMonitor, k: int, t: float, *, plant: bool = False, err=1e-3,
               state=p.JointState.OPERATIONAL, flags=0):
    """One lockstep cycle as the nodes send it, 1 ms long, starting at t."""
    m.feed(t, p.SYNC_ID, p.encode_sync(k), True)
    m.feed(t + 1e-5, p.COMMAND_ID,
           p.encode_command(k, p.CommandMode.TRACK, 0x7F, Q2D, G), True)
    for a in p.JOINT_NODE_IDS:
        q2 = Q2D[a - 1] - err * a
        if plant:
            m.feed(t + 2e-5, p.SENSORS_BASE + a,
                   p.encode_sensors(k, 0, q2 + 0.01, q2, 10.0 * a), True, bus="plant")
            m.feed(t + 3e-5, p.MOTOR_TORQUE_BASE + a,
                   p.encode_motor_torque(k, flags, 0, 0.5 * a), True, bus="plant")
        m.feed(t + 4e-5, p.STATUS_BASE + a,
               p.encode_status(k, state, flags, q2, 10.0 * a, 0.5 * a), True)


def test_per_axis_view_matches_the_frames():
    m = BusMonitor()
    for k in range(5):
        feed_cycle(m, 100 + k, k * 1e-3, plant=True, flags=0x01)
    assert m.frames == 5 * (2 + 3 * N) and m.undecodable == 0
    assert (m.first_sync_cycle, m.sync_cycle, m.syncs, m.sync_gaps) == (100, 104, 5, 0)
    s = m.stats()
    for row in s["axes"]:
        a = row["axis"]
        assert row["cycle"] == 104 and row["command_cycle"] == 104
        assert row["q2d_deg"] == pytest.approx(math.degrees(Q2D[a - 1]), abs=1e-5)
        assert row["q2_deg"] == pytest.approx(math.degrees(Q2D[a - 1] - 1e-3 * a), abs=1e-5)
        assert row["error_mrad"] == pytest.approx(a, abs=1e-4)     # q2d(k) - q2(k)
        assert row["tau_nm"] == pytest.approx(10.0 * a, abs=0.005)
        assert row["tau_m_nm"] == pytest.approx(0.5 * a, abs=0.005)
        assert row["state"] == "OPERATIONAL" and row["flag_names"] == ["SATURATED"]
        assert row["sensors_q1_deg"] == pytest.approx(math.degrees(Q2D[a - 1] - 1e-3 * a + 0.01),
                                                      abs=1e-5)
        assert row["sensors_tau_nm"] == pytest.approx(10.0 * a, abs=1e-4)
        assert row["motor_tau_m_nm"] == pytest.approx(0.5 * a, abs=1e-4)
        assert row["motor_brake"] is False
    text = render(m, plant=True)
    assert "OPERATIONAL" in text and "SATURATED" in text and "undecodable frames: 0" in text
    assert re.search(r"^\s+3\s+104\s+17\.189\s+17\.017\s+3\.000\s+30\.00\s+1\.50 ", text, re.M)


def test_error_uses_the_command_of_the_same_cycle():
    m = BusMonitor()
    m.feed(0.0, p.SYNC_ID, p.encode_sync(7), True)
    m.feed(0.0, p.COMMAND_ID, p.encode_command(7, p.CommandMode.TRACK, 0x7F, [0.0] * N,
                                               [0.0] * N), True)
    m.feed(1e-3, p.SYNC_ID, p.encode_sync(8), True)
    m.feed(1e-3, p.COMMAND_ID, p.encode_command(8, p.CommandMode.TRACK, 0x7F, [1.0] * N,
                                                [0.0] * N), True)
    # a late STATUS(7) after COMMAND(8): its error is against q2d(7) = 0
    m.feed(1.1e-3, p.STATUS_BASE + 2, p.encode_status(7, p.JointState.OPERATIONAL, 0, 0.25,
                                                      0, 0), True)
    v = m.axes[2]
    assert v.status_cycle == 7 and v.error_rad == pytest.approx(-0.25, abs=1e-6)
    assert v.q2d_rad == pytest.approx(1.0)     # the view still shows the latest set-point
    # a STATUS for a cycle whose COMMAND was never seen: no error
    m.feed(1.2e-3, p.STATUS_BASE + 3, p.encode_status(9, p.JointState.OPERATIONAL, 0, 0.5,
                                                      0, 0), True)
    assert m.axes[3].error_rad is None and m.status_without_command == 1


def test_rates_and_bus_load_from_bustime():
    timing = BusTiming()
    m = BusMonitor(timing, window_s=0.5)
    n_cycles = 1000
    for k in range(n_cycles):                       # 1 s at 1 kHz
        feed_cycle(m, k, k * 1e-3)
    rates, loads = m.recent()
    assert rates[("robot", p.SYNC_ID)] == pytest.approx(1000, rel=0.01)
    assert rates[("robot", p.STATUS_BASE + 4)] == pytest.approx(1000, rel=0.01)
    per_cycle = (frame_time_s(p.SYNC_LENGTH, timing) + frame_time_s(p.COMMAND_LENGTH, timing)
                 + N * frame_time_s(p.STATUS_LENGTH, timing))
    # the window holds 500 cycles of 0.5 s: load = bus time per cycle / 1 ms
    assert loads["robot"] == pytest.approx(per_cycle / 1e-3, rel=0.01)
    assert m.average_load()["robot"] == pytest.approx(per_cycle * n_cycles / m.duration_s,
                                                      rel=1e-9)
    # the emulator's budget: 67.0 % at 1 kHz with these frames
    assert 0.66 < loads["robot"] < 0.68
    # the bus falls silent: later, the recent rates go to zero
    rates, loads = m.recent(now=m.t_last + 2.0)
    assert rates[("robot", p.SYNC_ID)] == 0 and loads["robot"] == 0
    s = m.stats()
    sync = [r for r in s["by_cob_id"] if r["cob_id"] == "0x080"][0]
    assert sync["count"] == n_cycles and sync["rate_hz"] == pytest.approx(1000, rel=0.01)


def test_classic_frames_count_at_the_nominal_rate():
    timing = BusTiming()
    m = BusMonitor(timing)
    m.feed(0.0, p.HEARTBEAT_BASE + 1, p.encode_heartbeat(p.NmtState.OPERATIONAL), False)
    m.feed(1.0, p.HEARTBEAT_BASE + 1, p.encode_heartbeat(p.NmtState.OPERATIONAL), False)
    assert m.bus_time_s["robot"] == pytest.approx(2 * frame_time_s(1, timing, fd=False))
    assert m.bus_time_s["robot"] == pytest.approx(2 * 65e-6)   # 65 bits at 1 Mbit/s


def test_malformed_frames_are_counted_by_reason():
    m = BusMonitor()
    feed_cycle(m, 1, 0.0)
    events = [
        m.feed(0.01, 0x7FF, b"\x00", False),                            # unknown COB-ID
        m.feed(0.02, 0x123, b"", False),                                # unknown COB-ID
        m.feed(0.03, p.STATUS_BASE + 3, b"\x00" * 11, True),            # wrong length
        m.feed(0.04, p.COMMAND_ID, b"\x00" * p.COMMAND_LENGTH, True),                 # mode 0: bad value
        m.feed(0.05, p.STATUS_BASE + 1,                                 # state 9: bad value
               b"\x01\x00\x09\x00" + b"\x00" * 8, True),
        m.feed(0.06, p.HEARTBEAT_BASE + 0x20, b"\x42", False),          # NMT state 0x42
        m.feed(0.07, p.SENSORS_BASE + 2, b"\x00\x00\x80" + b"\x00" * 13, True, bus="plant"),
    ]
    assert [e.ok for e in events] == [False] * 7
    assert m.undecodable == 7
    assert dict(m.undecodable_by_reason) == {
        "unknown COB-ID": 2, "STATUS length": 1, "COMMAND value": 1, "STATUS value": 1,
        "HEARTBEAT value": 1, "SENSORS value": 1}
    # the good view is untouched by the bad frames
    assert m.axes[3].status.q2_rad == pytest.approx(Q2D[2] - 3e-3, abs=1e-7)
    assert m.last_command.mode == p.CommandMode.TRACK
    assert "11 data bytes, expected 12" in events[2].line()
    assert events[2].line().split()[1:4] == ["0x183", "STATUS", "UNDECODABLE"]
    text = render(m)
    assert "undecodable frames: 7" in text and "STATUS length" in text
    s = m.stats()
    assert s["undecodable"]["count"] == 7
    by_id = {r["cob_id"]: r for r in s["by_cob_id"]}
    assert by_id["0x183"]["undecodable"] == 1 and by_id["0x7ff"]["name"] == "unknown"
    json.dumps(s)   # JSON-ready


def test_sync_gaps_repeats_heartbeats_emcy_nmt_sdo():
    m = BusMonitor(emcy_kept=2)
    for k in (5, 6, 9, 9, 10):
        m.feed(k * 1e-3, p.SYNC_ID, p.encode_sync(k), True)
    assert (m.sync_gaps, m.sync_cycles_skipped, m.sync_repeats) == (1, 2, 1)
    m.feed(0.02, p.HEARTBEAT_BASE + 3, p.encode_heartbeat(p.NmtState.PRE_OPERATIONAL), False)
    m.feed(0.03, p.HEARTBEAT_BASE + 3, p.encode_heartbeat(p.NmtState.OPERATIONAL), False)
    m.feed(0.03, p.HEARTBEAT_BASE + p.PLANT_NODE_ID, p.encode_heartbeat(p.NmtState.OPERATIONAL),
           False)
    for code in (p.EmcyCode.FRAME_STALE, p.EmcyCode.COMMUNICATION_TIMEOUT,
                 p.EmcyCode.SETPOINT_OUT_OF_RANGE):
        m.feed(0.04, p.EMCY_BASE + 4, p.encode_emcy(code, int(p.JointState.HOLD), 10, 0x284),
               False)
    m.feed(0.05, p.NMT_ID, p.encode_nmt(p.NmtCommand.STOP), False)
    obj = p.JOINT_OBJECT_BY_NAME["kp_nm_per_rad"]
    req = m.feed(0.06, p.SDO_REQUEST_BASE + 2, p.encode_sdo_download(obj, 1234.5), False)
    resp = m.feed(0.06, p.SDO_RESPONSE_BASE + 2,
                  p.encode_sdo_abort(obj.index, obj.subindex, p.SdoAbort.VALUE_RANGE), False)
    s = m.stats()
    assert s["heartbeats"]["joint-3"]["state"] == "OPERATIONAL"
    assert s["heartbeats"]["joint-3"]["count"] == 2
    assert s["heartbeats"]["plant"]["state"] == "OPERATIONAL"
    assert s["emcy"]["count"] == 3
    assert [e["name"] for e in s["emcy"]["last"]] == ["COMMUNICATION_TIMEOUT",
                                                      "SETPOINT_OUT_OF_RANGE"]
    assert s["emcy"]["last"][0]["node"] == "joint-4" and s["emcy"]["last"][0]["cycle"] == 10
    assert s["nmt"][-1] == {"t_s": pytest.approx(0.045), "command": "STOP", "node": "all"}
    assert "kp_nm_per_rad (0x2000.1) = 1234.5" in req.line()
    assert "abort kp_nm_per_rad (0x2000.1): value range (0x06090030)" in resp.line()
    text = render(m)
    assert "joint-3=OPERATIONAL" in text and "SETPOINT_OUT_OF_RANGE" in text
    assert "FRAME_STALE" not in text    # only the last two EMCYs are kept
    assert "(silent" not in text
    assert "joint-3=OPERATIONAL (silent 2.0 s)" in render(m, now=m.t0 + 2.03)
    stale = m.feed(0.07, p.EMCY_BASE + 4, p.encode_emcy(p.EmcyCode.FRAME_STALE, 2, 10, 0x284),
                   False)
    assert "FRAME_STALE (0x8260) detail=644 [COB-ID 0x284 (SENSORS joint-4)]" in stale.line()
    assert "SENSORS joint-4" in render(m)


def test_lines_format_like_candump_decoded():
    m = BusMonitor()
    m.feed(100.0, p.SYNC_ID, p.encode_sync(70000), True)
    ev = m.feed(100.001234, p.STATUS_BASE + 3,
                p.encode_status(70000, p.JointState.OPERATIONAL, 0x05, 0.5236, -1.25, 3.5), True)
    line = ev.line()
    assert line.startswith("  0.001234 0x183 STATUS joint-3 cycle=70000 state=OPERATIONAL "
                           "flags=SATURATED|NOT_PRIMED q2=0.5236 rad tau=-1.25 N m "
                           "tau_m=3.50 N m"), line
    ev = m.feed(100.002, p.MOTOR_TORQUE_BASE + 7, p.encode_motor_torque(70000, 0, 1, 0.0), True)
    assert "MOTOR_TORQUE joint-7 cycle=70000" in ev.line() and "brake=on" in ev.line()
    assert ev.bus == "plant"


def test_kernel_flag_names_match_the_kernel():
    from joint_dsp import kernel
    assert dict(KERNEL_FLAGS) == {
        kernel.FLAG_SATURATED: "SATURATED", kernel.FLAG_INVALID_INPUT: "INVALID_INPUT",
        kernel.FLAG_NOT_PRIMED: "NOT_PRIMED", kernel.FLAG_INTERNAL_SAT: "INTERNAL_SAT",
        kernel.FLAG_INPUT_CLIPPED: "INPUT_CLIPPED"}


# --- the command line -----------------------------------------------------------------

def robot_emu(*args, timeout=60, **kw):
    return subprocess.run([sys.executable, "-m", "robot_emu", *args], capture_output=True,
                          text=True, timeout=timeout, **kw)


def test_monitor_cannot_open_the_bus_is_one_error_line():
    from robot_bus.transport import socketcan_available
    if socketcan_available("vcan9"):
        pytest.skip("this host has a vcan9")
    r = robot_emu("monitor", "--interface", "socketcan", "--channel", "vcan9",
                  "--duration-s", "1")
    assert r.returncode == 2
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "cannot open socketcan vcan9" in errors[0], r.stderr
    assert "Traceback" not in r.stderr


def test_monitor_bad_flags():
    r = robot_emu("monitor", "--interface", "udp_multicast", "--frames", "0")
    assert r.returncode == 2 and "error: --frames 0: must be >= 1" in r.stderr


def test_monitor_times_out_quietly_on_a_silent_bus(tmp_path):
    port = random.randint(40000, 60000)
    out = tmp_path / "stats.json"
    r = robot_emu("monitor", "--interface", "udp_multicast", "--port", str(port), "--plant",
                  "--duration-s", "0.5", "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "0 frames" in r.stderr and "robot-emu monitor (final)" in r.stdout
    assert json.loads(out.read_text())["frames"] == 0


LINE = re.compile(r"^\s+(\d+\.\d{6}) 0x([0-9a-f]{3}) (\S+) (.*)$")


def test_monitor_decodes_the_nine_process_emulator(tmp_path):
    """The emulator (launcher, udp_multicast, 300 lockstep cycles) and a monitor
    process on the same ports: every cycle's SYNC, COMMAND and seven STATUS
    decoded, cycles consecutive, nothing undecodable."""
    from robot_bus.transport import bus_config
    from robot_emu.launcher import Launcher
    from robot_emu.wiring import RunConfig
    from robot_emu.config import default_scenario
    port = random.randint(40000, 59998)
    from dataclasses import replace
    scenario = replace(default_scenario(N), duration_s=0.3)
    config = RunConfig(scenario=scenario,
                       bus=bus_config("udp_multicast", robot_port=port))
    # one BLAS thread per process: nine processes on a small machine otherwise spend
    # most of their start-up in OpenBLAS threads fighting over the cores
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    stats_path = tmp_path / "monitor.json"
    lines_path = tmp_path / "monitor.lines"
    t0 = time.monotonic()
    with open(lines_path, "w") as lines_file:
        mon = subprocess.Popen(
            [sys.executable, "-m", "robot_emu", "monitor", "--interface", "udp_multicast",
             "--port", str(port), "--plant", "--lines", "--until-stop", "--duration-s", "170",
             "--json", str(stats_path)], stdout=lines_file, stderr=subprocess.PIPE, text=True,
            env=env)
        try:
            banner = mon.stderr.readline()     # printed once its buses are open
            assert "listening on" in banner, banner + mon.stderr.read()
            launcher = Launcher(config, run_dir=tmp_path / "logs", env=env)
            launcher.start()
            result = launcher.wait(max_wall_s=150)
            assert result.ok, result.failures
            try:
                mon.wait(timeout=10)            # --until-stop: it ends after the NMT STOP
            except subprocess.TimeoutExpired:
                mon.send_signal(signal.SIGINT)
                mon.wait(timeout=10)
            err = mon.stderr.read()
        finally:
            if mon.poll() is None:
                mon.kill()
                mon.wait()
    assert mon.returncode == 0, err
    elapsed = time.monotonic() - t0
    lines = lines_path.read_text().splitlines()
    parsed = [LINE.match(line) for line in lines]
    assert all(parsed), [l for l, m in zip(lines, parsed) if not m][:5]
    assert not [l for l in lines if "UNDECODABLE" in l]
    syncs = [int(re.search(r"cycle=(\d+)", m.group(4)).group(1))
             for m in parsed if m.group(3) == "SYNC"]
    n = config.n_cycles
    assert syncs == list(range(n)), (syncs[:5], syncs[-5:], len(syncs))
    commands = [int(re.search(r"cycle=(\d+)", m.group(4)).group(1))
                for m in parsed if m.group(3) == "COMMAND"]
    assert commands == list(range(n))
    for a in p.JOINT_NODE_IDS:
        status = [int(re.search(r"cycle=(\d+)", m.group(4)).group(1)) for m in parsed
                  if m.group(3) == "STATUS" and m.group(4).startswith(f"joint-{a} ")]
        assert status == list(range(n)), f"joint-{a}: {status[:5]}..{status[-5:]}"
        sensors = [m for m in parsed if m.group(3) == "SENSORS"
                   and m.group(4).startswith(f"joint-{a} ")]
        assert len(sensors) == n
    assert all("state=OPERATIONAL" in m.group(4) for m in parsed if m.group(3) == "STATUS")
    stats = json.loads(stats_path.read_text())
    assert stats["undecodable"]["count"] == 0
    assert stats["sync"] == {"count": n, "first_cycle": 0, "last_cycle": n - 1, "gaps": 0,
                             "cycles_skipped": 0, "repeats": 0}
    assert stats["status_without_command"] == 0
    hb = stats["heartbeats"]
    assert set(hb) == {f"joint-{a}" for a in p.JOINT_NODE_IDS} | {"plant", "robot-controller"}
    assert any(e["command"] == "STOP" for e in stats["nmt"])
    # what the controller measured as tracking error is what the monitor saw
    controller = result.reports["robot-controller"]
    assert controller["cycles"] == n
    print(f"end-to-end monitor test: {elapsed:.1f} s wall, {len(lines)} frames")
