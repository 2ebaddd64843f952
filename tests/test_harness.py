"""The test harness: scenario files with criteria, `robot-emu test`, the pytest plugin.

Results are read back by the libraries others use: JUnit XML by junitparser, the
failed run's capture by mcap's own reader, the records as JSON; fault reactions
are checked against the fault table's own injection (robot_emu.fault_table).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from junitparser import Failure, JUnitXml

from robot_bus import protocol as p
from robot_emu import fault_table
from robot_emu.cli import main
from robot_emu.errors import ConfigError
from robot_emu.harness import collect, load_spec, run_spec
from robot_emu.harness.spec import parse_spec

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "examples" / "scenarios"
SHORT_MOVE = """\
scenario:
  initial_q2_deg: [0, 30, 0, -60, 0, 45, 0]
  duration_s: 0.3
  moves:
    - {kind: quintic, axes: [1, 2, 3, 4, 5, 6, 7],
       target_deg: [2, 32, 2, -58, 2, 47, 2], start_s: 0.02, duration_s: 0.2}
"""


@pytest.fixture(scope="module")
def shipped_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("shipped")
    code = main(["test", str(SCENARIOS), "--out", str(out), "--jobs", "2", "--quiet"])
    return code, out


def test_every_shipped_scenario_passes_with_junit_records_and_plots(shipped_run):
    code, out = shipped_run
    assert code == 0
    suite = next(iter(JUnitXml.fromfile(str(out / "junit.xml"))))
    cases = list(suite)
    names = {spec.name for spec in collect([SCENARIOS])}
    assert {c.name for c in cases} == names and len(names) >= 12
    assert suite.failures == 0 and suite.errors == 0 and all(c.is_passed for c in cases)
    for name in names:
        folder = out / name.replace(" ", "_")
        record = json.loads((folder / "record.json").read_text())
        assert record["passed"] and record["measurements"]
        assert all(m["passed"] for m in record["measurements"])
        assert record["versions"]["python-can"] and record["run_config"]["scenario"]
        assert (folder / "trace.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert not (folder / "capture.mcap").exists()          # only failed runs keep one


def test_every_fault_class_ships_with_a_scenario():
    """examples/scenarios/ (in process, runs anywhere) and examples/scenarios_socketcan/
    (error frames, which only SocketCAN has) hold one per fault kind."""
    kinds = {f.kind for spec in collect([SCENARIOS]) for f in spec.faults}
    socketcan = {f.kind for spec in collect([SCENARIOS.parent / "scenarios_socketcan"])
                 for f in spec.faults}
    from robot_emu.harness import FAULT_KINDS
    from robot_emu.harness.spec import REAL_BUS_FAULTS
    assert kinds == set(FAULT_KINDS) - set(REAL_BUS_FAULTS)
    assert socketcan == set(REAL_BUS_FAULTS)


def test_a_failed_criterion_names_axis_measured_and_limit_and_keeps_the_capture(tmp_path, capsys):
    scenario = tmp_path / "tight.yaml"
    scenario.write_text("name: too tight\n" + SHORT_MOVE + "expect:\n"
                        "  max_tracking_error_rad: {limit: 1.0e-6, axes: [2]}\n"
                        "  run_completes: true\n")
    code = main(["test", str(scenario), "--out", str(tmp_path / "out"), "--jobs", "1"])
    captured = capsys.readouterr()
    assert code == 1
    row = next(line for line in captured.out.splitlines() if "FAIL" in line)
    assert "max_tracking_error_rad" in row and "axis 2" in row and "<= 1e-06 rad" in row
    assert "too tight: FAIL  max_tracking_error_rad of axis 2: measured" in captured.err
    case = next(iter(next(iter(JUnitXml.fromfile(str(tmp_path / "out" / "junit.xml"))))))
    (failure,) = [r for r in case.result if isinstance(r, Failure)]
    assert failure.message.startswith("FAIL: max_tracking_error_rad of axis 2: measured")
    record = json.loads((tmp_path / "out" / "too_tight" / "record.json").read_text())
    bad = [m for m in record["measurements"] if not m["passed"]]
    assert [(m["criterion"], m["subject"]) for m in bad] == [("max_tracking_error_rad", "axis 2")]
    measured = bad[0]["measured"]
    assert measured > 1e-6
    # the capture of the failed run, read by mcap's own reader: both buses, every cycle
    from mcap.reader import make_reader
    with open(tmp_path / "out" / "too_tight" / "capture.mcap", "rb") as f:
        reader = make_reader(f)
        topics = {}
        for _schema, channel, _message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
    syncs = sum(n for t, n in topics.items() if "robot" in t)
    assert syncs >= 300 and any("plant" in t for t in topics)


def test_the_measured_tracking_error_is_the_trace_s():
    """The criterion's number is max |q2d - q2| of the run's own trace, and the limit
    decides the verdict on either side of it."""
    spec = parse_spec(SHORT_MOVE + "expect:\n  max_tracking_error_rad: 1.0\n", "s.yaml")
    result = run_spec(spec)
    import numpy as np
    trace = result.outcome.trace
    expected = np.max(np.abs(trace["q2d_rad"] - trace["q2_rad"]), axis=0)
    got = [m.measured for m in result.measurements]
    assert got == pytest.approx(expected.tolist(), rel=0, abs=0)
    worst = float(np.max(expected))
    for limit, passed in ((worst * 1.001, True), (worst * 0.999, False)):
        spec = parse_spec(SHORT_MOVE + f"expect:\n  max_tracking_error_rad: {limit!r}\n",
                          "s.yaml")
        assert run_spec(spec).passed is passed


def test_a_kill_acts_as_the_fault_tables_own_injection():
    """joint-4 killed at cycle 80 by the harness's bus layer and by the fault table: the
    same blame, the same safe state."""
    spec = parse_spec(SHORT_MOVE + "faults:\n  - {at_cycle: 80, kill: joint-4}\n"
                      "expect:\n  run_completes: false\n", "s.yaml")
    result = run_spec(spec)
    table = fault_table.measure(fault_table.CASE_BY_KEY["joint-killed"])
    assert result.passed
    assert result.outcome.reports["robot-controller"]["failure"] == table.blamed
    live = {n: s for n, s in result.outcome.states.items() if n != "joint-4"}
    assert set(live.values()) == {"HOLD"} and table.safe_state.startswith("joints HOLD")


def test_a_dropped_command_is_run_late_by_every_joint_once():
    spec = parse_spec(SHORT_MOVE + "faults:\n  - {at_cycle: 80, drop: [0x200]}\n"
                      "expect:\n  run_completes: true\n  max_deviation_rad: 1.0e-4\n", "s.yaml")
    result = run_spec(spec)
    assert result.passed, [m.line() for m in result.failures]
    for axis in p.JOINT_NODE_IDS:
        assert result.outcome.reports[f"joint-{axis}"]["late_frames"] == 1
    assert 0 < max(m.measured for m in result.measurements
                   if m.criterion == "max_deviation_rad") < 1e-4


@pytest.mark.parametrize("text, message", [
    ("expect:\n  max_trackin_error_rad: 0.1\n",
     r"s.yaml:2: expect.max_trackin_error_rad: unknown criterion; known: max_tracking_error_rad"),
    ("scenario: {duration_s: 0.3}\nexpect:\n  emcy: [{node: joint-9, code: FRAME_STALE}]\n",
     r"s.yaml:3: expect.emcy: node 'joint-9'; expected one of robot-controller"),
    ("scenario: {duration_s: 0.3}\nfaults:\n  - {at_s: 0.1, kill: joint-4}\n"
     "setup: {pacing: lockstep}\nexpect: {run_completes: false}\n",
     r"s.yaml:4: setup.pacing: lockstep with faults"),
    ("scenario: {duration_s: 0.3}\nfaults:\n  - at_s: 0.1\n    stall: joint-4\n"
     "expect: {run_completes: false}\n", r"s.yaml:3: faults\[0\]: a stall needs duration_s"),
    ("scenario:\n  duration_s: 0.3\n  seed: -1\nexpect: {run_completes: true}\n",
     r"s.yaml:3: scenario.seed = -1: must be an integer"),
    ("scenario: {duration_s: 0.3}\nfaults:\n  - {at_s: 0.1, drop: [0x900]}\n"
     "expect: {run_completes: true}\n", r"s.yaml:3: faults\[0\].drop: 2304; expected 11-bit"),
    ("scenario: {duration_s: 0.3}\n", r"s.yaml: no 'expect'"),
    ("setup:\n  external: [joint-3]\nexpect: {run_completes: true}\n",
     r"s.yaml:2: setup.external: needs setup.interface"),
    ("setup: {interface: udp_multicast}\nscenario: {duration_s: 0.3}\nfaults:\n"
     "  - {at_s: 0.1, kill: joint-4}\nexpect: {run_completes: false}\n",
     r"s.yaml:4: faults\[0\]: faults are injected between the nodes on the simulated buses"),
    ("scenario: {duration_s: 0.3}\nfaults:\n  - {at_s: 0.1, error_frames: robot}\n"
     "expect: {run_completes: true}\n",
     r"s.yaml:3: faults\[0\]: error frames exist on SocketCAN only \(setup.interface: socketcan\)"),
    ("setup: {interface: socketcan}\nscenario: {duration_s: 0.3}\nfaults:\n"
     "  - {at_s: 0.1, error_frames: robot, count: 0}\nexpect: {run_completes: true}\n",
     r"s.yaml:4: faults\[0\].count: 0; expected a number of frames 1..1000"),
    ("setup: {interface: socketcan}\nscenario: {duration_s: 0.3}\nfaults:\n"
     "  - {at_s: 0.1, error_frames: can0}\nexpect: {run_completes: true}\n",
     r"s.yaml:4: faults\[0\].error_frames: 'can0'; expected a bus: robot or plant"),
    ("setup: {interface: pcan}\nexpect: {run_completes: true}\n",
     r"s.yaml:1: setup.interface: 'pcan'; expected socketcan or udp_multicast"),
    ("expect: {emcy: [{node: joint-4, code: [1]}]}\n", r"s.yaml:1: expect.emcy: .* as text"),
    ("expect: {final_state: {joint-4: []}}\n", r"expected a state or a list of states"),
    ("expect: {max_tracking_error_rad: {limit: 1, axes: [1.0]}}\n",
     r"axes = \[1.0\]; expected a list of axes 1..7"),
    ("scenario: {duration_s: 0.05}\nfaults: [{at_cycle: 50, kill: joint-4}]\n"
     "expect: {run_completes: true}\n", r"s.yaml:2: faults\[0\].at_cycle: 50; expected a cycle 0..49"),
    ("setup: {interface: udp_multicast, external: [plant]}\nexpect: {run_completes: true}\n",
     r"setup.external: \['plant'\]; expected a list of joints"),
    ("setup: {interface: udp_multicast}\nexpect: {max_deviation_rad: 0.1}\n",
     r"expect.max_deviation_rad: needs the same run without its faults"),
    ("scenario:\n  friction: true\n  seed: 1\n  friction_compensation: 7\nexpect: {run_completes: true}\n",
     r"s.yaml:4: scenario.friction_compensation = 7"),
])

def test_a_bad_scenario_file_is_one_line_with_file_line_and_key(text, message):
    with pytest.raises(ConfigError, match=message) as info:
        parse_spec(text, "s.yaml")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("fault", ["{at_cycle: 0, kill: robot-controller}",
                                   "{at_cycle: 0, silence: plant}"])
def test_a_run_that_stops_before_or_at_its_first_cycle_is_judged_not_crashed(fault):
    spec = parse_spec(f"scenario: {{duration_s: 0.05}}\nfaults: [{fault}]\n"
                      "expect: {run_completes: false, max_tracking_error_rad: 1.0}\n", "s.yaml")
    result = run_spec(spec)
    assert result.error is None
    assert [m.passed for m in result.measurements if m.criterion == "run_completes"] == [True]


def test_the_cli_refuses_a_bad_file_with_exit_2_before_running_anything(tmp_path, capsys):
    (tmp_path / "good.yaml").write_text(SHORT_MOVE + "expect: {run_completes: true}\n")
    (tmp_path / "bad.yaml").write_text(SHORT_MOVE + "expect:\n  overshoot_percent: -1\n")
    assert main(["test", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path / 'bad.yaml'}:8: expect.overshoot_percent: -1; expected "
                   "a limit >= 0 in %, or {limit: x, axes: [1, ..]}"]
    assert not (tmp_path / "out" / "good").exists()


def test_the_cycle_latency_is_the_controller_s_and_never_beats_the_robot_bus():
    """In real time on the simulated CAN FD buses: SYNC, COMMAND and seven STATUS share
    the robot bus, so no cycle completes before their bit times (the bus budget, 638 us)
    have passed, and within the 1 ms cycle; the criterion is the percentile of the
    controller's own per-cycle record."""
    from robot_bus.bustime import BusTiming, robot_bus_budget
    spec = parse_spec("setup: {pacing: realtime}\n" + SHORT_MOVE + "expect:\n"
                      "  cycle_latency_us: {limit: 1000, percentile: 99}\n", "s.yaml")
    result = run_spec(spec)
    latencies = np.array(result.outcome.reports["robot-controller"]["cycle_latency_us"])
    assert latencies.size == result.config.n_cycles
    bus_us = robot_bus_budget(BusTiming(1_000_000, 5_000_000), period_s=1e-3).bus_time_s * 1e6
    assert bus_us == pytest.approx(670.4, abs=0.1)
    assert latencies.min() >= bus_us and latencies.max() < 1000
    (m,) = result.measurements
    assert m.passed and m.measured == pytest.approx(np.percentile(latencies, 99))
    tight = parse_spec("setup: {pacing: realtime}\n" + SHORT_MOVE + "expect:\n"
                       f"  cycle_latency_us: {latencies.max() - 1:.1f}\n", "s.yaml")
    (m,) = run_spec(tight).measurements
    assert not m.passed and m.measured == latencies.max()


def test_a_slow_target_starts_from_what_a_fast_host_prepared(tmp_path, capsys):
    """--write-prepared validates and writes the caches; --prepared in a fresh process
    starts from them and validates nothing again (the run is the same); a file that is
    not one is one error line."""
    (tmp_path / "a.yaml").write_text("name: a\n" + SHORT_MOVE + "expect: {run_completes: true}\n")
    cache = tmp_path / "a.prepared"
    assert main(["test", str(tmp_path / "a.yaml"), "--write-prepared", str(cache)]) == 0
    assert cache.stat().st_size > 1000
    probe = ("import sys, time\n"
             "from robot_emu.harness.run import load_prepared, prepared, run_config, _DERIVED\n"
             "from robot_emu.harness import collect\n"
             "if len(sys.argv) > 2: load_prepared(sys.argv[2])\n"
             "n = len(_DERIVED)\n"
             "import robot_emu.wiring as w\n"
             "calls = []\n"
             "real = w.prepare\n"
             "import robot_emu.harness.run as r\n"
             "r.prepare = lambda c: calls.append(1) or real(c)\n"
             "collect([sys.argv[1]])\n"
             "print(n, len(calls))\n")
    seeded = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "a.yaml"), str(cache)],
                            capture_output=True, text=True, cwd=tmp_path)
    fresh = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "a.yaml")],
                           capture_output=True, text=True, cwd=tmp_path)
    n, calls = seeded.stdout.split()
    assert int(n) >= 1 and calls == "0", seeded.stderr            # nothing validated again
    assert fresh.stdout.split() == ["0", "1"], fresh.stderr
    (tmp_path / "junk").write_bytes(b"not a pickle")
    assert main(["test", str(tmp_path / "a.yaml"), "--prepared", str(tmp_path / "junk")]) == 2
    assert capsys.readouterr().err.strip().endswith(
        "--prepared " + str(tmp_path / "junk") + ": not a file `robot-emu test "
        "--write-prepared` wrote")


def test_the_command_line_s_bus_replaces_each_file_s_setup(tmp_path, capsys):
    """--interface/--external/--pacing/--timeout-ms are the files' setup keys, validated as
    such: a fault scenario cannot run on a real bus, a bad interface is named."""
    from robot_emu.harness import collect
    (tmp_path / "a.yaml").write_text("setup: {pacing: lockstep, timeout_ms: 500}\n" + SHORT_MOVE
                                     + "expect: {run_completes: true}\n")
    (spec,) = collect([tmp_path / "a.yaml"], {"interface": "udp_multicast", "port": 47010,
                                              "external": ["joint-3"], "timeout_ms": 2000})
    assert spec.bus == {"interface": "udp_multicast", "port": 47010}
    assert spec.external == ("joint-3",) or list(spec.external) == ["joint-3"]
    assert spec.pacing == "lockstep" and spec.timeout_s == 2.0      # the file's pacing stays
    from robot_emu.harness.run import run_config
    (slow,) = collect([tmp_path / "a.yaml"], {"interface": "socketcan", "startup_timeout_s": 900})
    assert run_config(slow).startup_timeout_s == 900.0
    # a node the harness did not start runs in real time unless the file says otherwise;
    # on udp_multicast without one, lockstep
    (tmp_path / "b.yaml").write_text(SHORT_MOVE + "expect: {run_completes: true}\n")
    assert [collect([tmp_path / "b.yaml"], setup)[0].pacing for setup in (
        {"interface": "udp_multicast", "external": ["joint-3"]}, {"interface": "udp_multicast"},
        {"interface": "socketcan"}, {})] == ["realtime", "lockstep", "realtime", "lockstep"]
    assert main(["test", str(tmp_path / "a.yaml"), "--interface", "pcan"]) == 2
    assert ("a.yaml: setup.interface (given on the command line): 'pcan'; expected socketcan "
            "or udp_multicast") in capsys.readouterr().err
    assert main(["test", str(SCENARIOS / "joint_killed.yaml"), "--interface", "udp_multicast",
                 "--external", "joint-3", "--out", str(tmp_path / "out")]) == 2
    assert "a run on a real bus cannot take them" in capsys.readouterr().err


def test_set_points_the_drives_refuse_are_bad_input(tmp_path):
    path = tmp_path / "fast.yaml"
    path.write_text(SHORT_MOVE.replace("[2, 32, 2, -58, 2, 47, 2]", "[60, 32, 2, -58, 2, 47, 2]")
                    + "expect: {run_completes: true}\n")
    with pytest.raises(ConfigError, match=r"fast.yaml: moves\[0\] \(quintic, axis 1\): the "
                                          r"set-point moves"):
        collect([path])


def test_pytest_collects_scenario_files_with_junit_and_the_results_table(tmp_path):
    """`pytest examples/scenarios/`: the installed plugin (entry point pytest11) makes each
    scenario file a test item; a failing one names its criterion."""
    (tmp_path / "tight.yaml").write_text("name: too tight\n" + SHORT_MOVE + "expect:\n"
                                         "  max_tracking_error_rad: {limit: 1.0e-6, axes: [3]}\n")
    for name in ("default_move.yaml", "joint_killed.yaml"):
        (tmp_path / name).write_text((SCENARIOS / name).read_text())
    (tmp_path / "test_with_the_fixture.py").write_text(
        "def test_axis_2(robot):\n"
        "    robot.move(axes=[2], by_deg=1, at_s=0.02, duration_s=0.2)\n"
        "    robot.run(duration_s=0.3).expect(emcy='none', run_completes=True)\n")
    r = subprocess.run([sys.executable, "-m", "pytest", str(tmp_path), "-p", "no:cacheprovider",
                        "--junitxml", str(tmp_path / "junit.xml"), "--robot-emu-out",
                        str(tmp_path / "out"), "-q"], capture_output=True, text=True,
                       timeout=600, cwd=tmp_path)
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-2000:]
    assert "1 failed, 3 passed" in r.stdout
    assert "FAILED tight.yaml::too tight - FAIL: max_tracking_error_rad of axis 3" in r.stdout
    assert "FAIL: max_tracking_error_rad of axis 3: measured" in r.stdout
    assert "robot-emu scenarios" in r.stdout                  # the results table
    suite = next(iter(JUnitXml.fromfile(str(tmp_path / "junit.xml"))))
    verdicts = {c.name: c.is_passed for c in suite}
    assert verdicts == {"default move": True, "joint 4 killed": True, "too tight": False,
                        "test_axis_2": True}
    assert (tmp_path / "out" / "too_tight" / "capture.mcap").exists()


def test_the_robot_fixture_runs_the_nodes_as_processes_on_the_bus_it_is_given(tmp_path):
    """--robot-emu-interface/--robot-emu-port: the fixture's run is a launch on that bus
    (its nodes' logs in their folder); a fault there, or a bad interface, is refused
    with the setup key that says why."""
    from conftest import random_udp_port
    port = random_udp_port()
    (tmp_path / "test_on_the_bus.py").write_text(
        "import pytest\n"
        "def test_move(robot):\n"
        "    robot.move(axes=[2], by_deg=1, at_s=0.02, duration_s=0.2)\n"
        "    run = robot.run(duration_s=0.3)\n"
        "    run.expect(emcy='none', run_completes=True,\n"
        "               max_tracking_error_rad={'limit': 0.05, 'axes': [2]})\n"
        "    bus = run.result.config.bus.robot\n"
        f"    assert (bus.interface, bus.port) == ('udp_multicast', {port})\n"
        "    assert run.reports['joint-2']['cycles'] >= 299\n"
        "def test_no_faults_on_a_real_bus(robot):\n"
        "    with pytest.raises(Exception, match='a run on a real bus cannot take them'):\n"
        "        robot.fault(kill='joint-4', at_cycle=80).run(duration_s=0.3)\n")
    r = subprocess.run([sys.executable, "-m", "pytest", str(tmp_path), "-p", "no:cacheprovider",
                        "--robot-emu-interface", "udp_multicast", "--robot-emu-port", str(port),
                        "-q"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "2 passed" in r.stdout
    r = subprocess.run([sys.executable, "-m", "pytest", str(tmp_path / "test_on_the_bus.py"),
                        "-p", "no:cacheprovider", "--robot-emu-interface", "pcan", "-q",
                        "-k", "test_move"], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path)
    assert r.returncode == 1
    assert "setup.interface: 'pcan'; expected socketcan or udp_multicast" in r.stdout


def test_the_shipped_scenarios_parse_with_their_criteria():
    for path in sorted(SCENARIOS.glob("*.yaml")):
        spec = load_spec(path)
        assert spec.criteria and spec.path == path


def test_the_robot_fixture_runs_a_move_and_asserts_with_the_criteria(robot):
    robot.move(axes=[2], by_deg=2, at_s=0.02, duration_s=0.2)
    run = robot.run(duration_s=0.4)
    run.expect(max_tracking_error_rad={"limit": 0.05, "axes": [2]}, emcy="none",
               run_completes=True)
    import math
    q2, q2d = run.trace["q2_rad"][:, 1], run.trace["q2d_rad"][:, 1]
    assert q2d[-1] - q2d[0] == pytest.approx(math.radians(2), abs=1e-6)     # moved by 2 deg
    assert abs(q2[-1] - q2d[-1]) < 5e-3 and abs(q2[-1] - q2[0]) > math.radians(1.5)
    with pytest.raises(AssertionError, match=r"FAIL: max_tracking_error_rad of axis 2: measured "
                                             r"[0-9.e-]+ rad, limit <= 1e-09"):
        run.expect(max_tracking_error_rad={"limit": 1e-9, "axes": [2]})


def test_the_robot_fixture_steps_follow_each_other_without_times(robot):
    """A step without at_s starts where the last one ended: wait, move, wait, hold, and a
    fault at that moment; run() lasts until the last step's end."""
    import math
    robot.wait(0.02).move(axes=[3], by_deg=2, duration_s=0.1).wait(0.05)
    robot.move(axes=[3], by_deg=-1, duration_s=0.08).wait(0.05)
    doc = robot.document(robot.now_s)
    assert [(m["start_s"], m["duration_s"]) for m in doc["scenario"]["moves"]] == [
        (0.02, 0.1), (pytest.approx(0.17), 0.08)]
    run = robot.run()
    assert run.trace.n_cycles == round(0.3 / 1e-3)
    q2d = run.trace["q2d_rad"][:, 2]
    t = run.trace.t_s
    at = lambda s: q2d[abs(t - s).argmin()]                           # noqa: E731
    assert at(0.15) - q2d[0] == pytest.approx(math.radians(2), abs=1e-6)   # first move done
    assert at(0.29) - q2d[0] == pytest.approx(math.radians(1), abs=1e-6)   # second too
    with pytest.raises(ValueError, match=r"wait: duration_s = -1; expected seconds >= 0"):
        robot.wait(-1)


def test_mode_changes_and_nmt_commands_on_the_timeline(robot):
    """The scenario's commands: joint 3 stopped by NMT mid-run (braked, no STATUS, its
    process stays on the bus), started again (PRE_OPERATIONAL, then OPERATIONAL on the
    next reachable set-point), then COMMAND mode HOLD for all (latched); the controller
    expects all of it, so nothing is a fault."""
    robot.wait(0.02).move(axes=range(1, 8), by_deg=2, duration_s=0.15).wait(0.05)
    robot.nmt("stop", "joint-3").wait(0.08).nmt("start", "joint-3").wait(0.08)
    robot.command_mode("hold").wait(0.07)
    run = robot.run()
    run.expect(run_completes=True, controller_blames="nothing", emcy="none",
               final_state={"joints": "HOLD"})
    assert run.emcys == [] and run.reports["joint-3"]["exit_code"] == 0
    # joint 3's own record: law cycles up to the STOP (0.22 s), none while stopped, from
    # the START (0.30 s) on again, OPERATIONAL at once (the set-point was reachable),
    # HOLD from the mode change (0.38 s) to the end (0.45 s)
    from robot_emu.harness.run import prepared
    from robot_emu.wiring import run_in_process
    _, nodes = run_in_process(prepared(run.result.config))
    trace = nodes["joint-3"].trace
    cycles, states = np.array(trace["cycle"]), np.array(trace["state"])
    assert cycles.tolist() == list(range(0, 220)) + list(range(300, 450))
    assert set(states[cycles < 380].tolist()) == {int(p.JointState.OPERATIONAL)}
    assert set(states[cycles >= 380].tolist()) == {int(p.JointState.HOLD)}
    q2d, t = run.trace["q2d_rad"], run.trace.t_s
    assert np.all(q2d[t >= 0.38] == q2d[abs(t - 0.38).argmin()])     # the set-points froze
    with pytest.raises(ConfigError, match=r"scenario.commands\[3\]: nmt = 'reset_node': must be one of "
                                          r"start, stop, pre_operational"):
        robot.nmt("reset_node", "joint-3").run(duration_s=0.5)


def test_the_robot_fixture_injects_faults_in_the_bus_layer(robot):
    robot.move(axes=range(1, 8), by_deg=2, at_s=0.02, duration_s=0.2)
    robot.fault(kill="joint-4", at_cycle=80)
    run = robot.run(duration_s=0.3)
    run.expect(controller_blames="joint-4", final_state={"joints": "HOLD", "joint-4": "OPERATIONAL"},
               run_completes=False)
    with pytest.raises(ConfigError, match=r"faults\[1\]\.kill: 'joint-9'; expected a node name"):
        robot.fault(kill="joint-9", at_cycle=10).run(duration_s=0.3)


def test_a_scenario_on_a_real_bus_with_a_joint_of_your_own(tmp_path, capsys):
    """setup.interface and setup.external: the harness starts eight nodes as processes on
    udp_multicast, says what it waits for, and judges the run with the joint it did not
    start (here the project's node, recording nothing, as a board would)."""
    import threading
    import time as _time
    from conftest import random_udp_port
    port = random_udp_port()
    scenario = tmp_path / "hil.yaml"
    scenario.write_text(f"name: hil joint 3\nsetup: {{interface: udp_multicast, port: {port}, "
                        f"external: [joint-3], pacing: lockstep}}\n" + SHORT_MOVE + "expect:\n"
                        "  run_completes: true\n  emcy: none\n"
                        "  max_tracking_error_rad: {limit: 0.05, axes: [3]}\n"
                        "  final_state: {joints: OPERATIONAL}\n")
    out = tmp_path / "out"
    run_config = out / "hil_joint_3" / "logs" / "run_config.json"
    own = {}

    def start_own_joint():
        deadline = _time.monotonic() + 120
        while not run_config.exists() and _time.monotonic() < deadline:
            _time.sleep(0.1)
        doc = json.loads(run_config.read_text())
        doc.update(trace_dir=None, fault_dir=None)
        (tmp_path / "own.json").write_text(json.dumps(doc))
        own["proc"] = subprocess.Popen([sys.executable, "-m", "robot_emu", "node", "joint-3",
                                        "--run-config", str(tmp_path / "own.json")],
                                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    starter = threading.Thread(target=start_own_joint)
    starter.start()
    code = main(["test", str(scenario), "--out", str(out), "--jobs", "1"])
    starter.join()
    own["proc"].communicate(timeout=60)
    captured = capsys.readouterr()
    assert "hil joint 3: waiting for joint-3 (node 0x03, not started here)" in captured.err
    assert code == 0, captured.out + captured.err
    record = json.loads((out / "hil_joint_3" / "record.json").read_text())
    # the joint of your own: its state as the robot controller saw it in STATUS
    assert record["final_states"]["joint-3"] == "OPERATIONAL"
    assert record["run_config"]["bus"]["robot"]["port"] == port
    assert not (out / "hil_joint_3" / "nodes" / "joint-3.npz").exists()
    assert not (out / "hil_joint_3" / "capture.mcap").exists()     # only failed runs keep one


def test_a_failed_run_on_a_real_bus_keeps_the_capture_recorded_while_it_ran(tmp_path, capsys):
    """A run on udp_multicast cannot be made again: what the recorder saw is its capture,
    read back by mcap's own reader, with the frames every node sent."""
    from conftest import random_udp_port
    from mcap.reader import make_reader
    from robot_bus.capture.reader import Capture
    from robot_bus.frames import LAYOUTS
    scenario = tmp_path / "tight.yaml"
    scenario.write_text(f"name: tight on udp\nsetup: {{interface: udp_multicast, "
                        f"port: {random_udp_port()}}}\n" + SHORT_MOVE +
                        "expect:\n  max_tracking_error_rad: 1e-9\n")
    out = tmp_path / "out"
    code = main(["test", str(scenario), "--out", str(out), "--jobs", "1"])
    captured = capsys.readouterr()
    assert code == 1, captured.out + captured.err
    record = json.loads((out / "tight_on_udp" / "record.json").read_text())
    assert record["artifacts"]["mcap"].endswith("capture.mcap")
    ids = {}
    with open(out / "tight_on_udp" / "capture.mcap", "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            ids[channel.topic] = ids.get(channel.topic, 0) + 1
    assert len(ids) >= 2, ids                             # both buses
    status_ids = set(LAYOUTS["STATUS"].cob_ids())
    per_joint = {}
    for frame in Capture(out / "tight_on_udp" / "capture.mcap").frames():
        if frame.arbitration_id in status_ids:
            per_joint[frame.arbitration_id] = per_joint.get(frame.arbitration_id, 0) + 1
    cycles = record["run_config"]["scenario"]["duration_s"] / record["run_config"]["period_s"]
    assert set(per_joint) == status_ids and min(per_joint.values()) >= cycles - 1, per_joint
