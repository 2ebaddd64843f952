"""``robot-emu replay --check``: the flags of the check and their run."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from robot_bus import protocol as p
from robot_bus.frames import CONTROLLER_NAME, PLANT_NAME
from robot_bus.transport import bus_config
from robot_emu.config import ConfigError
from robot_emu.wiring import RunConfig

from .engine import DEFAULT_MAX_LISTED, ROLE_ALIASES, check_capture

EXIT_DIFFERENT = 1
EXIT_IDENTICAL = 0

class _ImpliesCheck(argparse.Action):
    """--as and --joint only mean something for a check: giving them asks for one."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.check = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The regression-check flags of `robot-emu replay` (bus flags come from the caller)."""
    g = parser.add_argument_group(
        "regression check",
        "--check plays only the recorded robot controller's frames into live nodes and "
        "compares their answers with the recorded ones, bit for bit (a lockstep capture). "
        "Exit status 0: identical, 1: a difference (the first cycle, frame and field are "
        "named), 2: bad input. Live nodes come from the capture's run_config.json and run "
        "in this process over virtual buses, unless --interface udp_multicast|socketcan "
        "starts them as processes (or --no-launch: yours, already on that bus).")
    g.add_argument("--check", action="store_true",
                   help="regression check instead of a plain replay")
    g.add_argument("--as", dest="as_roles", metavar="ROLES", action=_ImpliesCheck,
                   help="recorded roles to play (implies --check): 'robot-controller' (live "
                        "joints and plant answer; the default) or 'robot-controller,plant' "
                        "(the recorded SENSORS too; live joints only, see --joint)")
    g.add_argument("--joint", type=int, metavar="N", action=_ImpliesCheck,
                   help="one live joint DSP N (1..7) fed with the recorded COMMAND, SDO, NMT "
                        "and SENSORS of axis N; its MOTOR_TORQUE, STATUS and SDO responses are "
                        "compared (implies --check and --as robot-controller,plant)")
    g.add_argument("--run-config", dest="check_run_config", metavar="RUN.json",
                   help="run configuration of the live nodes (default: the capture's "
                        "run_config.json attachment; needed for a capture converted from a "
                        "candump log, which has none)")
    g.add_argument("--no-launch", action="store_true",
                   help="with --interface udp_multicast|socketcan: start no live nodes; "
                        "yours (or hardware) answer on the bus, freshly booted")
    g.add_argument("--answer-timeout-s", type=float, metavar="S",
                   help="how long to wait for the live answers of one step before they count "
                        "as missing (default: the run configuration's timeout_s + 1 s)")
    g.add_argument("--max-differences", type=int, default=DEFAULT_MAX_LISTED, metavar="N",
                   help="differences listed in detail (all are counted)")
    g.add_argument("--report-json", metavar="PATH",
                   help="write the check's report as JSON to PATH")
    g.add_argument("--tolerance-nm", type=float, metavar="NM", action=_ImpliesCheck,
                   help="torques (tau, tau_m, gravity) that differ by at most NM count as "
                        "equal: for a float or foreign joint (implies --check)")
    g.add_argument("--tolerance-rad", type=float, metavar="RAD", action=_ImpliesCheck,
                   help="positions (q1, q2, q2d) that differ by at most RAD count as equal "
                        "(implies --check)")


def parse_roles(as_roles: str | None, joint: int | None) -> tuple[frozenset, list[int]]:
    """(recorded roles to play, live joints) from --as / --joint."""
    if as_roles is None:
        roles = {CONTROLLER_NAME, PLANT_NAME} if joint is not None else {CONTROLLER_NAME}
    else:
        roles = set()
        for item in (t.strip() for t in as_roles.split(",") if t.strip()):
            if item not in ROLE_ALIASES:
                raise ConfigError(f"--as {as_roles}: {item!r} is not a recorded role that can "
                                  f"be played; use 'robot-controller' or "
                                  f"'robot-controller,plant'")
            roles.add(ROLE_ALIASES[item])
    if CONTROLLER_NAME not in roles:
        raise ConfigError(f"--as {as_roles}: the check always plays the recorded robot "
                          f"controller (the bus master); use 'robot-controller' or "
                          f"'robot-controller,plant'")
    if joint is not None:
        if joint not in p.JOINT_NODE_IDS:
            raise ConfigError(f"--joint {joint}: joints are 1..{p.N_AXES}")
        if PLANT_NAME not in roles:
            raise ConfigError(f"--joint {joint} feeds the joint the recorded SENSORS: use "
                              f"--as robot-controller,plant --joint {joint} (or just "
                              f"--joint {joint})")
        return frozenset(roles), [joint]
    return frozenset(roles), list(p.JOINT_NODE_IDS)


def run(args) -> int:
    """`robot-emu replay IN.mcap --check ...`: print the report; 0 identical, 1 not."""
    # the plain replay's selection and timing flags mean nothing here: refuse, never ignore
    for flag, dest, default, why in (
            ("--start-s", "start_s", None, "a check replays from the start (the live nodes boot "
                                            "and are configured by the recorded start-up)"),
            ("--end-s", "end_s", None, "a check replays the whole capture"),
            ("--ids", "ids", None, "--check chooses the frames itself (see --as, --joint)"),
            ("--nodes", "nodes", None, "--check chooses the frames itself (see --as, --joint)"),
            ("--channels", "channels", None, "--check reads the robot and plant bus"),
            ("--remap", "remap", [], "--check sends to the live nodes' buses"),
            ("--speed", "speed", 1.0, "a check runs in lockstep: each frame goes once the live "
                                       "answers before it are in"),
            ("--loop", "loop", 1, "a check plays the capture once"),
            ("--skip-gaps-s", "skip_gaps_s", None, "a check runs in lockstep, not on the "
                                                   "recorded timing"),
            ("--timing-csv", "timing_csv", None, "a check has no send schedule to time")):
        value = getattr(args, dest, default)
        if value is not None and value != default:
            raise ConfigError(f"{flag} {value}: {why}; drop {flag} with --check")
    roles, joints = parse_roles(args.as_roles, args.joint)
    run_config = None
    if args.check_run_config:
        run_config = read_run_config(args.check_run_config)
    interface = getattr(args, "interface", None)
    bus = None
    if interface not in (None, "virtual"):
        bus = bus_config(interface, getattr(args, "channel", None),
                         getattr(args, "plant_channel", None), robot_port=getattr(args, "port", None))
    elif args.no_launch:
        raise ConfigError("--no-launch expects live nodes on a real bus: give --interface "
                          "udp_multicast or socketcan (and --channel/--port)")
    if args.max_differences < 0:
        raise ConfigError(f"--max-differences {args.max_differences}: must be >= 0")
    if args.answer_timeout_s is not None and not args.answer_timeout_s > 0:
        raise ConfigError(f"--answer-timeout-s {args.answer_timeout_s}: must be > 0 s")
    tolerance = {}
    for flag, unit, value in (("--tolerance-nm", "N m", args.tolerance_nm),
                              ("--tolerance-rad", "rad", args.tolerance_rad)):
        if value is not None:
            if not value >= 0 or value == float("inf"):
                raise ConfigError(f"{flag} {value}: expected a finite number >= 0")
            tolerance[unit] = value
    report = check_capture(args.capture, roles=roles, joints=joints, run_config=run_config,
                           bus=bus, launch=not args.no_launch,
                           answer_timeout_s=args.answer_timeout_s,
                           max_listed=args.max_differences,
                           progress=lambda text: print(text, file=sys.stderr, flush=True),
                           tolerance=tolerance)
    print(report.text())
    if args.report_json:
        Path(args.report_json).write_text(json.dumps(report.to_dict(), indent=1) + "\n")
    return EXIT_IDENTICAL if report.identical else EXIT_DIFFERENT


def read_run_config(path: str | Path) -> RunConfig:
    try:
        return RunConfig.from_json(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"--run-config {path}: {exc.strerror or exc}") from exc
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"--run-config {path}: not a run configuration (a launch's "
                          f"logs/run_config.json or RunConfig.to_json()): {exc}") from exc
