"""`robot-emu replay IN.mcap`: play a capture onto a live bus.

Original timing or ``--speed``, ``--loop``, a time window, ID / node / channel
filters, canplayer-style channel remap (``can0=vcan0``: the capture's vcan0 onto can0) and gap skipping; the
timing error of every frame is measured and reported (robot_bus.capture.replay).
With ``--check`` (robot_emu.regression, when installed) the replay becomes a
regression test of live nodes against the recorded answers.
"""
from __future__ import annotations

import re
import sys

from robot_bus.capture import CaptureError
from robot_bus.capture import replay as rp
from robot_bus.realtime import realtime_setup
from robot_bus.transport import TransportError, bus_config
from robot_emu.commands import HelpFormatter, add_frame_selection, parsed_by
from robot_emu.commands.launch import add_bus_arguments

EXIT_SEND_FAILED = 1
EXIT_INTERRUPTED = 130


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="play a capture (MCAP) onto a live bus with its original timing",
        description="Send the raw CAN frames of a capture onto live buses, each at its "
                    "recorded time (relative to the first frame sent) divided by --speed. "
                    "Capture channels go to the bus of the same role under the current bus "
                    "flags (robot_bus / plant_bus, or a channel the capture's metadata names, "
                    "e.g. vcan0 -> the robot bus); --remap sends them elsewhere. Error frames "
                    "cannot be sent by most interfaces and are skipped and counted; remote "
                    "frames are sent. At the end: frames sent per channel, skipped, failed, "
                    "and the timing error (the instant right before bus.send minus the due "
                    "instant) p50/p99/max.",
        epilog="examples: robot-emu replay run.mcap --speed 2 --loop 3; "
               "robot-emu replay run.mcap --nodes robot-controller --start-s 1 --end-s 2; "
               "robot-emu replay candump.mcap --remap robot_bus=can0 --ids 0x080,0x181-0x187",
        formatter_class=HelpFormatter)
    p.add_argument("capture", metavar="IN.mcap",
                   help="the capture (a file, or the base name of a rotated set)")
    s = p.add_argument_group("which frames")
    add_frame_selection(s, start_help="first frame to send: S seconds after the capture's "
                                      "first frame",
                        end_help="send frames before S seconds after the capture's first frame")
    s.add_argument("--nodes", metavar="LIST", type=parsed_by(rp.parse_nodes, "node list"),
                   help="only frames these nodes send: robot-controller (SYNC, COMMAND, NMT, "
                        "SDO requests, its heartbeat/EMCY), plant (SENSORS, ...), joint-N "
                        "(STATUS, MOTOR_TORQUE, SDO responses, heartbeat, EMCY); 'joints' = all 7")
    s.add_argument("--channels", metavar="LIST",
                   help="only these capture channels (comma list, e.g. robot_bus or vcan0)")
    w = p.add_argument_group("where (bus flags as for launch)")
    add_bus_arguments(w)
    w.add_argument("--remap", action="append", metavar="DST=SRC", default=[],
                   help="send capture channel SRC to bus channel DST, canplayer's order "
                        "<write-if>=<log-if>: can0=vcan0 (repeatable). DST "
                        "robot_bus/plant_bus or a channel the capture lists -> that role's bus "
                        "of the bus flags; any other name -> that SocketCAN device")
    t = p.add_argument_group("timing")
    t.add_argument("--speed", type=float, default=1.0,
                   help="replay speed factor (> 0): 2 plays twice as fast")
    t.add_argument("--loop", type=int, default=1, metavar="N",
                   help="play the selection N times; 0 = until Ctrl-C")
    t.add_argument("--loop-gap-s", type=float, default=0.0, metavar="S",
                   help="pause between a repetition's last frame and the next one's first "
                        "(canplayer's is 0)")
    t.add_argument("--skip-gaps-s", type=float, metavar="S",
                   help="shorten every gap longer than S seconds (capture time) to S")
    t.add_argument("--spin-us", type=float, default=rp.DEFAULT_SPIN_US,
                   help="sleep until this long before a frame is due, then busy-wait "
                        "(more: better timing on a loaded host, more CPU)")
    t.add_argument("--rt-priority", type=int, default=rp.DEFAULT_RT_PRIORITY, metavar="P",
                   help="try SCHED_FIFO at priority P (1-99) while replaying; 0: do not try. "
                        "Needs root or CAP_SYS_NICE; a refusal is reported, not fatal (the "
                        "replay then runs at normal priority)")
    t.add_argument("--cpu", type=int, metavar="N", help="try to pin the replay to CPU N")
    o = p.add_argument_group("output")
    o.add_argument("--timing-csv", metavar="FILE",
                   help="write every frame's timing: loop, index, channel, id, due offset, "
                        "error and bus.send time (ns)")
    o.add_argument("--dry-run", action="store_true",
                   help="show what would be sent where, and the schedule's length; send nothing")
    o.add_argument("--quiet", action="store_true", help="no progress line once a second")
    from robot_emu import regression
    regression.add_arguments(p)
    p.set_defaults(run=run)


def _list(text: str | None) -> frozenset[str] | None:
    if text is None:
        return None
    items = frozenset(t.strip() for t in text.split(",") if t.strip())
    if not items:
        raise CaptureError(f"--channels {text!r}: no channel given")
    return items


def selection_from_args(args) -> rp.Selection:
    return rp.Selection(start_s=args.start_s, end_s=args.end_s, channels=_list(args.channels),
                        ids=args.ids, nodes=args.nodes)


# the library's parameters, as this command's flags spell them (for its error lines)
FLAG_OF_PARAMETER = {"start_s": "--start-s", "end_s": "--end-s", "speed": "--speed",
                     "skip_gaps_s": "--skip-gaps-s", "loop_gap_s": "--loop-gap-s",
                     "loops": "--loop", "remap": "--remap", "channels": "--channels",
                     "spin_us": "--spin-us"}
# names with an underscore are never prose; the one-word ones only where a message starts
_PARAMETER = re.compile(r"(?<![\w-])(" + "|".join(n for n in FLAG_OF_PARAMETER if "_" in n)
                        + r")(?![\w-])|^(" + "|".join(n for n in FLAG_OF_PARAMETER if "_" not in n)
                        + r")(?![\w-])")


def prepare_plan(args) -> tuple[rp.Plan, rp.Selected, object]:
    """Everything before the first frame: read, select, schedule, resolve (no bus opened);
    a refusal names the flags."""
    try:
        return _prepare_plan(args)
    except CaptureError as exc:
        raise CaptureError(_PARAMETER.sub(lambda m: FLAG_OF_PARAMETER[m.group(m.lastindex)],
                                          str(exc))) from exc


def _prepare_plan(args) -> tuple[rp.Plan, rp.Selected, object]:
    from robot_bus.capture.reader import Capture
    if args.loop < 0:
        raise CaptureError(f"--loop {args.loop}: must be >= 0 (0 = until Ctrl-C)")
    if not args.spin_us >= 0:
        raise CaptureError(f"--spin-us {args.spin_us}: must be >= 0")
    if not 0 <= args.rt_priority <= 99:
        raise CaptureError(f"--rt-priority {args.rt_priority}: SCHED_FIFO priorities are 1-99 "
                           f"(0: do not try)")
    rp.schedule_ns([], args.speed, args.skip_gaps_s)   # flag errors before reading a large file
    remap = rp.parse_remap(args.remap)
    selection = selection_from_args(args)
    selection.check()
    capture = Capture(args.capture)
    for line in capture.warnings():     # damage the reader stepped over
        print(f"warning: {line}", file=sys.stderr)
    selected = rp.select_from_capture(capture, selection)
    if not selected.frames:
        raise CaptureError(f"{args.capture}: nothing to replay: {rp.explain_empty(selected, selection)}")
    bus = bus_config(args.interface, args.channel, args.plant_channel, robot_port=args.port)
    targets = rp.resolve_targets(sorted({f.channel for f in selected.frames}), remap,
                                 rp.capture_channel_roles(capture.metadata), bus)
    plan = rp.Plan.build(selected, targets, speed=args.speed, skip_gaps_s=args.skip_gaps_s,
                         loops=args.loop, loop_gap_s=args.loop_gap_s)
    return plan, selected, bus


def describe_plan(plan: rp.Plan, selected: rp.Selected, args) -> str:
    per = {}
    for f in plan.frames:
        per[f.channel] = per.get(f.channel, 0) + 1
    lines = [f"robot-emu replay {args.capture}: {len(plan.frames)} of {selected.total} frames, "
             f"{plan.duration_s:.3f} s per pass at speed {args.speed:g}, "
             f"{'until Ctrl-C' if plan.loops == 0 else f'{plan.loops} pass(es)'}"]
    for ch, t in plan.targets.items():
        via = f" (as {t.name})" if t.name != ch else ""
        lines.append(f"  {ch}{via} -> {t.endpoint.describe()} [{t.why}]: {per.get(ch, 0)} frames")
    if sum(selected.skipped.values()):
        lines.append(f"  skipped: {selected.describe_skipped()}")
    return "\n".join(lines)


def report_table(plan: rp.Plan, selected: rp.Selected, report: rp.ReplayReport) -> str:
    cw = max([7] + [len(ch) for ch in plan.targets])
    bw = max([3] + [len(t.endpoint.describe()) for t in plan.targets.values()])
    lines = [f"{'channel':<{cw}} {'bus':<{bw}} {'sent':>8} {'failed':>7}"]
    for ch, t in plan.targets.items():
        lines.append(f"{ch:<{cw}} {t.endpoint.describe():<{bw}} {report.sent.get(ch, 0):>8} "
                     f"{report.failed.get(ch, 0):>7}")
    lines.append(f"{'all':<{cw}} {'':<{bw}} {report.total_sent:>8} {report.total_failed:>7}")
    skipped = sum(selected.skipped.values())
    lines.append(f"skipped (filtered, per pass): {skipped}"
                 + (f" ({selected.describe_skipped()})" if skipped else ""))
    tm, st = report.timing, report.send_time
    kept = "" if len(report.error_ns) == tm.count else f" (percentiles of the last {len(report.error_ns)})"
    lines.append(f"timing error (before bus.send - due): p50 {tm.p50_ns / 1e3:.1f} us, "
                 f"p99 {tm.p99_ns / 1e3:.1f} us, max {tm.max_ns / 1e3:.1f} us over "
                 f"{tm.count} frames{kept}")
    lines.append(f"bus.send took: p50 {st.p50_ns / 1e3:.1f} us, p99 {st.p99_ns / 1e3:.1f} us, "
                 f"max {st.max_ns / 1e3:.1f} us")
    lines.append(f"{report.loops_done} whole pass(es) in {report.duration_s:.3f} s; stopped by "
                 f"{report.stopped_by}" + (f"; {', '.join(report.notes)}" if report.notes else ""))
    for ch, e in report.errors.items():
        lines.append(f"first send failure on {ch}: {e}")
    return "\n".join(lines)


def run(args) -> int:
    if getattr(args, "check", False):
        from robot_emu import regression
        return regression.run(args)
    plan, selected, _bus = prepare_plan(args)
    print(describe_plan(plan, selected, args), file=sys.stderr)
    if args.dry_run:
        return 0
    try:
        buses = rp.open_buses(plan.targets, fd=_bus.fd)
    except TransportError as exc:
        socketcan = sorted(ch for ch, t in plan.targets.items() if t.endpoint.interface == "socketcan")
        hint = (f"; to replay {', '.join(socketcan)} onto the emulator's buses here, add e.g. "
                f"--remap robot_bus={socketcan[0]}" if socketcan else "")
        raise CaptureError(f"{exc}{hint}") from exc
    tty = sys.stderr.isatty()

    def progress(sent: int, total: int | None, loop: int) -> None:
        line = (f"replay: {sent}/{total} frames sent" if total else
                f"replay: {sent} frames sent, pass {loop + 1}")
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)

    notes, undo = realtime_setup(priority=args.rt_priority or None, cpu=args.cpu)
    steal_before = rp.host_steal_ns()
    try:
        report = rp.play(plan, buses, spin_ns=round(args.spin_us * 1e3),
                         on_progress=None if args.quiet else progress)
    finally:
        undo()
        rp.close_buses(buses.values())
    steal_after = rp.host_steal_ns()
    if steal_before is not None and steal_after is not None and steal_after > steal_before:
        # a virtual machine's stalls show up as timing errors no priority can prevent
        notes.append(f"hypervisor steal {(steal_after - steal_before) / 1e6:.0f} ms (all CPUs) "
                     f"during the replay")
    report.notes = notes
    if tty and not args.quiet:
        print(file=sys.stderr)
    print(report_table(plan, selected, report))
    if args.timing_csv:
        rp.write_timing_csv(args.timing_csv, plan, report)
        print(f"timing: {args.timing_csv}")
    if report.interrupted:
        print(f"interrupted ({report.stopped_by}) after {report.total_sent} frames",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    if report.total_failed:
        print(f"error: {report.total_failed} frame(s) could not be sent (see the table)",
              file=sys.stderr)
        return EXIT_SEND_FAILED
    return 0
