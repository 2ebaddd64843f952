"""Real-time pacing, deterministically: the nine nodes on simulated CAN FD
buses in simulated time (robot_bus.simulation).  Each node is a processor
that spends a given time per frame; the robot bus carries one frame at a time
for its worst-case bit time.  This checks the pacing logic (absolute SYNC
deadlines, late and missed frames, success rates, timeouts) independently of
how loaded the test machine is; tools/bench_bus.py measures the real thing.
"""
from dataclasses import replace

import numpy as np
import pytest

from conftest import assert_traces_identical, short_run

from robot_bus import protocol as p
from robot_bus.bustime import robot_bus_budget
from robot_emu.wiring import RunConfig, run_in_process, simulate_realtime, trace_from_nodes

FAST_NS = 20_000          # 20 µs per frame: a DSP that keeps up


def config(duration_s=0.2) -> RunConfig:
    return short_run(duration_s, 0.02, limit_speed=False, pacing="realtime", timeout_s=0.02)


@pytest.fixture(scope="module")
def on_time():
    return simulate_realtime(config(), cost_ns=lambda name: FAST_NS)


def test_sync_is_sent_on_absolute_1ms_deadlines_and_nothing_is_late(on_time):
    reports, nodes = on_time
    ctrl = nodes["robot-controller"]
    sent = np.array(ctrl._cycle_wall_ns)
    late_ns = sent - sent[0] - 1_000_000 * np.arange(sent.size)
    # on the 1 ms grid, never drifting; in the cycles where every node's heartbeat falls
    # (all nine in phase, every 100 ms) the 64-byte COMMAND, seven STATUS and nine
    # heartbeats take the robot bus a few µs past the cycle, and that SYNC waits for it
    assert sent.size == 200 and np.all(late_ns >= 0) and np.all(late_ns <= 10_000), late_ns.max()
    assert np.count_nonzero(late_ns) <= 2 * (sent.size // 100 + 1)
    for name, r in reports.items():
        assert r["exit_code"] == 0 and r["cycles"] == 200, (name, r)
        assert r["late_frames"] == 0 and r["missed_cycles"] == 0 and r["success_rate"] == 1.0
    # the load the controller measured is the worst-case model of docs/protocol.md
    assert reports["robot-controller"]["bus_load"] == pytest.approx(
        robot_bus_budget().load_fraction, abs=1e-9)


def test_real_time_with_every_frame_on_time_computes_what_lockstep_computes(on_time):
    cfg = config()
    # wall clock here: a loaded host must not make a cycle late
    cfg = replace(cfg, pacing="lockstep", timeout_s=1.0)
    lock = trace_from_nodes(run_in_process(cfg)[1], cfg.period_s)
    rt = trace_from_nodes(on_time[1], cfg.period_s)
    assert_traces_identical(rt, lock, "real time against lockstep")


def test_one_late_status_is_counted_and_forgiven():
    calls = {"n": 0}

    def cost(name):            # joint 3 stalls once for 2.5 ms, around cycle 100
        if name == "joint-3":
            calls["n"] += 1
            if calls["n"] == 260:
                return 2_500_000
        return FAST_NS
    reports, nodes = simulate_realtime(config(), cost_ns=cost)
    ctrl = reports["robot-controller"]
    assert ctrl["exit_code"] == 0, ctrl["failure"]
    # 2.5 ms of stall plus working off the queued frames: a handful of cycles
    assert 2 <= ctrl["missed_cycles"] <= 6 and ctrl["late_frames"] >= 1
    assert reports["plant"]["late_frames"] >= 1            # its MOTOR_TORQUE came late too
    window = nodes["robot-controller"].window
    assert window.consecutive_misses == 0                 # recovered


def test_a_joint_that_falls_silent_is_detected_within_three_cycles():
    calls = {"n": 0}

    def cost(name):            # joint 5 hangs from its ~100th frame on
        if name == "joint-5":
            calls["n"] += 1
            if calls["n"] >= 200:
                return 10_000_000_000
        return FAST_NS
    reports, nodes = simulate_realtime(config(0.3), cost_ns=cost, max_sim_s=5.0)
    ctrl = reports["robot-controller"]
    assert ctrl["exit_code"] == 3 and "joint-5" in ctrl["failure"], ctrl
    trace = nodes["robot-controller"].trace
    status = np.array(trace["status_state"])
    last_seen = np.max(np.nonzero(~np.isnan(status[:, 4]))[0])
    fault_cycle = len(trace["cycle"]) - 1 - round(0.1 / 1e-3)     # then 0.1 s of HOLD
    assert fault_cycle - last_seen == 3
    held = status[-20:, [0, 1, 2, 3, 5, 6]]
    assert np.all(held == int(p.JointState.HOLD))          # the others hold
    assert reports["plant"]["brakes"][4] == 1              # joint 5's brake is engaged


def _stalled_run(axis: int, at_cycle: int, stall_ns: int, duration_s: float = 0.15):
    """Real time on the simulated buses; joint ``axis`` stalls for ``stall_ns`` at its
    first frame of cycle ``at_cycle`` (a stall longer than a minute: it is dead)."""
    from robot_emu.wiring import build_simulation
    box, stalled = {}, []

    def cost(name):
        ctrl = box.get("ctrl")
        if (name == f"joint-{axis}" and not stalled and ctrl is not None
                and ctrl.phase == "run" and ctrl.cycle >= at_cycle):
            stalled.append(ctrl.cycle)
            return stall_ns
        return FAST_NS
    _built, nodes, sim = build_simulation(config(duration_s), cost_ns=cost)
    box["ctrl"] = nodes["robot-controller"]
    sim.run(5.0)
    return {n: node.report() for n, node in nodes.items()}, nodes


def test_a_stall_before_a_joint_has_kept_the_cycle_is_start_up_not_a_fault():
    """Nine processes come into step over their first cycles: a joint that stalls for
    3.5 ms at cycle 1 is not yet watched (robot_bus.node.PeerArming); the same stall
    once it has kept IN_STEP_CYCLES cycles is a fault after 3 cycles without STATUS."""
    from robot_bus.node import IN_STEP_CYCLES
    reports, _nodes = _stalled_run(3, 1, 3_500_000)
    ctrl = reports["robot-controller"]
    assert ctrl["exit_code"] == 0, ctrl["failure"]
    assert ctrl["missed_cycles"] >= 3                      # it did miss them
    assert all(r["exit_code"] == 0 and r["fault"] is None for r in reports.values())
    assert reports["plant"]["dead_axes"] == []
    reports, _nodes = _stalled_run(3, 2 * IN_STEP_CYCLES, 3_500_000)
    ctrl = reports["robot-controller"]
    assert ctrl["exit_code"] == 3
    assert ctrl["failure"] == "joint-3 stopped answering (3 cycles without STATUS)"


def test_a_joint_dead_from_the_first_cycle_is_found_at_the_arming_cycle():
    from robot_bus.node import ARMING_CYCLES
    reports, nodes = _stalled_run(5, 0, 60_000_000_000)
    ctrl = reports["robot-controller"]
    assert ctrl["exit_code"] == 3 and "joint-5" in ctrl["failure"], ctrl
    trace = nodes["robot-controller"].trace
    fault_cycle = len(trace["cycle"]) - 1 - round(0.1 / 1e-3)     # then 0.1 s of HOLD
    assert fault_cycle == ARMING_CYCLES
    assert reports["plant"]["brakes"][4] == 1              # and the plant braked it
