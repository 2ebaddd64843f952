"""`robot-emu test`: run test scenario files and say pass or fail.

Parses and prints only; the engine is robot_emu.harness.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from robot_emu.bus_setup import BUS_SETUP_OPTIONS, option_name, setup_from
from robot_emu.commands import HelpFormatter

EXIT_PASSED, EXIT_FAILED = 0, 1


def add_parser(subparsers) -> None:
    from robot_emu.harness import CRITERIA, FAULT_KINDS
    p = subparsers.add_parser(
        "test", help="run test scenarios (YAML) against the emulated robot and judge them",
        description="Run test scenario files (or every one in a directory) on the nine nodes "
                    "in this process, several at a time, and judge each by its criteria. "
                    "Prints a line per run and a results table; writes JUnit XML, and per "
                    "run a JSON record, a PNG and (failed runs) the MCAP capture. Exit status "
                    "0: all passed, 1: some failed, 2: bad input. docs/harness.md describes "
                    "the file format.",
        epilog="criteria: " + ", ".join(CRITERIA) + ". faults: " + ", ".join(FAULT_KINDS)
               + ". Example: robot-emu test examples/scenarios/ --junit results.xml",
        formatter_class=HelpFormatter)
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="test scenario files, or directories searched for them (YAML files "
                        "with an 'expect:' section)")
    p.add_argument("--out", metavar="DIR", default="test-results",
                   help="per-run records, PNGs and captures go here, one folder a scenario")
    p.add_argument("--junit", metavar="FILE",
                   help="JUnit XML of the results (default: DIR/junit.xml)")
    p.add_argument("--jobs", "-j", type=int, metavar="N",
                   help="runs at a time (default: one a CPU)")
    p.add_argument("--no-capture", action="store_true",
                   help="do not write the MCAP capture of failed runs")
    p.add_argument("--quiet", "-q", action="store_true", help="no line per run")
    p.add_argument("--write-prepared", metavar="FILE",
                   help="validate every file (gains, model extrema) and write what that "
                        "computed to FILE, then exit: for a slow target (a QEMU guest, a "
                        "small board's CPU), prepare on a fast host with the same arguments")
    p.add_argument("--prepared", metavar="FILE",
                   help="start from what --write-prepared wrote (same robot-emu version)")
    bus = p.add_argument_group(
        "bus", "replace each file's setup: run the nodes as processes on a real bus, with "
               "some joints your own (such runs take no faults but error frames)")
    for key, kind, metavar, text in BUS_SETUP_OPTIONS:
        bus.add_argument(option_name(key), type=kind, metavar=metavar,
                         help=f"{text} (setup.{key})")
    bus.add_argument("--pacing", metavar="PACING",
                     help="lockstep or realtime (setup.pacing)")
    bus.add_argument("--timeout-ms", type=float, metavar="MS",
                     help="node timeout (setup.timeout_ms)")
    p.set_defaults(run=run)


def setup_overrides(args) -> dict:
    """The command line's setup keys, as a scenario file writes them."""
    keys = [key for key, *_ in BUS_SETUP_OPTIONS] + ["pacing", "timeout_ms"]
    return setup_from({key: getattr(args, key) for key in keys})


def run(args) -> int:
    from robot_emu.config import ConfigError
    from robot_emu.harness import collect, junit_xml, results_table, run_all
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: expected at least 1")
    from robot_emu.harness.run import load_prepared, write_prepared
    if args.prepared:
        load_prepared(args.prepared)
    specs = collect(args.paths, setup_overrides(args))
    if args.write_prepared:
        write_prepared(args.write_prepared)
        print(f"prepared {len(specs)} test scenario{'s' if len(specs) != 1 else ''}: "
              f"{args.write_prepared}", file=sys.stderr)
        return EXIT_PASSED
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    if not args.quiet:
        print(f"running {len(specs)} test scenario{'s' if len(specs) != 1 else ''}",
              file=sys.stderr, flush=True)

    def line(r) -> None:
        if args.quiet:
            return
        if r.error is not None:
            verdict = f"ERROR {r.error}"
        elif r.passed:
            verdict = f"pass  ({len(r.measurements)} criteria)"
        else:
            verdict = f"FAIL  {r.failures[0].line()[6:]}"
            if len(r.failures) > 1:
                verdict += f" (+{len(r.failures) - 1} more)"
        print(f"{r.spec.name}: {verdict}  [{r.wall_s:.1f} s]", file=sys.stderr, flush=True)

    results = run_all(specs, out, args.jobs, on_result=line, capture_failed=not args.no_capture)
    junit = Path(args.junit) if args.junit else out / "junit.xml"
    junit.write_text(junit_xml(results))
    print(results_table(results))
    failed = [r for r in results if not r.passed]
    print(f"\n{len(results) - len(failed)} of {len(results)} passed in "
          f"{time.perf_counter() - started:.1f} s; JUnit XML {junit}, records in {out}/")
    for r in failed:
        if "mcap" in r.artifacts:
            print(f"  {r.spec.name}: capture {r.artifacts['mcap']}")
    if any(r.error is not None for r in results):
        return 2
    return EXIT_FAILED if failed else EXIT_PASSED
