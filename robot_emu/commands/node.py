"""`robot-emu node NAME`: run one node of the emulator in this process.

What the launcher starts nine times; also how to run one node beside your
own (e.g. your robot controller on vcan0 with `robot-emu node joint-3`).
With --json it writes JSON lines on stdout (progress, one final report).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from robot_emu.commands.launch import add_run_arguments, run_config_from_args
from robot_emu.wiring import NODE_NAMES, Built, RunConfig, build_node, open_node_buses, \
    save_node_trace


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "node", help="run one node (joint-N, plant, robot-controller) on the bus",
        description="Run one node of the emulated robot in this process. The launcher runs "
                    "nine of these; run one yourself to put it next to your own nodes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("name", choices=NODE_NAMES, metavar="NAME",
                   help=f"one of {', '.join(NODE_NAMES)}")
    p.add_argument("--run-config", metavar="FILE.json",
                   help="the launcher's run configuration (instead of the flags below)")
    p.add_argument("--json", action="store_true", help="JSON lines on stdout")
    add_run_arguments(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from robot_bus.node import run_node
    if args.run_config:
        with open(args.run_config) as f:
            config = RunConfig.from_json(f.read())
    else:
        config = run_config_from_args(args)

    def emit(msg: dict) -> None:
        if args.json:
            sys.stdout.write(json.dumps(msg) + "\n")
            sys.stdout.flush()
        elif msg.get("type") == "progress":
            print(f"cycle {msg['cycle']}  t {msg['t_s']:.3f} s  bus {msg['bus_load'] * 100:.1f} %",
                  file=sys.stderr)
        else:
            print(json.dumps(msg), file=sys.stderr)

    built = Built(config)
    node = build_node(args.name, built, record=config.trace_dir is not None, progress=emit)
    buses = open_node_buses(node, config.bus_config)
    try:
        code = run_node(node, buses)
    finally:
        for bus in set(buses.values()):
            bus.shutdown()
    report = node.report()
    if config.trace_dir is not None:
        report["trace"] = str(save_node_trace(node, config.trace_dir))
    report["type"] = "report"
    if args.json:
        emit(report)
    else:
        print(json.dumps(report, indent=1, default=str))
    return code
