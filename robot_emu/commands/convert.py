"""`robot-emu convert IN OUT`: the command line of robot_bus.capture.convert."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from robot_bus.capture import CaptureError
from robot_bus.capture.convert import convert, formats_table, parse_remap
from robot_emu.commands import HelpFormatter, add_frame_selection


def load_run_config(path: str) -> str:
    """A run configuration's JSON, prepared (``derived`` filled) as replay --check needs it."""
    from robot_emu.config import ConfigError
    from robot_emu.wiring import RunConfig, prepare
    try:
        cfg = RunConfig.from_json(Path(path).read_text())
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"--run-config {path}: not a run configuration ({exc}); use a "
                          f"launch's logs/run_config.json") from exc
    if cfg.derived is None:
        cfg = prepare(cfg)
    return cfg.to_json()


# --- the command -----------------------------------------------------------------------

def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "convert", help="convert captures to and from candump .log, .asc, .blf, .trc, .csv, .db",
        description="Convert between an MCAP capture and every file format python-can reads "
                    "and writes (candump -L .log, Vector .asc/.blf, PEAK .trc, .csv, SQLite "
                    ".db), through python-can's own readers and writers; also .mcap to .mcap "
                    "(filter, rename, re-chunk). The suffix names the format. Warns, with "
                    "counts, about everything OUT cannot hold that IN had (see --formats). "
                    "Example: robot-emu convert candump.log run.mcap --remap robot_bus=vcan0 "
                    "--run-config logs/run_config.json",
        formatter_class=HelpFormatter)
    p.add_argument("source", metavar="IN", nargs="?",
                   help="input file (.mcap: also the base name of a rotated set)")
    p.add_argument("target", metavar="OUT", nargs="?", help="output file")
    s = p.add_argument_group("which frames")
    add_frame_selection(s, start_help="from S seconds after IN's first frame (inclusive)",
                        end_help="up to S seconds after IN's first frame (exclusive)")
    s.add_argument("--remap", action="append", metavar="DST=SRC", default=[],
                   help="name IN's channel SRC DST in OUT, canplayer's order <write-if>=<log-if> "
                        "(repeatable or comma separated: robot_bus=vcan0,plant_bus=vcan1; "
                        "channels of .asc/.blf/.trc read as can0, can1 ...)")
    o = p.add_argument_group("output")
    o.add_argument("--run-config", metavar="RUN.json",
                   help="attach this run configuration (a launch's logs/run_config.json) as "
                        "run_config.json to an MCAP OUT, so the capture replays with --check")
    o.add_argument("--no-decode", action="store_true",
                   help="MCAP OUT: raw frames only (no decoded joint states, set-points, "
                        "bus statistics)")
    o.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    o.add_argument("--json", action="store_true",
                   help="the report as one JSON line on stdout instead of the summary")
    o.add_argument("--quiet", action="store_true", help="no progress and no warnings")
    o.add_argument("--formats", action="store_true",
                   help="print what each format keeps, and exit")
    p.set_defaults(run=run)


def run(args) -> int:
    if args.formats:
        print(formats_table())
        return 0
    if not args.source or not args.target:
        raise CaptureError("convert needs IN and OUT (e.g. robot-emu convert run.mcap run.log); "
                           "--formats lists the formats")
    if Path(args.target).exists() and not args.force:
        raise CaptureError(f"OUT {args.target} exists; pass --force to overwrite it")
    run_config_json = load_run_config(args.run_config) if args.run_config else None
    report = convert(
        args.source, args.target, remap=parse_remap(args.remap),
        ids=args.ids, start_s=args.start_s,
        end_s=args.end_s, run_config_json=run_config_json, force=args.force,
        decode=not args.no_decode,
        progress=None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True)))
    if not args.quiet:
        for w in report.warnings():
            print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(report.to_json(), sort_keys=True))
    else:
        print(report.summary())
    return 0
