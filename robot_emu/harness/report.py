"""What a harness run leaves: a results table, JUnit XML, a JSON record and a PNG per run."""
from __future__ import annotations

import json
import platform
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from .run import RunResult

RECORD_VERSION = 1


def slug(name: str) -> str:
    """A folder name for a scenario name (never '.', '..' or empty)."""
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_.")
    return s or "scenario"


def results_table(results: Sequence[RunResult]) -> str:
    """scenario, criterion, subject, measured, limit, verdict: one row a measurement."""
    rows = [("scenario", "criterion", "of", "measured", "limit", "verdict")]
    for r in results:
        if r.error is not None:
            rows.append((r.spec.name, "(run)", "-", "error", "-", "ERROR"))
            continue
        for m in r.measurements:
            unit = f" {m.unit}" if m.unit else ""
            rows.append((r.spec.name, m.criterion, m.subject, m.measured_text + unit,
                         m.limit + unit, "pass" if m.passed else "FAIL"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    out = {"python": platform.python_version()}
    for dist in ("robot-emu", "python-can", "numpy", "pin", "mcap"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = None
    return out


def run_record(r: RunResult) -> dict:
    """Every measurement with its limit, the configuration and the versions."""
    out = {"version": RECORD_VERSION, "scenario": r.spec.name,
           "file": None if r.spec.path is None else str(r.spec.path),
           "passed": r.passed, "error": r.error, "wall_s": round(r.wall_s, 3),
           "pacing": r.spec.pacing, "faults": [f.describe() for f in r.spec.faults],
           "measurements": [m.to_dict() for m in r.measurements],
           "run_config": None if r.config is None else r.config.to_doc(),
           "versions": versions(), "artifacts": {k: str(v) for k, v in r.artifacts.items()}}
    if r.outcome is not None:
        out["exit_codes"] = {n: rep.get("exit_code") for n, rep in r.outcome.reports.items()}
        out["rejected_by_reason"] = {n: rep.get("rejected_by_reason", {})
                                     for n, rep in r.outcome.reports.items()}
        out["final_states"] = r.outcome.states
        out["emcy"] = [{"node": n, "code": c, "detail": d} for n, c, d in r.outcome.emcys]
    return out


def write_record(r: RunResult, path: Path) -> Path:
    path.write_text(json.dumps(run_record(r), indent=1) + "\n")
    return path


def write_plot(r: RunResult, path: Path) -> Path | None:
    if r.outcome is None or r.outcome.trace.n_cycles == 0:
        return None
    from robot_emu.plots import plot_trace
    verdict = "passed" if r.passed else f"FAILED ({len(r.failures)} criteria)"
    return plot_trace(r.outcome.trace, path, title=f"{r.spec.name}: {verdict}")


@dataclass(frozen=True)
class JUnitCase:
    classname: str
    name: str
    time_s: float = 0.0
    failure: str | None = None        # the <failure> message (None: passed)
    failure_text: str = ""
    error: str | None = None          # the case could not be run
    out: str = ""


def junit_document(suite: str, cases: Sequence[JUnitCase]) -> str:
    """JUnit XML as pytest's --junitxml writes it (which CI tools read): one testsuite."""
    root = ET.Element("testsuites")
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(cases)),
                       failures=str(sum(1 for c in cases
                                        if c.error is None and c.failure is not None)),
                       errors=str(sum(1 for c in cases if c.error is not None)), skipped="0",
                       time=f"{sum(c.time_s for c in cases):.3f}")
    for c in cases:
        tc = ET.SubElement(ts, "testcase", classname=c.classname, name=c.name,
                           time=f"{c.time_s:.3f}")
        if c.error is not None:
            ET.SubElement(tc, "error", message=c.error).text = c.error
        elif c.failure is not None:
            ET.SubElement(tc, "failure", message=c.failure).text = c.failure_text
        if c.out:
            ET.SubElement(tc, "system-out").text = c.out
    ET.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def junit_xml(results: Sequence[RunResult], suite: str = "robot-emu") -> str:
    """One testcase a scenario; each failed criterion a <failure> line."""
    cases = []
    for r in results:
        lines = [m.line() for m in r.failures]
        failed = r.error is None and bool(lines)
        cases.append(JUnitCase(
            "scenarios" if r.spec.path is None else
            ".".join(Path(r.spec.path).with_suffix("").parts[-2:]),
            r.spec.name, r.wall_s, lines[0] if failed else None,
            "\n".join(lines) if failed else "", r.error,
            "\n".join(m.line() for m in r.measurements)))
    return junit_document(suite, cases)
