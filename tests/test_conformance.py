"""`robot-emu conformance`: the suite passes the project's own joint DSP, bit for bit
against the reference kernel, and names the check a broken joint fails."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from junitparser import JUnitXml

from conftest import random_udp_port
from robot_emu.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _suite(tmp_path, joint_command, capsys, node="joint-3"):
    port = random_udp_port()
    run_config = tmp_path / "node.json"
    bus = ["--interface", "udp_multicast", "--port", str(port)]
    assert main(["conformance", node, *bus, "--write-run-config", str(run_config)]) == 0
    dut = subprocess.Popen([*joint_command, str(run_config)], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        code = main(["conformance", node, *bus, "--junit", str(tmp_path / "j.xml"),
                     "--json", str(tmp_path / "j.json")])
    finally:
        dut.terminate()
        dut.communicate(timeout=60)
    out = capsys.readouterr().out
    return code, out, json.loads((tmp_path / "j.json").read_text())


def test_the_projects_own_joint_passes_every_check(tmp_path, capsys):
    code, out, doc = _suite(tmp_path, [sys.executable, "-m", "robot_emu", "node", "joint-3",
                                       "--run-config"], capsys)
    assert code == 0, out
    names = [c["name"] for c in doc["checks"]]
    assert len(names) >= 20 and all(c["passed"] for c in doc["checks"])
    assert "motor torque as the reference kernel's, within 0 N m" in names
    suite = next(iter(JUnitXml.fromfile(str(tmp_path / "j.xml"))))
    assert suite.tests == len(names) and suite.failures == 0


def test_a_joint_that_takes_a_stale_command_fails_the_check_that_names_it(tmp_path, capsys):
    code, out, doc = _suite(tmp_path, [sys.executable, str(ROOT / "tests" / "nodes" /
                                                          "trusting_joint.py"), "3"], capsys)
    assert code == 1
    failed = [c["name"] for c in doc["checks"] if not c["passed"]]
    assert failed[0] == "a stale COMMAND (3 cycles old) is refused and counted (rejected_frames)"
    assert "FAIL: a stale COMMAND (3 cycles old) is refused and counted" in out
    suite = next(iter(JUnitXml.fromfile(str(tmp_path / "j.xml"))))
    assert suite.failures == len(failed) >= 1


def test_the_projects_own_robot_controller_passes_every_check(tmp_path, capsys):
    code, out, doc = _suite(tmp_path, [sys.executable, "-m", "robot_emu", "node",
                                       "robot-controller", "--run-config"], capsys,
                            node="robot-controller")
    assert code == 0, out
    names = [c["name"] for c in doc["checks"]]
    assert len(names) >= 6 and all(c["passed"] for c in doc["checks"])
    assert any("falls silent: COMMAND mode HOLD" in n for n in names)


def test_a_controller_that_stamps_commands_late_fails_the_cycle_check(tmp_path, capsys):
    code, out, doc = _suite(tmp_path, [sys.executable, str(ROOT / "tests" / "nodes" /
                                                          "late_stamp_controller.py")], capsys,
                            node="robot-controller")
    assert code == 1
    failed = [c for c in doc["checks"] if not c["passed"]]
    assert failed[0]["name"].startswith("100 cycles: SYNC k, k+1, ... each with its COMMAND(k)")
    assert "cycle 0: COMMAND stamped 65535" in failed[0]["detail"]


@pytest.mark.parametrize("argv, message", [
    (["conformance", "joint-9"], "'joint-9': expected the node under test: joint-1"),
    (["conformance", "joint-3", "--interface", "virtual"], "the virtual interface lives inside"),
])
def test_bad_input_is_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
