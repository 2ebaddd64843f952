"""Shared test helpers.

``require(condition, reason)`` skips a test whose environment is missing, but
in CI (CI=true) it fails instead, so nothing passes in CI by skipping.
"""
import os

import pytest

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require(condition: bool, reason: str) -> None:
    if condition:
        return
    if IN_CI:
        pytest.fail(f"environment missing in CI (CI=true): {reason}")
    pytest.skip(reason)


# Every signal of a closed-loop Trace that two runs of one scenario must share
# bit for bit (robot_emu.closed_loop.TRACE_SIGNALS without gain_index, which the
# bus nodes do not record).
TRACE_COMPARED = ("q2d_rad", "gravity_nm", "q1_meas_rad", "q2_meas_rad", "tau_meas_nm",
                  "tau_m_nm", "q1_rad", "q2_rad", "q1_dot_rad_per_s", "q2_dot_rad_per_s",
                  "q1d_rad", "q1_dot_est_rad_per_s", "tau_dot_est_nm_per_s", "flags")


def assert_traces_identical(a, b, what: str = "") -> None:
    """Two Traces equal bit for bit (NaN where both are NaN); names the first difference."""
    import numpy as np
    prefix = f"{what}: " if what else ""
    assert a.n_cycles == b.n_cycles, f"{prefix}{a.n_cycles} against {b.n_cycles} cycles"
    for name in TRACE_COMPARED:
        x, y = a[name], b[name]
        same = x == y
        if x.dtype.kind == "f":
            same |= np.isnan(x) & np.isnan(y)
        if not same.all():
            cycle, axis = np.argwhere(~same)[0]
            raise AssertionError(f"{prefix}{name} differs first at cycle {cycle}, axis {axis + 1}: "
                                 f"{x[cycle, axis]!r} against {y[cycle, axis]!r}")


def limit_move_speed(doc: dict, fraction: float = 0.8) -> dict:
    """Shrink a scenario document's moves so no set-point is faster than ``fraction`` of
    its axis's peak velocity: the joint DSPs refuse faster ones over the bus.  Short test
    moves keep their timing and move less.  Returns ``doc``."""
    import math
    from robot_model import RobotModel
    v_max = [d.max_velocity_rad_per_s for d in RobotModel.default().drives]
    current = list(doc["initial_q2_deg"])
    for move in sorted(doc["moves"], key=lambda m: m["start_s"]):
        rate = 15 / 8 if move["kind"] == "quintic" else 1.0
        targets = move["target_deg"]
        if not isinstance(targets, list):
            targets = [targets] * len(move["axes"])
        shrunk = []
        for axis, target in zip(move["axes"], targets):
            start = current[axis - 1]
            most_deg = math.degrees(fraction * v_max[axis - 1] * move["duration_s"] / rate)
            step = max(-most_deg, min(most_deg, target - start))
            shrunk.append(start + step)
            current[axis - 1] = start + step
        move["target_deg"] = shrunk
    return doc


def short_run(duration_s: float, move_start_s: float | None = None,
              move_duration_s: float | None = None, *, move_by_deg: float | None = None,
              limit_speed: bool = True, **run_fields):
    """A RunConfig(**run_fields) whose default move is cut short: the run lasts
    ``duration_s``, the move starts and lasts as given (or moves every axis by
    ``move_by_deg``), at speeds every joint DSP accepts over the bus.  Without
    feed-forward (the paper's set-point law): moves this short at the joints' peak
    velocity need more torque than the motors give, which feed-forward would send."""
    from dataclasses import replace
    from robot_bus.protocol import N_AXES
    from robot_emu.config import parse_scenario
    from robot_emu.wiring import RunConfig
    cfg = RunConfig(**run_fields)
    doc = cfg.scenario.to_doc()
    doc["duration_s"] = duration_s
    doc["feedforward"] = False
    move = doc["moves"][0]
    if move_start_s is not None:
        move["start_s"] = move_start_s
    if move_duration_s is not None:
        move["duration_s"] = move_duration_s
    if move_by_deg is not None:
        move["target_deg"] = [q + move_by_deg for q in doc["initial_q2_deg"]]
    if limit_speed:
        limit_move_speed(doc)
    return replace(cfg, scenario=parse_scenario(doc, N_AXES, "test scenario"))


def with_scenario(cfg, **changes):
    """``cfg`` with its scenario's fields replaced (RunConfig and Scenario are frozen)."""
    from dataclasses import replace
    return replace(cfg, scenario=replace(cfg.scenario, **changes))


def random_udp_port() -> int:
    """An even UDP port for a test's robot bus (the plant bus takes the next one)."""
    import random
    import time
    return random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000, 2)


def processes_mentioning(text: str) -> list[int]:
    """PIDs whose command line contains ``text`` (a test's tmp path: its children)."""
    from pathlib import Path
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids
