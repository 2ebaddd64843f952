"""pytest plugin of robot-emu (installed with the package, entry point ``pytest11``).

Test scenario files (YAML with an ``expect:`` section) are collected as test
items, so ``pytest examples/scenarios/`` runs them: one item a scenario, its
failure lists each failed criterion with axis, measured value and limit.
Each run's record and PNG (and a failed run's MCAP capture) go to
``--robot-emu-out``; the session ends with the results table.  JUnit XML is
pytest's own ``--junitxml``.  The ``robot`` fixture puts a run together in Python
(robot_emu.harness.fixture).
"""
from __future__ import annotations

from pathlib import Path

import pytest

from robot_emu.bus_setup import BUS_SETUP_OPTIONS, option_name, setup_from

_RESULTS_KEY = pytest.StashKey[list]()


def pytest_addoption(parser) -> None:
    group = parser.getgroup("robot-emu", "robot-emu test scenarios")
    group.addoption("--robot-emu-out", metavar="DIR", default="test-results",
                    help="per-scenario records, PNGs and failed runs' captures (default: "
                         "test-results)")
    group.addoption("--robot-emu-no-capture", action="store_true",
                    help="do not write the MCAP capture of failed scenario runs")
    group.addoption("--robot-emu-pacing", choices=("lockstep", "realtime"),
                    help="pacing of the robot fixture's runs (default: lockstep, realtime "
                         "with faults or on socketcan; in this process realtime runs on the "
                         "simulated CAN FD buses)")
    for key, kind, metavar, text in BUS_SETUP_OPTIONS:
        group.addoption(option_name(key, "robot-emu-"), type=kind, metavar=metavar,
                        help=f"the robot fixture's runs: {text}")


def pytest_configure(config) -> None:
    config.stash[_RESULTS_KEY] = []
    config.addinivalue_line("markers", "robot_emu_scenario: a robot-emu test scenario file")


def pytest_collect_file(parent, file_path: Path):
    from robot_emu.harness import is_test_scenario
    if is_test_scenario(file_path):
        return ScenarioFile.from_parent(parent, path=file_path)
    return None


@pytest.fixture
def robot(request):
    """The emulated robot (in this process, or as processes on --robot-emu-interface):
    state moves, gain changes and faults, then ``run(duration_s)`` and assert with
    ``expect(...)`` (robot_emu.harness.fixture)."""
    from robot_emu.harness.fixture import Robot
    option = request.config.getoption
    return Robot(pacing=option("robot_emu_pacing"), setup=setup_from(
        {key: option(f"robot_emu_{key}") for key, *_ in BUS_SETUP_OPTIONS}))


class ScenarioFile(pytest.File):
    def collect(self):
        from robot_emu.harness import load_spec
        from robot_emu.harness.run import check_spec
        spec = load_spec(self.path)       # a bad file: a collection error with its line
        check_spec(spec)
        yield ScenarioItem.from_parent(self, name=spec.name, spec=spec)


class _ScenarioFailed(Exception):
    pass


class ScenarioItem(pytest.Item):
    def __init__(self, *, spec, **kwargs):
        super().__init__(**kwargs)
        self.spec = spec
        self.add_marker(pytest.mark.robot_emu_scenario)

    def runtest(self) -> None:
        from robot_emu.harness import run_and_record
        config = self.config
        result = run_and_record(self.spec, Path(config.getoption("robot_emu_out")),
                                capture_failed=not config.getoption("robot_emu_no_capture"))
        config.stash[_RESULTS_KEY].append(result)
        for kind, path in result.artifacts.items():
            self.user_properties.append((f"robot_emu_{kind}", str(path)))
        if result.error is not None:
            raise _ScenarioFailed(result.error)
        if not result.passed:
            lines = [m.line() for m in result.failures]
            if "mcap" in result.artifacts:
                lines.append(f"capture of the run: {result.artifacts['mcap']}")
            raise _ScenarioFailed("\n".join(lines))

    def repr_failure(self, excinfo, style=None):
        if isinstance(excinfo.value, _ScenarioFailed):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style)

    def reportinfo(self):
        line = self.spec.line_of("expect")
        return self.path, None if line is None else line - 1, f"scenario: {self.name}"


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    results = config.stash.get(_RESULTS_KEY, [])
    if results:
        from robot_emu.harness import results_table
        terminalreporter.section("robot-emu scenarios")
        terminalreporter.write_line(results_table(results))
        terminalreporter.write_line(f"records in {config.getoption('robot_emu_out')}/")
