"""`robot-emu launch`: the distributed emulator, nine processes on a CAN bus.

Seven joint DSPs, the plant and the robot controller, each its own process,
talking only through CAN frames (socketcan vcan0/vcan1 when they exist,
else host-local udp_multicast).  Shows live progress; on exit prints a
per-axis summary and per-node frame statistics, and writes the merged trace.
`--only` / `--without` start a subset so your own node takes a place.
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
from dataclasses import replace
from pathlib import Path


from robot_bus import protocol as p
from robot_bus.bustime import BusTiming, check_budget, robot_bus_budget
from robot_bus.transport import bus_config
from robot_emu.commands import HelpFormatter
from robot_emu.config import (PERIOD_S, ConfigError, check_duration, default_scenario,
                              parse_scenario, read_text, read_yaml)
from robot_emu.wiring import NODE_NAMES, RunConfig

EXIT_NODE_FAILED = 1


def add_bus_arguments(g) -> None:
    """The bus flags of every command that opens a bus (launch, node, monitor)."""
    g.add_argument("--interface", choices=("socketcan", "udp_multicast", "virtual"),
                   help="python-can interface (default: socketcan if vcan0 exists, else "
                        "udp_multicast with hop_limit=0; or $CAN_INTERFACE)")
    g.add_argument("--channel", help="robot bus channel (vcan0; udp: multicast group)")
    g.add_argument("--plant-channel", help="plant bus channel (vcan1; may equal --channel)")
    g.add_argument("--port", type=int, help="udp_multicast: UDP port of the robot bus "
                                            "(the plant bus uses port + 1)")


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Flags shared by `launch` and `node`: bus, pacing, scenario."""
    g = p.add_argument_group("bus")
    add_bus_arguments(g)
    g.add_argument("--data-bitrate", type=int, default=5_000_000,
                   help="CAN FD data-phase bit rate, bit/s (bus budget)")
    g.add_argument("--bitrate", type=int, default=1_000_000,
                   help="arbitration (nominal) bit rate, bit/s (bus budget)")
    r = p.add_argument_group("run")
    r.add_argument("--pacing", choices=("lockstep", "realtime"),
                   help="lockstep: next SYNC when the cycle is complete (deterministic); "
                        "realtime: SYNC every 1 ms of wall clock (default: realtime on "
                        "socketcan, lockstep otherwise)")
    r.add_argument("--config", metavar="SCENARIO.yaml", help="scenario file (as for simulate)")
    r.add_argument("--duration-s", type=float, help="emulated time (default 3 s or the file's)")
    r.add_argument("--hold", action="store_true",
                   help="hold the initial position until Ctrl-C (no trajectory end)")
    r.add_argument("--variant", choices=("fixed", "float"), help="kernel numerics (default fixed)")
    r.add_argument("--no-feedforward", action="store_true",
                   help="the paper's set-point law: COMMAND carries g(q2d) and no velocity "
                        "(default: the planned velocity and the model's inverse dynamics)")
    r.add_argument("--gains", metavar="GAINS.yaml", help="gains file (default: shipped lwr7 gains)")
    r.add_argument("--timeout-ms", type=float,
                   help="silence after which a node counts as failed (default 1000 ms lockstep, "
                        "where a slow host stalls every node alike; 20 ms realtime)")
    r.add_argument("--startup-timeout-s", type=float, default=60.0,
                   help="how long the controller waits for heartbeats and SDO answers")


def run_config_from_args(args) -> tuple[RunConfig, str]:
    """The run configuration the flags ask for, and where its bus came from (for the banner)."""
    for flag, value, most in (("--timeout-ms", getattr(args, "timeout_ms", None), 86400e3),
                              ("--startup-timeout-s", getattr(args, "startup_timeout_s", None), 86400)):
        if value is not None and not (math.isfinite(value) and 0 < value <= most):
            raise ConfigError(f"{flag} {value}: must be > 0 and at most one day ({most:.0f})")
    port = getattr(args, "port", None)
    if port is not None and not 1 <= port <= 65534:
        raise ConfigError(f"--port {port}: must be a UDP port 1..65534 (the plant bus uses "
                          "port + 1)")
    if getattr(args, "launch_config", None):
        # a run configuration written by an earlier launch (logs/run_config.json) or by
        # robot_emu.wiring.prepare: the same run again; bus and pacing flags still apply
        cfg = RunConfig.from_json(read_text(args.launch_config, "run configuration"),
                                  source=args.launch_config)
        if args.interface or args.channel or args.port:
            cfg = replace(cfg, bus=bus_config(args.interface, args.channel, args.plant_channel,
                                              robot_port=args.port))
        if args.pacing:
            cfg = replace(cfg, pacing=args.pacing)
        return cfg, f"from {args.launch_config}"
    scenario = (parse_scenario(read_yaml(args.config, "scenario"), p.N_AXES, args.config)
                if args.config else default_scenario(p.N_AXES))
    changes = {}
    if args.duration_s is not None:
        changes["duration_s"] = check_duration(args.duration_s, f"--duration-s {args.duration_s}")
    if args.hold:
        changes["moves"] = ()
    if args.variant:
        changes["variant"] = args.variant
    if args.no_feedforward:
        changes["feedforward"] = False
    scenario = replace(scenario, **changes)
    bus = bus_config(args.interface, args.channel, args.plant_channel, robot_port=args.port)
    check_budget(robot_bus_budget(BusTiming(nominal_bitrate_bps=args.bitrate,
                                            data_bitrate_bps=args.data_bitrate), PERIOD_S))
    pacing = args.pacing or ("realtime" if bus.robot.interface == "socketcan" else "lockstep")
    timeout_s = (args.timeout_ms / 1e3 if args.timeout_ms else
                 (0.02 if pacing == "realtime" else 1.0))
    cfg = RunConfig(scenario=scenario, bus=bus, pacing=pacing,
                    timeout_s=timeout_s, startup_timeout_s=args.startup_timeout_s,
                    gains=args.gains, hold_forever=bool(args.hold))
    return cfg, bus.reason


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "launch", help="run the emulated robot as nine processes on a CAN bus",
        description="Start the seven joint DSPs, the plant and the robot controller as "
                    "processes on a CAN bus, run a trajectory (default: every axis makes a "
                    "quintic move, then holds; 3 s) and report.",
        formatter_class=HelpFormatter)
    add_run_arguments(p)
    p.add_argument("--only", metavar="NODES",
                   help=f"start only these nodes (comma list of {', '.join(NODE_NAMES)}, 'joints')")
    p.add_argument("--without", metavar="NODES", help="start every node except these")
    p.add_argument("--run-config", dest="launch_config", metavar="RUN.json",
                   help="replay a run configuration (an earlier run's logs/run_config.json) "
                        "instead of the scenario flags")
    p.add_argument("--out", default="out/launch", metavar="DIR",
                   help="trace.npz, summary.txt and the node logs go here")
    p.add_argument("--quiet", action="store_true", help="no live progress")
    p.add_argument("--record", metavar="OUT.mcap",
                   help="record both buses into this MCAP capture, from a recorder process "
                        "of its own started before the nodes (see `robot-emu record`)")
    p.set_defaults(run=run)


def _progress_line(msg: dict, n_cycles: int | None) -> str:
    err = msg.get("tracking_error_max_rad", [])
    errs = " ".join(f"{e * 1e3:5.2f}" for e in err)
    total = f"/{n_cycles}" if n_cycles else ""
    return (f"cycle {msg['cycle']:>6}{total}  t {msg['t_s']:6.3f} s  "
            f"|e| mrad [{errs}]  bus {msg['bus_load'] * 100:4.1f} %  late {msg['late']} "
            f"missed {msg['missed']} rejected {msg['rejected']}  "
            f"ok {msg['success_rate'] * 100:5.1f} %")


def node_table(reports: dict) -> str:
    lines = [f"{'node':<17} {'exit':>4} {'cycles':>7} {'late':>5} {'missed':>6} {'rejected':>8} "
             f"{'ok_%':>6} {'cpu_us/cycle':>12}"]
    for name in NODE_NAMES:
        r = reports.get(name)
        if r is None:
            continue
        cycles = r.get("cycles", 0)
        cpu = r.get("cpu_s")
        per = f"{cpu / cycles * 1e6:12.0f}" if cpu is not None and cycles else f"{'-':>12}"
        lines.append(f"{name:<17} {r.get('exit_code', '?'):>4} {cycles:>7} {r.get('late_frames', 0):>5} "
                     f"{r.get('missed_cycles', 0):>6} {r.get('rejected_frames', 0):>8} "
                     f"{r.get('success_rate', 1.0) * 100:6.1f} {per}")
    return "\n".join(lines)


def runtime_lines(reports: dict) -> list[str]:
    """What the OS granted the nodes for real time, one line per distinct grant."""
    from robot_emu.launcher import node_list
    by_notes: dict[tuple, list[str]] = {}
    for name in NODE_NAMES:
        notes = (reports.get(name) or {}).get("runtime")
        if notes:
            by_notes.setdefault(tuple(notes), []).append(name)
    return [f"real time: {node_list(names)}: {', '.join(notes)}"
            for notes, names in by_notes.items()]


def fault_record_lines(reports: dict, out: Path) -> list[str]:
    """One line per node that wrote a fault record: where it is and what the fault was."""
    lines = []
    for name in NODE_NAMES:
        r = reports.get(name) or {}
        record = r.get("fault_record")
        if not record:
            continue
        shown = out / "faults" / Path(record).name
        if not (shown.exists() and shown.resolve() == Path(record).resolve()):
            shown = Path(record)
        why = r.get("failure") or r.get("fault") or "no failure named"
        lines.append(f"fault record: {shown} ({name}: {why})")
    return lines


def _clear_fault_dir(fault_dir: Path) -> None:
    """An earlier run's records must not pass for this run's."""
    fault_dir.mkdir(parents=True, exist_ok=True)
    for old in fault_dir.glob("*.csv"):
        old.unlink()


def run(args) -> int:
    from robot_emu.launcher import StopSignals
    with StopSignals() as stop:
        try:
            return _launch(args, stop)
        except KeyboardInterrupt:
            # before any node started: nothing to stop, nothing to report
            print(f"interrupted ({stop.name or 'SIGINT'}) before any node started",
                  file=sys.stderr)
            return stop.exit_status or 130


def _launch(args, stop) -> int:
    from robot_emu.launcher import Launcher, external_nodes, preflight, select_nodes
    config, bus_reason = run_config_from_args(args)
    names = select_nodes(args.only, args.without)
    out = Path(args.out)
    # a --hold run has no end: its nodes do not record (their records would grow for ever)
    fault_dir = out.resolve() / "faults"
    config = replace(config, fault_dir=str(fault_dir),
                     trace_dir=None if config.hold_forever else str(out.resolve() / "nodes"))
    bus = config.bus
    print(f"robot-emu launch: {len(names)} nodes ({', '.join(names)})\n"
          f"  {bus.describe()} ({bus_reason})\n"
          f"  pacing {config.pacing}, {config.scenario.variant}-point kernel, "
          f"{'hold until Ctrl-C' if config.hold_forever else f'{config.n_cycles} cycles'}",
          file=sys.stderr)
    if "robot-controller" not in names:
        print("  no robot controller started: waiting for yours on the robot bus "
              "(Ctrl-C to stop)", file=sys.stderr)
    if args.record and bus.robot.interface == "virtual":
        raise ConfigError("--record: the virtual interface lives inside one process; "
                          "use socketcan or udp_multicast")
    # before any process starts: another run on these buses, or a bus that cannot work
    for note in preflight(bus, names):
        print(f"  {note}", file=sys.stderr)
    for line in external_nodes(bus, names, config.startup_timeout_s):
        print(f"  {line}", file=sys.stderr)
    _clear_fault_dir(fault_dir)
    recorder = None
    if args.record:
        from robot_emu.launcher import RecorderProcess
        from robot_emu.wiring import prepare
        config = prepare(config)   # once: the recorder attaches what the nodes run
        stop.defer()
        try:
            recorder = RecorderProcess(config, args.record, out / "logs", attach_dir=fault_dir,
                                       stop=stop)
        except RuntimeError as exc:
            if stop.requested:
                print(f"interrupted ({stop.name}) before any node started", file=sys.stderr)
                return stop.exit_status
            raise ConfigError(f"--record {args.record}: {exc}") from exc
        print(f"  recording both buses to {args.record}", file=sys.stderr)
    # from here on Ctrl-C and SIGTERM are requests: every node stops and reports
    stop.defer()
    launcher = Launcher(config, names, run_dir=out / "logs", stop=stop)
    tty = sys.stderr.isatty()

    def on_line(name: str, msg: dict) -> None:
        if args.quiet:
            return
        if msg.get("type") == "progress":
            line = _progress_line(msg, None if config.hold_forever else config.n_cycles)
            if tty:
                print("\r" + line, end="", file=sys.stderr, flush=True)
            else:
                print(line, file=sys.stderr, flush=True)
        elif msg.get("type") == "fault":
            print(f"\nFAULT at cycle {msg['cycle']}: {msg['message']}", file=sys.stderr)

    try:
        launcher.start()
        result = launcher.wait(on_line)
    finally:
        if recorder is not None:
            record_summary = recorder.stop()
    if recorder is not None:
        print(f"\n{record_summary}", file=sys.stderr)
    if tty and not args.quiet:
        print(file=sys.stderr)
    import json
    (out / "reports.json").write_text(json.dumps(result.reports, indent=1, default=str))
    table = node_table(result.reports)
    faults = fault_record_lines(result.reports, out)
    print(table)
    for line in runtime_lines(result.reports):
        print(line)
    for line in faults:
        print(line)
    controller = result.reports.get("robot-controller")
    if controller and controller.get("bus_load") is not None:
        print(f"robot bus load {controller['bus_load'] * 100:.1f} % of the {config.period_s * 1e3:g} ms "
              f"cycle (frames seen by the controller, worst-case stuffing)")
    summary_text = ""
    # every axis the controller and the plant saw, also one whose joint is your own
    if config.trace_dir is not None and {"robot-controller", "plant"} <= set(result.reports):
        try:
            from robot_emu.closed_loop import format_summary, summarize
            from robot_emu.wiring import Built, merge_traces, load_node_traces
            trace = merge_traces(*load_node_traces(Path(config.trace_dir)), config.period_s)
            trace.save(out / "trace.npz")
            built = Built(config)
            summary_text = format_summary(summarize(trace, built.trajectory))
            print(summary_text)
            print(f"trace: {out / 'trace.npz'}")
            outside = [n for n in NODE_NAMES if n.startswith("joint-") and n not in names]
            if outside:
                print(f"({', '.join(outside)}: not started here, so its own signals (q1d, "
                      f"derivative estimates) are NaN in the trace)")
        except (OSError, KeyError, ValueError) as exc:
            print(f"(no merged trace: {exc})", file=sys.stderr)
    (out / "summary.txt").write_text("\n".join([table, *faults, summary_text]) + "\n")
    if result.interrupted:
        for name in names:
            if name not in result.exit_codes:
                print(f"warning: {name} was not started", file=sys.stderr)
            elif name not in result.reports:
                print(f"warning: {name} sent no report (exit status "
                      f"{result.exit_codes[name]}); its log: "
                      f"{out / 'logs' / f'{name}.stderr.log'}", file=sys.stderr)
        if stop.signum in (None, signal.SIGINT):
            print("interrupted: every node stopped", file=sys.stderr)
        else:
            print(f"stopped by {stop.name}: every node stopped", file=sys.stderr)
        return stop.exit_status or 130
    if recorder is not None and recorder.report is None:
        result.failures.append(f"recorder: {record_summary}")
    if result.failures:
        for f in result.failures:
            print(f"error: {f}", file=sys.stderr)
        return EXIT_NODE_FAILED
    return 0
