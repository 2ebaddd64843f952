"""What a test scenario expects, and how each expectation is measured.

A criterion is a key of a test scenario's ``expect`` mapping.  The per-axis
ones take a number (the limit on every axis) or ``{limit: x, axes: [..]}``;
the others take what their row below says.  Every criterion yields one
``Measurement`` per axis or node it looks at: what was measured, the limit
and the verdict, so a failure names axis, measured value and limit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from robot_bus import protocol as p
from robot_bus.frames import JOINT_NODE_IDS, NODE_NAMES, node_name


@dataclass(frozen=True)
class Criterion:
    name: str
    limit: Any                       # a number, or what the criterion expects
    axes: tuple[int, ...] | None = None    # 1-based; None: every axis


@dataclass(frozen=True)
class Measurement:
    criterion: str
    subject: str                     # "axis 3", "joint-4", "run"
    measured: Any
    limit: str                       # the limit as text, with its unit or relation
    passed: bool
    unit: str = ""
    detail: str = ""                 # where (cycle, time), for a failure

    @property
    def measured_text(self) -> str:
        if isinstance(self.measured, float):
            return "never" if math.isinf(self.measured) else f"{self.measured:.6g}"
        return str(self.measured)

    def line(self) -> str:
        verdict = "pass" if self.passed else "FAIL"
        unit = f" {self.unit}" if self.unit else ""
        detail = f" ({self.detail})" if self.detail else ""
        return (f"{verdict}: {self.criterion} of {self.subject}: measured "
                f"{self.measured_text}{unit}, limit {self.limit}{detail}")

    def to_dict(self) -> dict:
        m = self.measured
        return {"criterion": self.criterion, "subject": self.subject,
                "measured": None if isinstance(m, float) and not math.isfinite(m) else m,
                "measured_text": self.measured_text, "limit": self.limit, "unit": self.unit,
                "passed": self.passed, "detail": self.detail}


# --- the measured run, as the criteria see it ---------------------------------------------

@dataclass
class Outcome:
    """What one run left: its merged trace, the per-axis summary, the nodes' reports,
    their final states and EMCYs."""

    trace: Any                       # robot_emu.closed_loop.Trace
    summary: list                    # [AxisSummary]
    reports: dict                    # node name -> report
    states: dict                     # node name -> final state name
    emcys: list                      # [(node name, EmcyCode name, detail)]
    cycles_expected: int
    link_q2: Any = None              # (cycles, q2 rad) the plant recorded: every cycle it ran
    deviation_rad: Any = None        # per axis: largest |q2 - q2 of the run without faults|


# --- per-axis criteria ----------------------------------------------------------------------

def _axes(criterion: Criterion) -> tuple[int, ...]:
    return criterion.axes or JOINT_NODE_IDS


def _per_axis(value_of: Callable[[Outcome, int], tuple[float, str]], unit: str,
              absolute: bool = False):
    def evaluate(c: Criterion, o: Outcome) -> list[Measurement]:
        out = []
        for axis in _axes(c):
            value, detail = value_of(o, axis)
            shown = abs(value) if absolute else value
            out.append(Measurement(c.name, f"axis {axis}", float(value), f"<= {c.limit:g}",
                                   bool(shown <= c.limit), unit, "" if shown <= c.limit
                                   else detail))
        return out
    return evaluate


def _at_max(o: Outcome, values: np.ndarray) -> str:
    k = int(np.nanargmax(values))
    return f"worst at t = {o.trace.t_s[k]:.3f} s"


def _tracking(o: Outcome, axis: int):
    err = np.abs(o.trace["q2d_rad"][:, axis - 1] - o.trace["q2_rad"][:, axis - 1])
    if err.size == 0:
        return math.inf, "no cycle recorded"
    return float(np.nanmax(err)), _at_max(o, err)


def _deviation(o: Outcome, axis: int):
    if o.deviation_rad is None:          # a caller that made no reference run
        raise ValueError("max_deviation_rad needs the run without its faults, which was not made")
    return float(o.deviation_rad[axis - 1]), "from the same run without its faults"


def _motor_torque(o: Outcome, axis: int):
    tau = np.abs(o.trace["tau_m_nm"][:, axis - 1])
    if tau.size == 0:
        return math.inf, "no cycle recorded"
    return float(np.nanmax(tau)), _at_max(o, tau)


def _summary_value(field: str, why: str):
    def value_of(o: Outcome, axis: int):
        row = o.summary[axis - 1]
        return getattr(row, field), why
    return value_of


# --- run criteria ---------------------------------------------------------------------------

def _success_rate(c: Criterion, o: Outcome) -> list[Measurement]:
    out = []
    for axis in _axes(c):
        name = node_name(axis)
        rate = o.reports.get(name, {}).get("success_rate")
        value = float("nan") if rate is None else float(rate)
        ok = rate is not None and value >= c.limit
        out.append(Measurement(c.name, name, value, f">= {c.limit:g}", ok, "",
                               "" if ok else "cycles on time with the law running"))
    return out


def _cycle_latency(c: Criterion, o: Outcome) -> list[Measurement]:
    """From SYNC(k) leaving the robot controller to the last STATUS(k) reaching it, over
    the cycles that came complete; the limit holds for the given percentile."""
    limit, percentile = c.limit
    values = o.reports.get("robot-controller", {}).get("cycle_latency_us") or []
    shown = f"<= {limit:g} us" + ("" if percentile == 100 else f" at p{percentile:g}")
    if not values:
        return [Measurement(c.name, "run", float("nan"), shown, False, "us",
                            "no cycle came complete")]
    a = np.asarray(values, dtype=float)
    measured = float(np.percentile(a, percentile))
    ok = measured <= limit
    return [Measurement(c.name, "run", measured, shown, ok, "us",
                        "" if ok else f"{a.size} complete cycles, the slowest {a.max():.0f} us")]


def _emcy(c: Criterion, o: Outcome) -> list[Measurement]:
    seen = sorted({(node, code) for node, code, _detail in o.emcys})
    shown = ", ".join(f"{node} {code}" for node, code in seen) or "none"
    if c.limit == "none":
        return [Measurement(c.name, "run", shown, "none", not seen)]
    expected = sorted(set(c.limit))
    missing = [e for e in expected if e not in seen]
    extra = [s for s in seen if s not in expected]
    detail = "; ".join(part for part in (
        f"missing {', '.join(f'{n} {k}' for n, k in missing)}" if missing else "",
        f"not expected {', '.join(f'{n} {k}' for n, k in extra)}" if extra else "") if part)
    return [Measurement(c.name, "run", shown,
                        ", ".join(f"{n} {k}" for n, k in expected), not missing and not extra,
                        "", detail)]


def _final_state(c: Criterion, o: Outcome) -> list[Measurement]:
    expected = dict(c.limit)
    others = expected.pop("joints", None)
    if others is not None:
        for axis in JOINT_NODE_IDS:
            expected.setdefault(node_name(axis), others)
    out = []
    for name, want in expected.items():
        got = o.states.get(name, "gone")
        allowed = want if isinstance(want, tuple) else (want,)
        out.append(Measurement(c.name, name, got, " or ".join(allowed), got in allowed))
    return out


def _run_completes(c: Criterion, o: Outcome) -> list[Measurement]:
    ctrl = o.reports.get(node_name(p.CONTROLLER_NODE_ID), {})
    sent = ctrl.get("cycles_sent")
    codes = {n: r.get("exit_code") for n, r in o.reports.items()}
    completed = sent == o.cycles_expected and all(code == 0 for code in codes.values())
    stopped = ", ".join(f"{n} exit {v}" for n, v in codes.items() if v != 0)
    measured = "completed" if completed else f"stopped after {sent} cycles" + (
        f" ({stopped})" if stopped else "")
    want = "completed" if c.limit else "stopped"
    detail = "" if completed == c.limit else (ctrl.get("failure") or "")
    return [Measurement(c.name, "run", measured, want, completed == c.limit, "", detail)]


def _controller_blames(c: Criterion, o: Outcome) -> list[Measurement]:
    failure = o.reports.get(node_name(p.CONTROLLER_NODE_ID), {}).get("failure") or ""
    shown = failure or "nothing"
    if c.limit == "nothing":
        return [Measurement(c.name, "robot-controller", shown, "nothing", not failure)]
    return [Measurement(c.name, "robot-controller", shown, f"names {c.limit!r}",
                        c.limit in failure)]


# name -> (evaluator, unit, what the value in expect is)
CRITERIA: dict[str, tuple[Callable, str, str]] = {
    "max_tracking_error_rad": (_per_axis(_tracking, "rad"), "rad",
                               "largest |q2d - q2| over the run"),
    "settling_time_s": (_per_axis(_summary_value("settling_time_s", "never within 2 % of "
                                                 "the move"), "s"), "s",
                        "from the last move's start until q2 stays within 2 % of the move"),
    "overshoot_percent": (_per_axis(_summary_value("overshoot_percent", "beyond the target"),
                                    "%"), "%", "beyond the target, in % of the move"),
    "steady_state_error_rad": (_per_axis(_summary_value("steady_state_error_rad",
                                                        "mean over the last 10 % of the run"),
                                         "rad", absolute=True), "rad",
                               "|mean q2d - q2| over the last 10 % of the run"),
    "max_motor_torque_nm": (_per_axis(_motor_torque, "N m"), "N m", "largest |tau_m|"),
    "max_deviation_rad": (_per_axis(_deviation, "rad"), "rad",
                          "largest |q2 - q2 of the same run without its faults|"),
    "success_rate": (_success_rate, "", "a joint's cycles on time with the law running, "
                                         "at least"),
    "cycle_latency_us": (_cycle_latency, "us", "from SYNC(k) sent to the last STATUS(k) "
                                               "received by the robot controller, at most "
                                               "(the largest, or {limit, percentile})"),
    "emcy": (_emcy, "", "none, or the list of {node, code} that must come and no other "
                        "(node 'joints': every joint)"),
    "final_state": (_final_state, "", "{node: state}; 'joints' stands for every joint "
                                      "not named"),
    "run_completes": (_run_completes, "", "true: every node ran to the end with exit 0; "
                                          "false: the run stopped"),
    "controller_blames": (_controller_blames, "", "text the robot controller's failure must "
                                                  "contain (e.g. joint-4), or nothing"),
}
PER_AXIS = ("max_tracking_error_rad", "settling_time_s", "overshoot_percent",
            "steady_state_error_rad", "max_motor_torque_nm", "max_deviation_rad", "success_rate")
NEEDS_REFERENCE = ("max_deviation_rad",)      # the run is made again without its faults
JOINT_STATES = tuple(s.name for s in p.JointState)


def evaluate(criterion: Criterion, outcome: Outcome) -> list[Measurement]:
    return CRITERIA[criterion.name][0](criterion, outcome)


def _limit(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value < 0:
        raise ValueError(f"{value!r}; expected {what}")
    return float(value)


def parse_criterion(name: str, value) -> Criterion:
    """A criterion from its ``expect`` entry; ValueError saying what is allowed."""
    unit = CRITERIA[name][1]
    if name in PER_AXIS:
        what = (f"a limit >= 0{f' in {unit}' if unit else ''}, or {{limit: x, axes: [1, ..]}}")
        axes = None
        if isinstance(value, dict):
            unknown = sorted(set(value) - {"limit", "axes"}, key=str)
            if unknown or "limit" not in value:
                raise ValueError(f"{value!r}; expected {what}")
            axes = value.get("axes")
            if isinstance(axes, int) and not isinstance(axes, bool):
                axes = [axes]
            if not isinstance(axes, list) or not axes or any(
                    type(a) is not int or a not in JOINT_NODE_IDS for a in axes):
                raise ValueError(f"axes = {axes!r}; expected a list of axes 1..{len(JOINT_NODE_IDS)}")
            value = value["limit"]
            axes = tuple(axes)
        limit = _limit(value, what)
        if name == "success_rate" and limit > 1:
            raise ValueError(f"{value!r}; expected a fraction 0..1")
        return Criterion(name, limit, axes)
    if name == "cycle_latency_us":
        what = "a limit >= 0 in us, or {limit: x, percentile: 99.9}"
        percentile = 100.0
        if isinstance(value, dict):
            if set(value) - {"limit", "percentile"} or "limit" not in value:
                raise ValueError(f"{value!r}; expected {what}")
            percentile = value.get("percentile", 100.0)
            if isinstance(percentile, bool) or not isinstance(percentile, (int, float)) \
                    or not 0 < percentile <= 100:
                raise ValueError(f"percentile = {percentile!r}; expected 0 < p <= 100")
            value = value["limit"]
        return Criterion(name, (_limit(value, what), float(percentile)))
    if name == "emcy":
        if value == "none" or value == []:
            return Criterion(name, "none")
        if not isinstance(value, list):
            raise ValueError(f"{value!r}; expected none or a list of {{node: joint-4, code: "
                             f"COMMUNICATION_TIMEOUT}}")
        pairs = []
        for entry in value:
            if not isinstance(entry, dict) or set(entry) != {"node", "code"}:
                raise ValueError(f"{entry!r}; expected {{node: <name>, code: <EmcyCode name>}}")
            if not isinstance(entry["node"], str) or not isinstance(entry["code"], str):
                raise ValueError(f"{entry!r}; expected {{node: <name>, code: <EmcyCode name>}} "
                                 "as text")
            if entry["node"] not in NODE_NAMES and entry["node"] != "joints":
                raise ValueError(f"node {entry['node']!r}; expected one of {', '.join(NODE_NAMES)}"
                                 f" or joints (every joint)")
            if entry["code"] not in p.EmcyCode.__members__:
                raise ValueError(f"code {entry['code']!r}; expected one of "
                                 f"{', '.join(p.EmcyCode.__members__)}")
            nodes = ([node_name(a) for a in JOINT_NODE_IDS] if entry["node"] == "joints"
                     else [entry["node"]])
            pairs += [(node, entry["code"]) for node in nodes]
        return Criterion(name, tuple(pairs))
    if name == "final_state":
        if not isinstance(value, dict) or not value:
            raise ValueError(f"{value!r}; expected {{node: state}} such as {{joint-4: BRAKED, "
                             f"joints: HOLD}}")
        states = {}
        for node, state in value.items():
            joints = [node_name(a) for a in JOINT_NODE_IDS]
            if node != "joints" and node not in joints:
                raise ValueError(f"{node!r}; expected a joint ({', '.join(joints)}) or 'joints'")
            allowed = state if isinstance(state, list) else [state]
            if not allowed:
                raise ValueError(f"{node}: []; expected a state or a list of states")
            for s in allowed:
                if not isinstance(s, str) or s not in JOINT_STATES:
                    raise ValueError(f"{node}: {s!r}; expected one of {', '.join(JOINT_STATES)} "
                                     f"(or a list of them)")
            states[node] = tuple(allowed) if len(allowed) > 1 else allowed[0]
        return Criterion(name, tuple(states.items()))
    if name == "run_completes":
        if not isinstance(value, bool):
            raise ValueError(f"{value!r}; expected true or false")
        return Criterion(name, value)
    if name == "controller_blames":
        if not isinstance(value, str) or not value:
            raise ValueError(f"{value!r}; expected text (e.g. joint-4) or nothing")
        return Criterion(name, value)
    raise ValueError(f"unknown criterion {name!r}")      # CRITERIA and this function disagree
