"""`robot-emu conformance`: drive a joint DSP that is on the bus, not started here,
through the standard suite.  Parses and prints only; the engine is
robot_emu.harness.conformance."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from robot_emu.commands import HelpFormatter
from robot_emu.commands.launch import add_bus_arguments


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "conformance", help="check a joint DSP or robot controller of your own on the bus",
        description="A robot controller of your own (robot-controller): play the plant and "
                    "the seven joints toward it and check its start-up (SDO configuration, "
                    "NMT START), its cycles (SYNC k, COMMAND(k), set-points within limits and "
                    "peak velocity) and its reaction to a joint that falls silent. A joint DSP "
                    "(joint-N): play the robot controller and the plant toward it that is on "
                    "the bus but not started by robot-emu, and run the standard suite: "
                    "boot-up and heartbeat, the object dictionary over SDO (reads, writes, "
                    "abort codes), NMT, one STATUS and MOTOR_TORQUE per cycle with its cycle "
                    "counter, the motor torque against the reference fixed-point kernel, and "
                    "the reactions to stale, repeated, missing and malformed frames and to a "
                    "silent master (docs/protocol.md). Start the joint first, fresh (it must "
                    "send its boot-up heartbeat). Exit status 0: every check passed, 1: some "
                    "failed, 2: bad input.",
        epilog="Example: robot-emu conformance joint-3 --interface udp_multicast --port 47000 "
               "(the project's own joint: robot-emu conformance joint-3 --write-run-config "
               "j3.json, then robot-emu node joint-3 --run-config j3.json)",
        formatter_class=HelpFormatter)
    p.add_argument("node", metavar="NODE",
                   help="the node under test: joint-1 .. joint-7 or robot-controller")
    add_bus_arguments(p.add_argument_group("bus"))
    p.add_argument("--tolerance-nm", type=float, default=0.0,
                   help="largest |tau_m - reference| accepted, N m (0: bit for bit, as a "
                        "fixed-point kernel; a float32 kernel needs about 0.05)")
    p.add_argument("--startup-timeout-s", type=float, default=30.0,
                   help="how long to wait for the joint's boot-up heartbeat")
    p.add_argument("--junit", metavar="FILE", help="also write the checks as JUnit XML")
    p.add_argument("--json", metavar="FILE", help="also write the checks as JSON")
    p.add_argument("--write-run-config", metavar="FILE",
                   help="write the run configuration the project's own node runs the suite "
                        "with, and exit")
    p.set_defaults(run=run)


def run(args) -> int:
    from robot_bus.transport import bus_config
    from robot_emu.config import ConfigError
    from robot_emu.harness.conformance import CONTROLLER, bench_config, checks_passed, \
        node_under_test, run_controller_suite, run_joint_suite
    from robot_emu.wiring import prepare
    axis = node_under_test(args.node)
    bus = bus_config(args.interface, args.channel, args.plant_channel, robot_port=args.port)
    if bus.robot.interface == "virtual":
        raise ConfigError("the virtual interface lives inside one process; the joint under "
                          "test is another: use socketcan or udp_multicast")
    if not args.tolerance_nm >= 0:
        raise ConfigError(f"--tolerance-nm {args.tolerance_nm}: expected >= 0")
    if args.write_run_config:
        Path(args.write_run_config).write_text(prepare(bench_config(bus)).to_json())
        print(f"wrote {args.write_run_config}: start the joint with `robot-emu node "
              f"{args.node} --run-config {args.write_run_config}`", file=sys.stderr)
        return 0
    print(f"conformance of {args.node} on {bus.describe()}", file=sys.stderr, flush=True)
    show = lambda c: print(c.line(), flush=True)     # noqa: E731
    if axis == CONTROLLER:
        checks = run_controller_suite(bus, startup_timeout_s=args.startup_timeout_s,
                                      on_check=show)
    else:
        checks = run_joint_suite(bus, axis, tolerance_nm=args.tolerance_nm,
                                 startup_timeout_s=args.startup_timeout_s, on_check=show)
    failed = [c for c in checks if not c.passed]
    print(f"\n{len(checks) - len(failed)} of {len(checks)} checks passed")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"node": args.node, "bus": bus.to_dict(), "passed": checks_passed(checks),
             "checks": [vars(c) for c in checks]}, indent=1) + "\n")
    if args.junit:
        Path(args.junit).write_text(_junit(args.node, checks))
    return 0 if checks_passed(checks) else 1


def _junit(node: str, checks) -> str:
    from robot_emu.harness.report import JUnitCase, junit_document
    return junit_document(f"conformance {node}", [
        JUnitCase(f"conformance.{node}", c.name, failure=None if c.passed else c.line(),
                  failure_text=c.detail)
        for c in checks])
