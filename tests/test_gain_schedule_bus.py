"""Gains scheduled on m11 over the bus (Fig. 7, examples/fig7_scheduled.yaml): the robot
controller uploads each interval's gains over SDO ahead of the cycle the set-point
enters it, every joint switches on that cycle's COMMAND, and a lockstep run over the
bus is the single-process run of the same scenario bit for bit (in one process and on
nine processes over udp_multicast)."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import assert_traces_identical, random_udp_port
from robot_bus import protocol as p
from robot_bus.transport import bus_config
from robot_controller.node import SCHEDULED_UPLOAD_CYCLES, wire_gains
from robot_emu.config import ConfigError, parse_scenario, read_yaml
from robot_emu.launcher import Launcher
from robot_emu.paper import AXIS1
from robot_emu.wiring import (Built, RunConfig, load_node_traces, merge_traces, run_in_process,
                              trace_from_nodes)

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "examples" / "fig7_scheduled.yaml"
# |tau_m(k) - tau_m(k-1)| at a switch, beyond what the cycles around it change by
SWITCH_JUMP_BOUND_NM = 1.0
WIRE_NM = 2.0 ** -15          # MOTOR_TORQUE carries tau_m in Q15.16: one LSB, rounded


def fig7_config(**fields) -> RunConfig:
    scenario = parse_scenario(read_yaml(str(SCENARIO), "scenario"), p.N_AXES, str(SCENARIO))
    return RunConfig(scenario=scenario, **fields)


@pytest.fixture(scope="module")
def in_process():
    cfg = fig7_config(bus=bus_config("virtual"))
    reports, nodes = run_in_process(cfg)
    assert all(r["exit_code"] == 0 for r in reports.values()), reports
    reference = Built(cfg).reference_loop().run(cfg.scenario.duration_s)
    return cfg, reports, trace_from_nodes(nodes, cfg.period_s), reference, nodes


def test_the_scenario_file_is_what_the_tool_writes():
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_fig7", ROOT / "tools" / "make_fig7_scenario.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool.render() == SCENARIO.read_text(), \
        "examples/fig7_scheduled.yaml is out of date: python tools/make_fig7_scenario.py"


def test_lockstep_over_the_bus_is_the_single_process_run_bit_for_bit(in_process):
    cfg, reports, trace, reference, _ = in_process
    assert_traces_identical(trace, reference)
    index = reference["gain_index"][:, AXIS1]
    schedule = dict(cfg.scenario.gain_schedules)[AXIS1 + 1]
    assert index[0] == len(schedule.gains) - 1 and index[-1] == 0   # m11 from max to min
    assert np.all(np.diff(index) <= 0)                               # one way, no chatter


def test_every_upload_lands_on_the_cycle_it_was_planned_for(in_process):
    cfg, reports, _, reference, nodes = in_process
    requests = reports["robot-controller"]["gain_requests"]
    switches = np.flatnonzero(np.diff(reference["gain_index"][:, AXIS1])) + 1
    assert len(requests) == len(switches) >= 4
    for r, k in zip(requests, switches):
        assert r["axis"] == AXIS1 + 1 and r["result"] == "applied"
        assert r["planned_cycle"] == r["done_cycle"] == k
        assert r["requested_cycle"] == k - SCHEDULED_UPLOAD_CYCLES
    # the last set runs on the joint, float32-exact
    schedule = dict(cfg.scenario.gain_schedules)[AXIS1 + 1]
    assert nodes["joint-1"].gains == wire_gains(schedule.gains[0])
    # each switch is where the set-point's m11 crosses an edge (the controller's model)
    built = Built(cfg)
    for k in switches:
        m_before, m_at = (built.model.mass_matrix(reference["q2d_rad"][j])[AXIS1, AXIS1]
                          for j in (k - 1, k))
        edge = schedule.edges_kgm2[int(reference["gain_index"][k, AXIS1])
                                   + (1 if m_at < m_before else 0)]
        assert min(m_before, m_at) <= edge <= max(m_before, m_at)


def law_6(gains, k_nm_per_rad, trace, k):
    """tau_m of eq. (6) at cycle k from the trace's signals (no friction compensation in
    this scenario), recomputed here: an independent check of the C kernel."""
    a = AXIS1
    e = trace["q1d_rad"][k, a] - trace["q1_meas_rad"][k, a]
    tau, g = trace["tau_meas_nm"][k, a], trace["gravity_nm"][k, a]
    return (gains.kp_nm_per_rad * e - gains.kd_nms_per_rad * trace["q1_dot_est_rad_per_s"][k, a]
            - gains.kt_nm_per_rad / k_nm_per_rad * (tau - g)
            - gains.ks_nms_per_rad / k_nm_per_rad * trace["tau_dot_est_nm_per_s"][k, a] + g)


def test_a_switch_is_bumpless(in_process):
    """At a switch the kernel carries the old gains' torque over and lets the difference
    fade (exp(-T / 20 ms) a cycle): tau_m does not jump by more than it changes anyway
    around it plus SWITCH_JUMP_BOUND_NM, where a hard switch would jump by the gains'
    difference times the state (up to ~20 N m in this run)."""
    from joint_dsp.kernel import DEFAULT_GAIN_SWITCH_TIME_CONSTANT_S
    cfg, _, _, reference, _ = in_process
    k_axis = Built(cfg).model.drives[AXIS1].stiffness_nm_per_rad
    schedule = dict(cfg.scenario.gain_schedules)[AXIS1 + 1]
    index = reference["gain_index"][:, AXIS1]
    tau = reference["tau_m_nm"][:, AXIS1]
    decay = np.exp(-cfg.period_s / DEFAULT_GAIN_SWITCH_TIME_CONSTANT_S)
    switches = np.flatnonzero(np.diff(index)) + 1
    hard_jumps, predicted = [], np.zeros(len(tau))
    for k in switches:
        old, new = (wire_gains(schedule.gains[index[j]]) for j in (k - 1, k))
        offset = law_6(old, k_axis, reference, k - 1) - law_6(new, k_axis, reference, k - 1)
        predicted[k:] += offset * decay ** np.arange(len(tau) - k)
        hard_jumps.append(abs(law_6(new, k_axis, reference, k) - tau[k - 1]))
        jump = abs(tau[k] - tau[k - 1])
        around = np.abs(np.diff(tau[k - 10:k - 1])).max()
        assert jump <= around + SWITCH_JUMP_BOUND_NM, (k, jump, around)
    # every cycle: eq. (6) with the gains of the moment plus the fading offsets
    gains = [wire_gains(schedule.gains[i]) for i in index]
    residual = np.array([tau[k] - law_6(gains[k], k_axis, reference, k) for k in range(1, len(tau))])
    assert np.max(np.abs(residual - predicted[1:])) <= WIRE_NM
    assert max(hard_jumps) > 5 * SWITCH_JUMP_BOUND_NM      # what it saved
    print("hard-switch jumps (N m):", np.round(hard_jumps, 2))


def test_nine_processes_over_udp_multicast_give_the_same_run(in_process, tmp_path):
    cfg, _, trace, _, _ = in_process
    udp = fig7_config(bus=bus_config("udp_multicast", robot_port=random_udp_port()),
                      timeout_s=2.0, trace_dir=str(tmp_path / "nodes"))
    launcher = Launcher(udp, run_dir=tmp_path / "logs")
    launcher.start()
    result = launcher.wait(max_wall_s=300)
    assert result.ok, result.failures
    assert_traces_identical(merge_traces(*load_node_traces(udp.trace_dir), udp.period_s), trace)


def test_a_schedule_with_gains_unstable_in_their_interval_is_refused(tmp_path):
    doc = read_yaml(str(SCENARIO), "scenario")
    sched = doc["gain_schedules"][0]
    sched["gains"][0], sched["gains"][-1] = sched["gains"][-1], sched["gains"][0]
    cfg = RunConfig(scenario=parse_scenario(doc, p.N_AXES, "swapped.yaml"))
    with pytest.raises(ConfigError, match=r"gain_schedules of axis 1, gains\[0\] \(m_ii in"):
        Built(cfg).schedules
    # and over the bus the joint itself refuses such a set for that interval
    from joint_dsp.node import JointDspNode
    built = Built(replace(cfg, scenario=replace(cfg.scenario, gain_schedules=())))
    joint = JointDspNode(built.joint_config(1))
    o = p.JOINT_OBJECT_BY_NAME
    lo, hi = doc["gain_schedules"][0]["edges_kgm2"][:2]
    for name, value in (("gains_inertia_min_kgm2", lo), ("gains_inertia_max_kgm2", hi),
                        *sched["gains"][0].items()):
        assert joint._write(o[name].name, value, 0) is None
    assert joint._write("commit_gains", 1, 0) == p.SdoAbort.VALUE_RANGE
    assert "gains refused" in joint.failure
    # the interval is forgotten at the commit: the same set for the whole range is
    # judged over the whole range
    assert np.isnan(joint._read("gains_inertia_min_kgm2"))
