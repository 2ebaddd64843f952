"""The fault table of docs/protocol.md, measured: each fault injected into a
real-time run of the nine nodes on the simulated CAN FD buses
(robot_emu.fault_table), with what the robot must do about it.

Real time, because that is where a cycle's budget is tight: a dead joint is a
fault after 3 cycles and every joint is safe within 5 ms; a bad frame from
anyone is counted and the run goes on, the links within a few tens of µrad of
the same run without it.
"""
import importlib.util
from pathlib import Path

import pytest

from robot_emu.fault_table import CASE_BY_KEY, CASES, format_table, measure_all

ROOT = Path(__file__).resolve().parents[1]
FRAME_FAULTS = ("command-lost", "sensors-lost", "status-lost", "command-late", "torque-late",
                "command-duplicated", "sensors-reordered", "command-second-sender",
                "sync-second-sender", "torque-second-sender", "wrong-length", "setpoint-jump",
                "sensors-implausible")
# how far a link may move off the undisturbed run when one frame of one cycle is bad:
# the law's set-point held for a cycle, then catching up at peak velocity, or one
# motor on last cycle's torque (33 µrad measured at most)
FRAME_FAULT_DEVIATION_URAD = 50.0


@pytest.fixture(scope="module")
def results():
    return {r.key: r for r in measure_all()}


def test_every_fault_of_the_table_is_measured_and_noticed(results):
    assert set(results) == {c.key for c in CASES}
    for r in results.values():
        assert r.noticed_by is not None, r


@pytest.mark.parametrize("key", ["joint-killed", "joint-hung"])
def test_a_dead_or_hung_joint_is_a_fault_within_3_cycles_and_safe_within_5_ms(results, key):
    r = results[key]
    assert r.fault_by == "robot-controller" and r.fault_after_cycles <= 3, r
    assert r.safe_after_ms <= 5.0, r
    assert r.safe_state == "joints HOLD, joint-4 braked by the plant"
    assert r.blamed.startswith("joint-4 stopped answering"), r.blamed
    assert r.exit_codes["robot-controller"] == 3 and not r.run_completed


@pytest.mark.parametrize("key", ["plant-killed", "plant-bus-silent"])
def test_losing_the_plant_brakes_every_joint_within_5_ms_and_is_blamed_on_it(results, key):
    r = results[key]
    assert r.safe_after_ms <= 5.0 and r.safe_state == "joints BRAKED", r
    assert "plant" in r.blamed and "joint-" not in r.blamed, r.blamed


@pytest.mark.parametrize("key", ["controller-killed", "robot-bus-silent"])
def test_losing_the_master_makes_every_joint_hold_after_the_timeout(results, key):
    r = results[key]
    timeout_ms = 20.0
    assert timeout_ms <= r.safe_after_ms <= timeout_ms + 2.0, r
    assert r.safe_state == "joints HOLD", r      # the documented reaction, not BRAKED


def test_the_plant_names_the_master_when_sync_falls_silent(results):
    r = results["controller-killed"]
    assert r.noticed_by == "plant" and "SYNC (robot controller) fell silent" in r.noticed


@pytest.mark.parametrize("key", FRAME_FAULTS)
def test_one_bad_frame_is_counted_and_neither_stops_nor_moves_the_robot(results, key):
    r = results[key]
    assert r.run_completed, r
    assert r.blamed is None and r.fault_by is None, r
    assert r.detected_after_cycles <= 1, r
    assert r.deviation_urad <= FRAME_FAULT_DEVIATION_URAD, r


@pytest.mark.parametrize("key, node, reason", [
    ("command-duplicated", "joint-1", "COMMAND duplicate"),
    ("sensors-reordered", "joint-4", "SENSORS stale"),
    ("command-second-sender", "joint-4", "COMMAND conflict"),
    ("sync-second-sender", "plant", "SYNC jump"),
    ("torque-second-sender", "plant", "MOTOR_TORQUE conflict"),
    ("wrong-length", "joint-1", "COMMAND length"),
    ("wrong-length", "robot-controller", "EMCY length"),
    ("setpoint-jump", "joint-4", "set-point jump"),
    ("sensors-implausible", "joint-4", "SENSORS implausible"),
])
def test_each_bad_frame_is_counted_by_its_reason(results, key, node, reason):
    assert results[key].rejected.get(node, {}).get(reason, 0) >= 1, results[key].rejected


def test_the_documented_table_is_the_measured_one(results):
    spec = importlib.util.spec_from_file_location("fault_table_tool",
                                                  ROOT / "tools" / "fault_table.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    doc = (ROOT / "docs" / "protocol.md").read_text()
    table = format_table([results[c.key] for c in CASES])
    assert tool.render_doc(doc, table) == doc, \
        "docs/protocol.md's fault table is out of date: python tools/fault_table.py --write"
    assert CASE_BY_KEY.keys() == results.keys()
