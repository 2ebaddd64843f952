"""`robot-emu monitor`: watch the robot bus (and the plant bus), decoded.

A passive listener: it opens the buses with the same flags as `launch`
(``bus_config`` / ``open_bus``, no filters) and never sends a frame.  Every
frame goes through the codec (``robot_emu.monitor_view.BusMonitor``); the
default view is a per-axis table refreshed a few times a second (redrawn with
ANSI codes on a terminal, one block per second otherwise), ``--lines`` prints
one decoded line per frame instead, ``--json`` the final statistics.
"""
from __future__ import annotations

import json
import select
import signal
import sys
import time

import can

from robot_bus.bustime import BusTiming
from robot_bus.capture import CaptureError, capture_channel_name
from robot_bus.capture.frames import CapturedFrame
from robot_bus.capture.live import DEFAULT_HOST, DEFAULT_PORT, LiveView
from robot_bus.transport import TransportError, bus_config, open_bus
from robot_emu.commands import HelpFormatter
from robot_emu.commands.launch import add_bus_arguments
from robot_emu.config import ConfigError
from robot_emu.monitor_view import BusMonitor, bus_of, render

CLEAR = "\x1b[H\x1b[2J"
UNTIL_STOP_LINGER_S = 0.3   # after NMT STOP: the joints' last brake frames still come


def _json_safe(value):
    """NaN (a reading the wire marked invalid) as null: JSON has no NaN."""
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "monitor", help="watch the robot bus (and the plant bus) decoded, live",
        description="Open the robot bus (with --plant also the plant bus) as a passive "
                    "listener, decode every frame with the protocol codec and show a per-axis "
                    "view (cycle, q2d, q2, tracking error, tau, tau_m, joint state, kernel "
                    "flags; with --plant q1, sensor tau, MOTOR_TORQUE and brake), frame rates "
                    "per COB-ID, bus load (frames seen per second x their worst-case bus "
                    "time), heartbeat states, the last EMCYs and the frames that did not "
                    "decode. Never sends a frame.",
        formatter_class=HelpFormatter)
    g = p.add_argument_group("bus (as for launch)")
    add_bus_arguments(g)
    g.add_argument("--plant", action="store_true",
                   help="also open the plant bus: SENSORS (q1, q2, tau) and MOTOR_TORQUE")
    g.add_argument("--bitrate", type=int, default=1_000_000,
                   help="arbitration bit rate for the bus-load figure, bit/s")
    g.add_argument("--data-bitrate", type=int, default=5_000_000,
                   help="CAN FD data bit rate for the bus-load figure, bit/s")
    o = p.add_argument_group("output")
    o.add_argument("--lines", action="store_true",
                   help="one decoded line per frame (like candump, decoded) instead of the table")
    o.add_argument("--json", nargs="?", const="-", metavar="FILE",
                   help="at the end write the statistics as JSON to FILE (default: stdout)")
    o.add_argument("--interval-s", type=float, default=0.25,
                   help="refresh period of the live table on a terminal")
    o.add_argument("--window-s", type=float, default=1.0,
                   help="window of the frame rates and the bus load shown live")
    o.add_argument("--emcy", type=int, default=8, metavar="N", help="EMCYs kept in the view")
    f = p.add_argument_group("Foxglove live view")
    f.add_argument("--foxglove", action="store_true",
                   help="also serve both buses live over the Foxglove WebSocket protocol: raw "
                        "frames and the decoded joint states, set-points, torques and bus "
                        "statistics on the channels and schemas of an MCAP capture (opens the "
                        "plant bus too; needs pip install foxglove-sdk). In Foxglove: Open "
                        "connection > Foxglove WebSocket; robot_bus/data/"
                        "robot_emu.foxglove-layout.json plots q2, q2d and tau per axis")
    f.add_argument("--foxglove-port", type=int, default=DEFAULT_PORT,
                   help="WebSocket port (0: any free one, printed)")
    f.add_argument("--foxglove-host", default=DEFAULT_HOST,
                   help="address to listen on (0.0.0.0 lets other machines connect)")
    s = p.add_argument_group("stop (default: Ctrl-C)")
    s.add_argument("--duration-s", type=float, metavar="S", help="stop after S seconds")
    s.add_argument("--frames", type=int, metavar="N", help="stop after N frames")
    s.add_argument("--until-stop", action="store_true",
                   help=f"stop {UNTIL_STOP_LINGER_S} s after a broadcast NMT STOP (the end "
                        f"of an emulator run)")
    p.set_defaults(run=run)


def _open(args):
    """[(role, bus)]: the robot bus, and the plant bus with --plant (once if shared)."""
    cfg = bus_config(args.interface, args.channel, args.plant_channel, robot_port=args.port)
    buses = []
    try:
        buses.append(("robot", open_bus(cfg.robot, fd=cfg.fd)))
        if args.plant and not cfg.plant.same_bus(cfg.robot):
            buses.append(("plant", open_bus(cfg.plant, fd=cfg.fd)))
    except TransportError:
        for _, b in buses:
            b.shutdown()
        raise
    shared = args.plant and cfg.plant.same_bus(cfg.robot)
    return cfg, buses, shared


def _fileno(bus) -> int:
    try:
        return bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        return -1


class _Stop:
    def __init__(self):
        self.reason: str | None = None

    def __call__(self, signum, _frame):
        self.reason = signal.Signals(signum).name


def _check_args(args) -> None:
    for name in ("duration_s", "interval_s", "window_s"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise ConfigError(f"--{name.replace('_', '-')} {v}: must be > 0")
    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames {args.frames}: must be >= 1")
    if args.emcy < 0:
        raise ConfigError(f"--emcy {args.emcy}: must be >= 0")
    if not 0 <= args.foxglove_port <= 65535:
        raise ConfigError(f"--foxglove-port {args.foxglove_port}: a TCP port 0..65535 "
                          f"(0: any free one)")


def _live_view(args, cfg, buses, shared):
    """(LiveView, {role: capture channel name}) or (None, {})."""
    if not args.foxglove:
        return None, {}
    names = {role: capture_channel_name(getattr(cfg, role).interface,
                                        getattr(cfg, role).channel, role)
             for role in ("robot", "plant")}
    roles = ({names["robot"]: "robot+plant"} if shared else
             {names["robot"]: "robot", names["plant"]: "plant"})
    try:
        view = LiveView(roles, host=args.foxglove_host, port=args.foxglove_port)
    except CaptureError:
        for _, b in buses:
            b.shutdown()
        raise
    print(f"robot-emu monitor: Foxglove live view at {view.url} (Open connection > Foxglove "
          f"WebSocket)", file=sys.stderr, flush=True)
    return view, names


def run(args) -> int:
    _check_args(args)
    timing = BusTiming(nominal_bitrate_bps=args.bitrate, data_bitrate_bps=args.data_bitrate)
    monitor = BusMonitor(timing, window_s=args.window_s, emcy_kept=args.emcy)
    if args.foxglove:
        args.plant = True             # the joint states come from the plant bus
    cfg, buses, shared = _open(args)
    live, live_names = _live_view(args, cfg, buses, shared)
    what = cfg.robot.describe() + (f" + plant {cfg.plant.describe()}"
                                   if len(buses) > 1 else " (robot and plant)" if shared else "")
    print(f"robot-emu monitor: listening on {what}; Ctrl-C to stop", file=sys.stderr, flush=True)
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    out = sys.stdout
    tty = out.isatty() and not args.lines
    refresh_s = args.interval_s if tty else 1.0
    fds = {_fileno(b): (role, b) for role, b in buses}
    use_select = all(fd >= 0 for fd in fds)
    start = time.monotonic()
    next_draw = start + refresh_s
    stop_after: float | None = None
    n = 0
    try:
        while stop.reason is None:
            now = time.monotonic()
            if args.duration_s is not None and now - start >= args.duration_s:
                break
            if stop_after is not None and now >= stop_after:
                break
            if args.frames is not None and n >= args.frames:
                break
            wait = min(0.1, max(0.0, next_draw - now))
            if use_select:
                try:
                    ready = select.select(list(fds), [], [], wait)[0]
                except InterruptedError:
                    ready = []
                sources = [fds[fd] for fd in ready]
            else:
                sources = list(fds.values())
            for role, bus in sources:
                for _ in range(512):
                    if args.frames is not None and n >= args.frames:
                        break
                    try:
                        msg = bus.recv(0.0 if use_select else max(0.01, wait / len(sources)))
                    except can.CanError as exc:
                        # a datagram python-can itself cannot turn into a frame
                        monitor.note_undecodable("not a CAN frame (transport)", str(exc))
                        continue
                    if msg is None:
                        break
                    n += 1
                    if live is not None:
                        live.feed(CapturedFrame.from_message(
                            msg, channel=live_names["robot" if shared else role],
                            time_ns=round((msg.timestamp or time.time()) * 1e9)))
                    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                        monitor.note_undecodable(
                            "not a standard data frame",
                            f"{'error' if msg.is_error_frame else 'remote' if msg.is_remote_frame else 'extended-ID'}"
                            f" frame 0x{msg.arbitration_id:x}")
                        continue
                    b = bus_of(msg.arbitration_id) if shared else role
                    ev = monitor.feed(msg.timestamp or time.time(), msg.arbitration_id, msg.data,
                                      msg.is_fd, bus=b)
                    if args.lines:
                        out.write("  " + ev.line() + "\n")
                    if (args.until_stop and stop_after is None and ev.ok
                            and ev.kind.name == "NMT" and ev.value[0].name == "STOP"
                            and ev.value[1] == 0):
                        stop_after = time.monotonic() + UNTIL_STOP_LINGER_S
            now = time.monotonic()
            if now >= next_draw:
                next_draw = now + refresh_s
                if args.lines:
                    out.flush()
                else:
                    block = render(monitor, now=_frame_now(monitor), plant=args.plant)
                    out.write((CLEAR + block + "\n") if tty else (block + "\n\n"))
                    out.flush()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for _, b in buses:
            b.shutdown()
        if live is not None:
            live.close()
    if not args.lines:
        final = render(monitor, plant=args.plant, title="robot-emu monitor (final)")
        out.write((CLEAR if tty else "") + final + "\n")
    out.flush()
    print(f"robot-emu monitor: {monitor.frames} frames in {monitor.duration_s:.3f} s, "
          f"{monitor.undecodable} undecodable"
          + (f" (stopped by {stop.reason})" if stop.reason else ""), file=sys.stderr)
    if args.json is not None:
        text = json.dumps(_json_safe(monitor.stats()), indent=1, allow_nan=False)
        if args.json == "-":
            out.write(text + "\n")
            out.flush()
        else:
            with open(args.json, "w") as f:
                f.write(text + "\n")
    return 0


def _frame_now(monitor: BusMonitor) -> float | None:
    """'Now' on the frames' clock (python-can timestamps are wall-clock seconds on
    socketcan, udp_multicast and virtual), so the rates fall when the bus is silent."""
    if monitor.t_last is None:
        return None
    return max(monitor.t_last, time.time())
