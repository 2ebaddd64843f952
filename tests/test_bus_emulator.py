"""The distributed emulator on hosts without SocketCAN: virtual (one process)
and udp_multicast (nine processes, hop_limit=0), lockstep determinism against
the single-process loop, fault handling, bad frames, and the launcher CLI.

The same scenarios on real SocketCAN run in tests/test_socketcan_guest.py.
"""
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import (assert_traces_identical, processes_mentioning, random_udp_port, short_run,
                      with_scenario)

from joint_dsp.gains import JointGains
from robot_emu.config import GainChange
from robot_bus import protocol as p
from robot_bus.node import Node
from robot_bus.transport import bus_config
from robot_emu.launcher import Launcher
from robot_emu.wiring import (NODE_NAMES, Built, RunConfig, build_node, load_node_traces,
                              merge_traces, open_node_buses, run_in_process, trace_from_nodes)

def short_config(duration_s=0.4, bus=None, **kw) -> RunConfig:
    return short_run(duration_s, 0.05, 0.3, bus=bus or bus_config("virtual"), **kw)


def udp_config(duration_s=0.4, **kw) -> RunConfig:
    port = random_udp_port()
    kw.setdefault("timeout_s", 2.0)     # lockstep on a shared, loaded host: be patient
    return short_config(duration_s, bus_config("udp_multicast", robot_port=port), **kw)


def reference_trace(cfg: RunConfig):
    return Built(cfg).reference_loop().run(cfg.scenario.duration_s)




@pytest.mark.parametrize("variant,via_python_can", [("fixed", False), ("float", False),
                                                    ("fixed", True)])
def test_lockstep_in_one_process_is_bit_identical_to_the_single_process_loop(variant,
                                                                           via_python_can):
    """Nine nodes in one process, frames handed from node to node or carried by python-can's
    virtual bus: the single-process loop's trace, bit for bit."""
    cfg = with_scenario(short_config(), variant=variant)
    reports, nodes = run_in_process(cfg, via_python_can=via_python_can)
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    trace = trace_from_nodes(nodes, cfg.period_s)
    assert trace.n_cycles == cfg.n_cycles
    assert_traces_identical(trace, reference_trace(cfg))
    # and the move was really tracked (not a trivially equal standstill)
    moved = np.abs(trace["q2_rad"][-1] - trace["q2_rad"][0])
    assert np.all(moved > 0.1)


def test_fixed_point_lockstep_twice_gives_bit_identical_traces():
    cfg = short_config(0.2)
    a = trace_from_nodes(run_in_process(cfg)[1], cfg.period_s)
    b = trace_from_nodes(run_in_process(cfg)[1], cfg.period_s)
    assert_traces_identical(a, b)


def test_nine_processes_over_udp_multicast_match_the_single_process_loop(tmp_path):
    cfg = udp_config(0.4)
    cfg = replace(cfg, trace_dir=str(tmp_path / "nodes"))
    launcher = Launcher(cfg, run_dir=tmp_path / "logs")
    launcher.start()
    result = launcher.wait(max_wall_s=240)
    assert result.ok, result.failures
    assert set(result.reports) == set(NODE_NAMES)
    for name, r in result.reports.items():
        assert r["cycles"] == cfg.n_cycles, (name, r)
        assert r["rejected_frames"] == 0 and r["missed_cycles"] == 0, (name, r)
    trace = merge_traces(*load_node_traces(cfg.trace_dir), cfg.period_s)
    assert_traces_identical(trace, reference_trace(cfg))
    assert all(pr.popen.poll() is not None for pr in launcher.procs.values())
    assert processes_mentioning(str(tmp_path)) == []


def test_a_joint_that_dies_is_named_the_others_hold_and_nothing_is_left_behind(tmp_path):
    cfg = udp_config(30.0, timeout_s=1.0)          # long: we kill a joint mid-run
    cfg = replace(cfg, trace_dir=str(tmp_path / "nodes"))
    launcher = Launcher(cfg, run_dir=tmp_path / "logs")
    launcher.start()
    seen = {"cycle": 0}

    def on_line(name, msg):
        if msg.get("type") == "progress":
            seen["cycle"] = msg["cycle"]
            if msg["cycle"] > 100 and launcher.procs["joint-4"].popen.poll() is None:
                launcher.kill("joint-4")
    result = launcher.wait(on_line, max_wall_s=240)
    assert not result.ok
    text = "\n".join(result.failures)
    assert "joint-4" in text and "SIGKILL" in text, text
    rc = result.reports["robot-controller"]
    assert rc["exit_code"] == 3 and "joint-4" in rc["failure"], rc
    assert rc["cycles"] < cfg.n_cycles                     # it stopped the run
    plant = result.reports["plant"]
    assert plant["brakes"][3] == 1 and 4 in plant["dead_axes"], plant
    for a in (1, 2, 3, 5, 6, 7):                           # the others held, then stopped
        r = result.reports[f"joint-{a}"]
        assert r["exit_code"] == 0 and r["state"] == "STOPPED", r
    ctrl = np.load(Path(cfg.trace_dir) / "robot-controller.npz")
    states = ctrl["status_state"]
    assert (states[-5:, [0, 1, 2, 4, 5, 6]] == int(p.JointState.HOLD)).all()
    assert all(pr.popen.poll() is not None for pr in launcher.procs.values())
    assert processes_mentioning(str(tmp_path)) == []


def test_a_joint_that_hangs_is_named_and_the_others_hold_and_stop(tmp_path):
    """SIGSTOP: the process lives but answers nothing; lockstep notices after the timeout."""
    cfg = udp_config(30.0, timeout_s=1.0)
    cfg = replace(cfg, fault_dir=str(tmp_path / "faults"))
    launcher = Launcher(cfg, run_dir=tmp_path / "logs")
    launcher.start()
    stopped = {}

    def on_line(name, msg):
        if msg.get("type") == "progress" and msg["cycle"] > 100 and not stopped:
            launcher.kill("joint-5", signal.SIGSTOP)
            stopped["at"] = time.monotonic()
        if msg.get("type") == "fault":
            stopped["fault"] = time.monotonic()
    try:
        result = launcher.wait(on_line, max_wall_s=240)
    finally:
        for pr in launcher.procs.values():      # a stopped process ignores SIGTERM
            if pr.popen.poll() is None:
                pr.popen.send_signal(signal.SIGCONT)
    rc = result.reports["robot-controller"]
    assert rc["exit_code"] == 3, rc
    assert rc["failure"].startswith("joint-5 stopped answering"), rc["failure"]
    detected_s = stopped["fault"] - stopped["at"]
    assert cfg.timeout_s * 0.9 <= detected_s <= cfg.timeout_s + 10.0, detected_s
    for a in (1, 2, 3, 4, 6, 7):                           # the others held, then stopped
        assert result.reports[f"joint-{a}"]["state"] == "STOPPED", result.reports[f"joint-{a}"]
    assert result.reports["plant"]["brakes"][4] == 1
    assert Path(rc["fault_record"]).read_text().startswith("# robot-controller fault: joint-5")
    assert processes_mentioning(str(tmp_path)) == []


def test_gains_that_break_the_stability_conditions_are_refused_by_the_joint():
    cfg = short_config(0.1)
    built = Built(cfg)
    nodes = {n: build_node(n, built) for n in NODE_NAMES}
    bad = JointGains(kp_nm_per_rad=-50.0, kd_nms_per_rad=10.0, kt_nm_per_rad=0.0,
                     ks_nms_per_rad=0.0)       # kP < 0 breaks (27)
    ctrl = nodes["robot-controller"]
    ctrl.setups[2] = type(ctrl.setups[2])(bad, 100.0, ctrl.setups[2].position_limits_rad)
    from robot_bus.node import run_in_process as run_nodes
    buses = {n: open_node_buses(node, cfg.bus) for n, node in nodes.items()}
    run_nodes(list(nodes.values()), buses, timeout_s=60)
    assert ctrl.exit_code == 4
    assert "joint-3 refused commit_gains" in ctrl.failure and "(27)" in ctrl.failure, ctrl.failure
    assert nodes["joint-3"].gains is None          # nothing of the bad set became active
    assert nodes["plant"].counters.cycles == 0     # the robot never started


class Injector(Node):
    """Sends malformed and hostile frames onto the robot bus during a run."""

    name = "injector"
    node_id = 0x30

    def __init__(self, frames):
        super().__init__(heartbeat_period_s=0)
        self.frames = list(frames)
        self.at_ns = None

    def subscriptions(self):
        return {"robot": [p.SYNC_ID]}

    def start(self, now_ns):
        pass

    def on_frame(self, role, arbitration_id, data, now_ns):
        k = p.decode_sync(data)
        if k >= 50 and self.frames:           # a few per cycle, after start-up
            for cob, payload, fd in self.frames[:3]:
                self.send("robot", cob, payload, fd)
            del self.frames[:3]
        if k >= 150:
            self.done = True


def test_bad_frames_are_rejected_and_counted_and_the_robot_keeps_tracking():
    cfg = short_config(0.4)
    built = Built(cfg)
    nodes = {n: build_node(n, built, record=True) for n in NODE_NAMES}
    # far ahead of any cycle this run reaches: the joints' allowance for a plant that went
    # silent grows with wall-clock time, and a loaded host may stretch a cycle
    far = p.encode_command(1050, p.CommandMode.TRACK, 0x7F, [50.0] * 7, [0.0] * 7)
    bad_mode = bytearray(p.encode_command(61, p.CommandMode.TRACK, 0x7F, [0.0] * 7, [0.0] * 7))
    bad_mode[2] = 9
    frames = [(p.COMMAND_ID, b"\x01\x02\x03", True),            # wrong length
              (0x123, b"\xde\xad\xbe\xef", False),              # unknown ID
              (p.COMMAND_ID, far, True),                        # 1000 cycles ahead, beyond limits
              (p.COMMAND_ID, bytes(bad_mode), True),            # undefined mode
              (p.STATUS_BASE + 2, b"\x00" * 3, True),           # STATUS too short
              (p.SDO_REQUEST_BASE + 5, b"\x99" + b"\x00" * 7, False)]  # bad SDO specifier
    injector = Injector(frames)
    all_nodes = list(nodes.values()) + [injector]
    buses = {n.name: open_node_buses(n, cfg.bus) for n in all_nodes}
    from robot_bus.node import run_in_process as run_nodes
    run_nodes(all_nodes, buses, timeout_s=120)
    ctrl = nodes["robot-controller"]
    assert ctrl.exit_code == 0, ctrl.failure
    assert ctrl.counters.rejected_by_reason.get("unknown COB-ID") == 1
    assert ctrl.counters.rejected_by_reason.get("STATUS length") == 1
    for a in range(1, 8):
        j = nodes[f"joint-{a}"].counters.rejected_by_reason
        assert j.get("COMMAND length") == 1 and j.get("COMMAND value") == 1, j
        assert j.get("COMMAND from the future") == 1, j     # (a set-point out of range for
        # the live cycle is refused too, but then that cycle holds: tests/test_hostile_frames.py)
    # the SDO server answered the bad specifier with an abort instead of dying
    assert nodes["joint-5"].state == p.JointState.STOPPED
    # tracking went on as if nothing happened: same trace as without the injector
    reference = reference_trace(cfg)
    assert_traces_identical(trace_from_nodes(nodes, cfg.period_s), reference)


def robot_emu(*args, timeout=300, **kw):
    return subprocess.run([sys.executable, "-m", "robot_emu", *args], capture_output=True,
                          text=True, timeout=timeout, **kw)


def test_a_bit_rate_too_slow_for_the_cycle_is_refused_with_the_bus_time_it_needs():
    r = robot_emu("launch", "--data-bitrate", "1000000", "--interface", "virtual")
    assert r.returncode == 2
    assert r.stderr.startswith("error: ") and "µs" in r.stderr and "%" in r.stderr, r.stderr


def test_launch_cli_runs_and_reports_then_ctrl_c_stops_everything(tmp_path):
    port = random_udp_port()
    out = tmp_path / "run"
    r = robot_emu("launch", "--interface", "udp_multicast", "--port", str(port),
                  "--duration-s", "0.3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "udp_multicast" in r.stderr and "hop_limit=0" in r.stderr
    assert "robot bus load" in r.stdout and "joint-7" in r.stdout
    assert (out / "trace.npz").exists()
    # --hold runs until interrupted; SIGINT to the launcher stops all nine
    proc = subprocess.Popen([sys.executable, "-m", "robot_emu", "launch", "--interface",
                             "udp_multicast", "--port", str(port + 2), "--hold", "--out",
                             str(tmp_path / "hold")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if (tmp_path / "hold" / "logs" / "run_config.json").exists() and \
                len(processes_mentioning(str(tmp_path / "hold"))) >= 9:
            break
        time.sleep(0.2)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    out_text, err_text = proc.communicate(timeout=60)
    assert proc.returncode == 130, err_text
    assert "interrupted" in err_text
    time.sleep(0.5)
    assert processes_mentioning(str(tmp_path / "hold")) == []


def test_when_the_controller_dies_the_joints_blame_it_and_hold_and_the_plant_brakes(tmp_path):
    cfg = udp_config(30.0, timeout_s=0.5)
    launcher = Launcher(cfg, run_dir=tmp_path / "logs")
    launcher.start()

    def on_line(name, msg):
        if msg.get("type") == "progress" and msg["cycle"] > 100 and \
                launcher.procs["robot-controller"].popen.poll() is None:
            launcher.kill("robot-controller")
    result = launcher.wait(on_line, max_wall_s=240)
    assert any("robot-controller was killed by SIGKILL" in f for f in result.failures), \
        result.failures
    plant = result.reports["plant"]
    assert "SYNC" in plant["failure"] and plant["brakes"] == [1] * 7, plant
    for a in range(1, 8):
        r = result.reports[f"joint-{a}"]
        # SENSORS stop with COMMAND (no SYNC, no sensors): the master is gone, not the plant
        assert r["failure"] == "COMMAND (robot controller) fell silent", r
        assert f"0x8130/{p.CONTROLLER_NODE_ID}" in r["emcy_sent"], r
    assert processes_mentioning(str(tmp_path)) == []


def test_a_node_started_by_hand_takes_the_place_of_one_left_out(tmp_path):
    """HIL: --without joint-3, and 'your' joint 3 (here: robot-emu node) joins the bus."""
    cfg = udp_config(0.3)
    cfg = replace(cfg, trace_dir=str(tmp_path / "nodes"))
    names = [n for n in NODE_NAMES if n != "joint-3"]
    launcher = Launcher(cfg, names, run_dir=tmp_path / "logs")
    launcher.start()
    own = subprocess.Popen([sys.executable, "-m", "robot_emu", "node", "joint-3", "--run-config",
                            str(tmp_path / "logs" / "run_config.json"), "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    result = launcher.wait(max_wall_s=240)
    out, err = own.communicate(timeout=60)
    assert own.returncode == 0, err
    assert result.ok, result.failures
    assert '"axis": 3' in out and '"state": "STOPPED"' in out
    trace = merge_traces(*load_node_traces(cfg.trace_dir), cfg.period_s)
    assert_traces_identical(trace, reference_trace(cfg))


def test_a_launch_with_a_joint_of_your_own_writes_the_table_and_trace_of_every_axis(tmp_path):
    """`launch --without joint-3` beside a joint 3 that records nothing (a board, a node of
    your own): the per-axis table and trace.npz still cover all seven axes, from what the
    controller and the plant saw; the foreign joint's own signals are NaN."""
    import json
    port = random_udp_port()
    out = tmp_path / "run"
    launch = subprocess.Popen([sys.executable, "-m", "robot_emu", "launch", "--without", "joint-3",
                               "--duration-s", "0.3", "--port", str(port), "--timeout-ms", "2000",
                               "--out", str(out)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    run_config = out / "logs" / "run_config.json"
    deadline = time.monotonic() + 120
    while not run_config.exists() and launch.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    doc = json.loads(run_config.read_text())
    doc.update(trace_dir=None, fault_dir=None)        # a node that records nothing
    own_config = tmp_path / "own.json"
    own_config.write_text(json.dumps(doc))
    own = subprocess.Popen([sys.executable, "-m", "robot_emu", "node", "joint-3", "--run-config",
                            str(own_config)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    stdout, stderr = launch.communicate(timeout=300)
    own.communicate(timeout=60)
    assert launch.returncode == 0, stderr[-3000:]
    assert "waiting for joint-3 (node 0x03, not started here)" in stderr
    rows = [line.split() for line in stdout.splitlines() if line.split()[:1] in
            [[str(a)] for a in range(1, 8)]]
    assert [int(r[0]) for r in rows] == list(range(1, 8))
    assert not (out / "nodes" / "joint-3.npz").exists()
    from robot_emu.closed_loop import Trace
    trace = Trace.load(out / "trace.npz")
    assert trace.n_cycles == 300
    assert np.all(np.isnan(trace["q1d_rad"][:, 2]))
    assert np.all(np.isfinite(np.delete(trace["q1d_rad"], 2, axis=1)))
    moved = np.abs(trace["q2_rad"][-1] - trace["q2_rad"][0])
    assert moved[2] > 1e-4 and np.all(np.isfinite(trace["tau_m_nm"]))   # axis 3 was driven


def test_bus_config_takes_python_cans_environment_and_says_why():
    cfg = bus_config(environ={"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "mybus"})
    assert cfg.robot.interface == "virtual" and cfg.robot.channel == "mybus"
    assert "CAN_INTERFACE" in cfg.reason
    udp = bus_config("udp_multicast", robot_port=47000, environ={})
    assert (udp.robot.port, udp.plant.port) == (47000, 47001) and "hop_limit=0" in udp.reason
    with pytest.raises(Exception, match="not supported"):
        bus_config("pcan", environ={})


def test_gains_uploaded_on_request_while_running_switch_on_a_deterministic_cycle(tmp_path):
    new = {"kp_nm_per_rad": 3000.0, "kd_nms_per_rad": 200.0, "kt_nm_per_rad": 2000.0,
           "ks_nms_per_rad": 20.0}
    bad = {"kp_nm_per_rad": -5.0, "kd_nms_per_rad": 1.0, "kt_nm_per_rad": 0.0,
           "ks_nms_per_rad": 0.0}
    # the paper's set-point law: this short move at the joints' peak velocity asks more than
    # the motors give, and feed-forward would saturate axis 2 at the switch
    cfg = with_scenario(short_config(0.25), feedforward=False)
    plain = trace_from_nodes(run_in_process(cfg)[1], cfg.period_s)
    cfg = with_scenario(cfg, gain_changes=[GainChange(0.1, 2, JointGains(**new)),
                                           GainChange(0.15, 3, JointGains(**bad))])
    reports, nodes = run_in_process(cfg)
    requests = reports["robot-controller"]["gain_requests"]
    assert requests[0]["result"] == "applied" and requests[0]["done_cycle"] == 104
    assert requests[1]["result"].startswith("refused") and "(27)" in requests[1]["result"]
    assert reports["robot-controller"]["exit_code"] == 0       # a refusal is not a fault
    assert vars(nodes["joint-2"].gains) == new                  # float32-exact values
    assert nodes["joint-3"].gains == Built(cfg).gains[2].__class__(
        *(p.float32(v) for v in vars(Built(cfg).gains[2]).values()))   # kept its gains
    changed = trace_from_nodes(nodes, cfg.period_s)
    tau = changed["tau_m_nm"][:, 1], plain["tau_m_nm"][:, 1]
    # SDO steps go out one per cycle just before SYNC: four writes from cycle 100,
    # the commit before SYNC(104), the law switches on COMMAND(104)
    assert np.array_equal(tau[0][:104], tau[1][:104]) and tau[0][104] != tau[1][104]
    # and the same on nine processes over udp_multicast
    udp = replace(udp_config(0.25), scenario=cfg.scenario, trace_dir=str(tmp_path / "nodes"))
    launcher = Launcher(udp, run_dir=tmp_path / "logs")
    launcher.start()
    result = launcher.wait(max_wall_s=240)
    assert result.ok, result.failures
    assert_traces_identical(merge_traces(*load_node_traces(udp.trace_dir), udp.period_s), changed)


def test_bus_config_reads_python_cans_own_config_file(tmp_path, monkeypatch):
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = fromfile\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    cfg = bus_config()
    assert (cfg.robot.interface, cfg.robot.channel) == ("virtual", "fromfile")
    assert "python-can" in cfg.reason
