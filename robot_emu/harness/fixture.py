"""The emulated robot as a pytest fixture (``robot``, from robot_emu.pytest_plugin).

A test states the run step by step, then runs it and asserts on the result:

    def test_axis_2_settles(robot):
        robot.wait(0.05).move(axes=[2], by_deg=5, duration_s=0.3).wait(0.25)
        run = robot.run()                      # 0.6 s: to where the last step ended
        run.expect(settling_time_s={"limit": 0.5, "axes": [2]}, emcy="none")
        assert run.trace["q2_rad"][-1, 1] > run.trace["q2_rad"][0, 1]

Everything goes through the same validation as a scenario file (one clear error
for a bad value), and ``expect`` through the same criteria, so a failure names
axis, measured value and limit.
"""
from __future__ import annotations

import math
from typing import Any

from .criteria import CRITERIA, NEEDS_REFERENCE, Measurement, evaluate, parse_criterion
from .run import RunResult, run_spec
from .spec import FAULT_KINDS, parse_spec_doc

HOME_DEG = (0.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0)      # the shipped arm's default start


class RobotRun:
    """One finished run: the trace as arrays, the nodes' reports, ``expect``."""

    def __init__(self, result: RunResult):
        self.result = result
        self._with_reference = False
        outcome = result.outcome
        self.trace = outcome.trace
        self.reports = outcome.reports
        self.states = outcome.states
        self.emcys = outcome.emcys

    def measure(self, **criteria) -> list[Measurement]:
        """The measurements of these criteria (keys and values as in a file's expect:)."""
        out = []
        for name, value in criteria.items():
            if name not in CRITERIA:
                raise ValueError(f"{name}: unknown criterion; known: {', '.join(CRITERIA)}")
            if name in NEEDS_REFERENCE and not self._with_reference:
                self._add_reference()
            out += evaluate(parse_criterion(name, value), self.result.outcome)
        return out

    def _add_reference(self) -> None:
        """The same run without its faults, for max_deviation_rad (made once, on demand)."""
        from .run import _reference, deviation_rad, link_positions, prepared
        reference = _reference(prepared(self.result.config))
        outcome = self.result.outcome
        outcome.deviation_rad = deviation_rad(outcome.link_q2,
                                              link_positions(reference["plant"].trace))
        self._with_reference = True

    def expect(self, **criteria) -> list[Measurement]:
        """Assert every criterion; the AssertionError lists each failed one."""
        measurements = self.measure(**criteria)
        failed = [m.line() for m in measurements if not m.passed]
        if failed:
            raise AssertionError("\n".join(failed))
        return measurements


class Robot:
    """The run being put together: start, moves, gain changes, faults, pacing."""

    def __init__(self, pacing: str | None = None, setup: dict | None = None):
        """``setup``: keys of a scenario file's setup (interface, channel, port,
        external, ...): with an interface the nodes run as processes on that bus."""
        self.initial_deg = list(HOME_DEG)
        self.moves: list[dict] = []
        self.gain_changes: list[dict] = []
        self.commands: list[dict] = []
        self.faults: list[dict] = []
        self.pacing = pacing
        self.setup = dict(setup or {})
        self.options: dict[str, Any] = {}
        self.now_s = 0.0        # where a step without at_s starts: the end of the last one

    def _at(self, at_s: float | None) -> float:
        return self.now_s if at_s is None else float(at_s)

    def start_at(self, degrees) -> "Robot":
        self.initial_deg = [float(d) for d in degrees]
        return self

    def _position_after(self, axis: int) -> float:
        deg = self.initial_deg[axis - 1]
        for m in self.moves:
            if axis in m["axes"]:
                deg = m["target_deg"][m["axes"].index(axis)]
        return deg

    def move(self, axes, *, to_deg=None, by_deg=None, at_s: float | None = None,
             duration_s: float = 0.5, kind: str = "quintic") -> "Robot":
        """A move of ``axes`` (1-based) to ``to_deg`` or by ``by_deg`` (one value or one
        per axis), starting ``at_s`` (default: where the last step ended)."""
        at_s = self._at(at_s)
        axes = [axes] if isinstance(axes, int) else list(axes)
        if (to_deg is None) == (by_deg is None):
            raise ValueError("move: give to_deg or by_deg (one of them)")
        values = to_deg if to_deg is not None else by_deg
        values = [values] * len(axes) if isinstance(values, (int, float)) else list(values)
        if by_deg is not None:
            values = [self._position_after(a) + v for a, v in zip(axes, values)]
        self.moves.append({"kind": kind, "axes": axes, "target_deg": values, "start_s": at_s,
                           "duration_s": duration_s})
        self.now_s = max(self.now_s, at_s + duration_s)
        return self

    def hold(self, axes, *, at_s: float | None = None, duration_s: float = 0.0) -> "Robot":
        """Keep ``axes`` where they are from ``at_s`` (a move to the present target)."""
        axes = [axes] if isinstance(axes, int) else list(axes)
        return self.move(axes, to_deg=[self._position_after(a) for a in axes], at_s=at_s,
                         duration_s=duration_s, kind="step" if duration_s == 0 else "quintic")

    def command_mode(self, mode: str, *, at_s: float | None = None) -> "Robot":
        """COMMAND's mode for every joint from ``at_s`` on: 'hold' (latched by the joints)
        or 'track'."""
        self.commands.append({"at_s": self._at(at_s), "mode": mode})
        return self

    def nmt(self, command: str, node: str, *, at_s: float | None = None) -> "Robot":
        """The robot controller sends NMT ``command`` (start, stop, pre_operational) to
        ``node`` (joint-N) at ``at_s``."""
        self.commands.append({"at_s": self._at(at_s), "nmt": command, "node": node})
        return self

    def wait(self, duration_s: float) -> "Robot":
        """Let ``duration_s`` pass before the next step without an at_s."""
        if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s)
                and duration_s >= 0):
            raise ValueError(f"wait: duration_s = {duration_s!r}; expected seconds >= 0")
        self.now_s += float(duration_s)
        return self

    def change_gains(self, axis: int, *, at_s: float | None = None, kp_nm_per_rad: float,
                     kd_nms_per_rad: float, kt_nm_per_rad: float, ks_nms_per_rad: float) -> "Robot":
        """New gains for one axis, uploaded by the robot controller over SDO at ``at_s``
        (default: where the last step ended)."""
        at_s = self._at(at_s)
        self.gain_changes.append({"at_s": at_s, "axis": axis, "kp_nm_per_rad": kp_nm_per_rad,
                                  "kd_nms_per_rad": kd_nms_per_rad,
                                  "kt_nm_per_rad": kt_nm_per_rad, "ks_nms_per_rad": ks_nms_per_rad})
        return self

    def fault(self, **fault) -> "Robot":
        """A fault as in a file's faults: list, e.g. ``fault(kill="joint-4", at_cycle=80)``
        (kinds: kill, stall, drop, delay, duplicate, corrupt, silence; error_frames on
        socketcan)."""
        if not any(k in fault for k in FAULT_KINDS):
            raise ValueError(f"fault: name one of {', '.join(FAULT_KINDS)}")
        if "at_s" not in fault and "at_cycle" not in fault:
            fault["at_s"] = self.now_s          # where the last step ended
        self.faults.append(dict(fault))
        return self

    def set(self, **options) -> "Robot":
        """Scenario options: variant, friction, friction_compensation, sensor_noise, seed."""
        self.options.update(options)
        return self

    def document(self, duration_s: float) -> dict:
        scenario = {"initial_q2_deg": self.initial_deg, "duration_s": duration_s,
                    "moves": self.moves, "gain_changes": self.gain_changes,
                    "commands": self.commands, **self.options}
        doc = {"name": "robot fixture", "scenario": scenario, "faults": self.faults}
        setup = dict(self.setup)
        if self.pacing is not None:
            setup["pacing"] = "realtime" if self.faults else self.pacing
        if setup:
            doc["setup"] = setup
        return doc

    def run(self, duration_s: float | None = None) -> RobotRun:
        """Run it (in this process, or as processes on the setup's interface) and return
        the result; a run that could not be made raises the error that says why.
        ``duration_s`` defaults to where the last step ended (moves and waits)."""
        if duration_s is None:
            duration_s = self.now_s
        if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s)):
            raise ValueError(f"duration_s = {duration_s!r}; expected seconds")
        spec = parse_spec_doc(self.document(float(duration_s)), "robot fixture",
                              criteria_required=False)
        from .run import check_spec
        check_spec(spec)
        result = run_spec(spec)
        if result.error is not None:
            raise RuntimeError(result.error)
        return RobotRun(result)

