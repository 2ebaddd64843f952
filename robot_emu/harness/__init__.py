"""The hardware-in-the-loop harness: test scenarios with criteria, run and judged.

``collect`` finds test scenario files, ``run_all`` runs them (in parallel, each
in its own process: in-process runs share no bus) and leaves, per run, a JSON
record, a PNG and, for a failed run, its MCAP capture; ``report`` writes the
results table and JUnit XML.  `robot-emu test` and the pytest plugin
(``robot_emu.pytest_plugin``) are its two fronts.
"""
from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable, Iterable, Sequence

from robot_emu.config import read_text
from robot_emu.errors import ConfigError

from .criteria import CRITERIA, Measurement
from .report import junit_xml, results_table, slug, write_plot, write_record
from .run import RunResult, cache_snapshot, capture_run, check_spec, run_spec, seed_caches
from .spec import FAULT_KINDS, TestSpec, load_spec

SCENARIO_SUFFIXES = (".yaml", ".yml")

__all__ = ["CRITERIA", "FAULT_KINDS", "Measurement", "RunResult", "TestSpec", "collect",
           "is_test_scenario", "junit_xml", "load_spec", "results_table", "run_all",
           "run_and_record", "run_spec"]


def is_test_scenario(path: Path) -> bool:
    """A YAML file with a top-level ``expect:`` (the criteria): a test scenario.  Other
    YAML files in a directory (gains, drives) are left alone."""
    if path.suffix not in SCENARIO_SUFFIXES or not path.is_file():
        return False
    try:
        text = read_text(path, "test scenario")
    except ConfigError:
        return False
    return any(line.startswith("expect:") for line in text.splitlines())


def collect(paths: Iterable[str | Path], setup: dict | None = None) -> list[TestSpec]:
    """The test scenarios named (files) or found (directories, recursively, sorted),
    all parsed before anything runs: ConfigError for the first bad one.  ``setup``:
    keys that replace each file's own (a bus, external nodes, pacing)."""
    specs, files = [], []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            found = sorted(f for f in path.rglob("*") if is_test_scenario(f))
            if not found:
                raise ConfigError(f"{path}: no test scenarios (YAML files with an 'expect:' "
                                  f"section) in this directory")
            files += found
        elif path.exists():
            files.append(path)
        else:
            raise ConfigError(f"{path}: no such file or directory; expected test scenario "
                              "files (YAML) or directories of them")
    seen = {}
    for f in files:
        spec = load_spec(f, setup)
        if slug(spec.name) in seen:
            raise ConfigError(f"{f}: the name {spec.name!r} files its results where "
                              f"{seen[slug(spec.name)]}'s go ({slug(spec.name)}/); expected one "
                              f"name a scenario")
        seen[slug(spec.name)] = f
        check_spec(spec)
        specs.append(spec)
    return specs


def run_and_record(spec: TestSpec, out_dir: Path | None, capture_failed: bool = True) -> RunResult:
    """Run one scenario and write its record, PNG and (failed) MCAP under
    ``out_dir/<name>/``."""
    here = None if out_dir is None else Path(out_dir) / slug(spec.name)
    if here is not None:
        here.mkdir(parents=True, exist_ok=True)
    result = run_spec(spec, here, capture=capture_failed)
    if here is None:
        return result
    png = write_plot(result, here / "trace.png")
    if png is not None:
        result.artifacts["png"] = png
    if capture_failed and not result.passed and result.error is None:
        mcap = capture_run(result, here / "capture.mcap")
        if mcap is not None:
            result.artifacts["mcap"] = mcap
    result.artifacts["json"] = here / "record.json"
    write_record(result, here / "record.json")
    return result


def run_all(specs: Sequence[TestSpec], out_dir: Path | None = None, jobs: int | None = None,
            on_result: Callable[[RunResult], None] | None = None,
            capture_failed: bool = True) -> list[RunResult]:
    """Every scenario, ``jobs`` at a time (default: one a CPU); results in ``specs``'
    order, ``on_result`` called as each one finishes."""
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(specs)))
    results: dict[int, RunResult] = {}
    if jobs == 1:
        for i, spec in enumerate(specs):
            results[i] = run_and_record(spec, out_dir, capture_failed)
            if on_result:
                on_result(results[i])
    else:
        # spawn: a fresh interpreter a worker (no forked locks, no inherited BLAS threads)
        # the workers start from what collect() computed (validated gains, model extrema)
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=seed_caches, initargs=(cache_snapshot(),)) as pool:
            futures = {pool.submit(run_and_record, spec, out_dir, capture_failed): i
                       for i, spec in enumerate(specs)}
            for future in as_completed(futures):
                i = futures[future]
                results[i] = future.result()
                if on_result:
                    on_result(results[i])
    return [results[i] for i in range(len(specs))]
