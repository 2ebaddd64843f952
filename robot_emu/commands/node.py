"""`robot-emu node NAME`: run one node of the emulator in this process.

What the launcher starts nine times; also how to run one node beside your
own (e.g. your robot controller on vcan0 with `robot-emu node joint-3`).
With --json it writes JSON lines on stdout (progress, one final report).
"""
from __future__ import annotations

import json
import os
import signal
import sys

from robot_emu.commands import HelpFormatter
from robot_emu.commands.launch import add_run_arguments, run_config_from_args
from robot_emu.config import read_text
from robot_bus.realtime import SYNC_SPIN_S
from robot_bus.transport import BusConfig
from robot_emu.wiring import NODE_NAMES, Built, RunConfig, build_node, open_node_buses, \
    save_node_trace


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "node", help="run one node (joint-N, plant, robot-controller) on the bus",
        description="Run one node of the emulated robot in this process. The launcher runs "
                    "nine of these; run one yourself to put it next to your own nodes.",
        formatter_class=HelpFormatter)
    p.add_argument("name", choices=NODE_NAMES, metavar="NAME",
                   help=f"one of {', '.join(NODE_NAMES)}")
    p.add_argument("--run-config", metavar="FILE.json",
                   help="the launcher's run configuration (instead of the flags below)")
    p.add_argument("--json", action="store_true", help="JSON lines on stdout")
    add_run_arguments(p)
    p.set_defaults(run=run)


def waiting_line(name: str, subscriptions, bus: BusConfig) -> str:
    """What a node started by itself waits for: its buses, the frames and who sends them."""
    from robot_emu.launcher import frame_kind, node_list, sender_of
    roles = [r for r in ("robot", "plant") if r in subscriptions]
    shared = bus.robot.same_bus(bus.plant)
    if shared:
        where = f"robot and plant bus {_endpoint(bus.robot)}"
    else:
        where = ", ".join(f"{r} bus {_endpoint(bus.endpoint(r))}" for r in roles)
    waits = []
    for role in roles:
        ids = subscriptions[role]
        if ids is None:
            waits.append(f"every frame on the {role} bus (first the heartbeats of joint-1..7 "
                         f"and the plant, then their SDO answers and STATUS)")
            continue
        by_sender: dict[str, list[str]] = {}
        for cob_id in ids:
            kinds = by_sender.setdefault(sender_of(cob_id) or "anyone", [])
            kind = frame_kind(cob_id) or f"0x{cob_id:03x}"
            if kind not in kinds:
                kinds.append(kind)
        senders_of: dict[tuple, list[str]] = {}     # the seven joints send alike: one entry
        for sender, kinds in by_sender.items():
            senders_of.setdefault(tuple(kinds), []).append(sender)
        for kinds, senders in senders_of.items():
            waits.append(f"{', '.join(kinds)} from {node_list(senders)} ({role} bus)")
    return f"robot-emu node {name} on {where}: waits for {'; '.join(waits)}; Ctrl-C stops it"


def _endpoint(ep) -> str:
    if ep.interface == "udp_multicast":
        return f"(udp_multicast group {ep.channel} port {ep.port})"
    return f"({ep.interface} {ep.channel})"


def json_lines(stream):
    """A writer of JSON lines to ``stream`` (the launcher's pipe).

    When nobody reads any more (the launcher was killed), the lines go nowhere
    instead of raising: the controller writes progress while it stops, from a
    signal handler, and an exception there would cost the node its stop.
    """
    dead = False

    def write(msg: dict) -> None:
        nonlocal dead
        if dead:
            return
        try:
            stream.write(json.dumps(msg, default=str) + "\n")
            stream.flush()
        except (BrokenPipeError, OSError, ValueError):
            dead = True
            try:    # what is still buffered must not fail again at exit (Python's SIGPIPE note)
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, stream.fileno())
                os.close(devnull)
            except (OSError, ValueError):
                pass
    return write


def run(args) -> int:
    from robot_bus.node import run_node
    # a stop asked for while the node is still being built: it reports, without running
    stopped: list[str] = []
    built_node: list = []

    def early_stop(signum, _frame):
        reason = f"signal {signal.Signals(signum).name}"
        if built_node:
            built_node[0].stop(reason)
        elif not stopped:
            stopped.append(reason)
    previous = {sig: signal.signal(sig, early_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if args.run_config:
            config = RunConfig.from_json(read_text(args.run_config, "run configuration"),
                                         source=args.run_config)
        else:
            config, _bus_reason = run_config_from_args(args)

        write_line = json_lines(sys.stdout)

        def emit(msg: dict) -> None:
            if args.json:
                write_line(msg)
            elif msg.get("type") == "progress":
                print(f"cycle {msg['cycle']}  t {msg['t_s']:.3f} s  "
                      f"bus {msg['bus_load'] * 100:.1f} %", file=sys.stderr)
            else:
                print(json.dumps(msg), file=sys.stderr)

        built = Built(config)
        node = build_node(args.name, built, record=config.trace_dir is not None, progress=emit)
        buses = open_node_buses(node, config.bus)
        built_node.append(node)
    except BaseException:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        raise
    try:
        print(waiting_line(args.name, node.subscriptions(), config.bus), file=sys.stderr,
              flush=True)
        if stopped:
            node.stop(stopped[0])
            node.failure = node.failure or f"stopped by {stopped[0]} before it ran"
            code = node.exit_code
        else:
            realtime = config.pacing == "realtime"
            # only the controller's deadline (the next SYNC) is worth a spin; the others
            # wait for frames and would take the CPU from their peers
            spin_s = SYNC_SPIN_S if args.name == "robot-controller" or not realtime else 0.0
            code = run_node(node, buses, realtime=realtime, spin_s=spin_s)
            if node.runtime_notes:
                print(f"{args.name}: {', '.join(node.runtime_notes)}", file=sys.stderr)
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
