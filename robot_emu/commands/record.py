"""`robot-emu record OUT.mcap`: every frame of the robot and plant bus into MCAP.

Raw frames as ROS 2 CAN messages (Foxglove, rosbag2), decoded channels beside
them, the configuration as metadata and attachments (docs/capture.md).  Stops
on Ctrl-C / SIGTERM (the file is then complete: summary and index), after
--duration-s or --max-frames.  A recorder killed with SIGKILL loses at most
its open chunk: --chunk-size-kib of messages or --flush-interval-s of time.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from robot_bus.capture.recorder import (Recorder, capture_attachments, capture_metadata,
                                        directory_attachments, open_sources)
from robot_bus.capture.writer import (DEFAULT_CHUNK_SIZE_BYTES, DEFAULT_FLUSH_INTERVAL_S,
                                      COMPRESSIONS, CaptureWriter)
from robot_bus.transport import bus_config
from robot_emu.commands import HelpFormatter
from robot_emu.commands.launch import add_bus_arguments
from robot_emu.config import ConfigError
from robot_emu.wiring import RunConfig

EXIT_DROPS = 1


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="record the robot and plant bus into an MCAP capture",
        description="Record every frame of the robot bus and the plant bus into an MCAP "
                    "file: raw frames as can_msgs/Frame and ros2_socketcan_msgs/FdFrame "
                    "(/vcan0/from_can_bus_fd ...), decoded joint states, set-points and bus "
                    "statistics, and the emulator's configuration. Ctrl-C or SIGTERM ends "
                    "it cleanly.",
        formatter_class=HelpFormatter)
    p.add_argument("out", metavar="OUT.mcap", help="capture file to write")
    g = p.add_argument_group("bus")
    add_bus_arguments(g)
    g.add_argument("--buses", default="robot,plant",
                   help="which buses to record: robot, plant or robot,plant")
    g.add_argument("--run-config", metavar="RUN.json",
                   help="a run configuration (an earlier launch's logs/run_config.json): its "
                        "bus is recorded unless bus flags say otherwise, and it is attached "
                        "to the capture so the capture can be replayed with the same setup")
    s = p.add_argument_group("stop")
    s.add_argument("--duration-s", type=float, help="stop after this long (default: Ctrl-C)")
    s.add_argument("--max-frames", type=int, help="stop after this many frames")
    f = p.add_argument_group("file")
    f.add_argument("--chunk-size-kib", type=float, default=DEFAULT_CHUNK_SIZE_BYTES / 1024,
                   help="a chunk goes to disk when it holds this much; bounds what SIGKILL loses")
    f.add_argument("--flush-interval-s", type=float, default=DEFAULT_FLUSH_INTERVAL_S,
                   help="...or when it is this old, whichever comes first")
    f.add_argument("--compression", choices=tuple(COMPRESSIONS), default="zstd",
                   help="chunk compression")
    f.add_argument("--rotate-size-mib", type=float,
                   help="start a new file OUT_NNN.mcap when this one reaches this size")
    f.add_argument("--rotate-time-s", type=float,
                   help="start a new file OUT_NNN.mcap after this long")
    f.add_argument("--receive-buffer-kib", type=float, default=32768,
                   help="socket receive buffer per bus; what the recorder can fall behind by "
                        "before the interface drops frames (counted and reported)")
    f.add_argument("--no-decode", action="store_true",
                   help="raw frames only (no joint states, set-points, bus statistics)")
    f.add_argument("--force", action="store_true", help="overwrite OUT.mcap if it exists")
    f.add_argument("--attach-dir", metavar="DIR",
                   help="when the recording ends, attach every *.csv in DIR as "
                        "fault_record/<name>.csv (text/csv, logged at the file's modification "
                        "time): the fault records the nodes write when they fault; "
                        "`launch --record` passes its OUT/faults")
    o = p.add_argument_group("output")
    o.add_argument("--ready-file", metavar="PATH",
                   help="create PATH once the buses are open (the launcher waits for it)")
    o.add_argument("--json", action="store_true", help="final report as one JSON line on stdout")
    o.add_argument("--quiet", action="store_true", help="no progress once a second")
    p.set_defaults(run=run)


def _positive(name: str, value, unit: str) -> None:
    if value is not None and not value > 0:
        raise ConfigError(f"{name} {value}: must be > 0 {unit}")


def run(args) -> int:
    out = Path(args.out)
    if out.suffix != ".mcap":
        raise ConfigError(f"{out}: a capture's name ends in .mcap (convert to other formats "
                          f"with `robot-emu convert`)")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists; choose another name or pass --force")
    for name in ("duration_s", "max_frames", "chunk_size_kib", "flush_interval_s",
                 "rotate_size_mib", "rotate_time_s", "receive_buffer_kib"):
        _positive("--" + name.replace("_", "-"), getattr(args, name), "")
    if args.attach_dir and Path(args.attach_dir).exists() and not Path(args.attach_dir).is_dir():
        raise ConfigError(f"--attach-dir {args.attach_dir}: not a directory")
    roles = [r.strip() for r in args.buses.split(",") if r.strip()]
    if not roles or any(r not in ("robot", "plant") for r in roles):
        raise ConfigError(f"--buses {args.buses!r}: use robot, plant or robot,plant")

    run_config_json = None
    if args.run_config:
        try:
            text = Path(args.run_config).read_text()
            config = RunConfig.from_json(text)
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError(f"{args.run_config}: not a run configuration ({exc})") from exc
        run_config_json = text
        bus = config.bus
        if args.interface or args.channel or args.port:
            bus = bus_config(args.interface, args.channel, args.plant_channel, robot_port=args.port)
    else:
        bus = bus_config(args.interface, args.channel, args.plant_channel, robot_port=args.port)
    if bus.robot.interface == "virtual":
        raise ConfigError("the virtual interface lives inside one process; a recorder of its "
                          "own cannot hear it (use socketcan or udp_multicast, or "
                          "robot_emu.capture_run.record_in_process)")
    asked = int(args.receive_buffer_kib * 1024)
    sources = open_sources(bus, roles, receive_buffer_bytes=asked)
    for source in sources:
        granted = getattr(source, "receive_buffer_bytes", None)
        if granted is not None and granted < asked:
            print(f"warning: {source.name}: socket receive buffer {granted // 1024} KiB, not the "
                  f"{asked // 1024} KiB asked: net.core.rmem_max caps it for a process without "
                  f"CAP_NET_ADMIN (`sysctl -w net.core.rmem_max={asked}` lifts the cap); a burst "
                  f"beyond it is dropped and counted", file=sys.stderr)
    decoder = None
    if not args.no_decode:
        from robot_emu.capture_run import decoder_for_sources
        decoder = decoder_for_sources(sources)
    attachments = capture_attachments(run_config_json)
    if run_config_json is not None:
        from robot_emu.capture_run import setup_attachments
        try:
            attachments += setup_attachments(config)
        except OSError as exc:
            raise ConfigError(f"{args.run_config}: a file it names cannot be read ({exc})") from exc
    writer = CaptureWriter(
        out, metadata=capture_metadata(bus, sources),
        attachments=attachments,
        chunk_size_bytes=int(args.chunk_size_kib * 1024), flush_interval_s=args.flush_interval_s,
        compression=args.compression,
        max_bytes=int(args.rotate_size_mib * 2**20) if args.rotate_size_mib else None,
        max_duration_s=args.rotate_time_s)
    final = (lambda: directory_attachments(args.attach_dir)) if args.attach_dir else None
    recorder = Recorder(sources, writer, decoder=decoder, final_attachments=final)
    recorder.install_signal_handlers()
    names = ", ".join(f"{s.name} ({s.role}: {bus.endpoint(s.role).describe()})" for s in sources)
    print(f"robot-emu record: {names} -> {out}"
          f"{'' if decoder else ' (raw frames only)'}; Ctrl-C to stop", file=sys.stderr)

    def ready() -> None:
        if args.ready_file:
            Path(args.ready_file).write_text("ready\n")

    last = {"frames": 0, "t": 0.0}

    def progress(report) -> None:
        if args.quiet:
            return
        n, t = report.total_frames, report.duration_s
        rate = (n - last["frames"]) / (t - last["t"]) if t > last["t"] else 0.0
        last.update(frames=n, t=t)
        drops = sum(report.drops.values())
        print(f"recording: {n} frames, {rate:.0f} frames/s, interface drops {drops}, "
              f"{t:.0f} s", file=sys.stderr, flush=True)

    report = recorder.run(duration_s=args.duration_s, max_frames=args.max_frames,
                          on_ready=ready, on_progress=progress)
    print(report.summary(), file=sys.stderr)
    if args.json:
        print(json.dumps({"type": "report", "frames": report.frames, "drops": report.drops,
                          "rejected": report.rejected, "duration_s": report.duration_s,
                          "files": [str(f) for f in report.files],
                          "stopped_by": report.stopped_by, "attached": report.attached}),
              flush=True)
    if any(report.drops.values()):
        print("warning: the interface dropped frames (socket receive queue overflow); "
              "the capture is incomplete where the counts say", file=sys.stderr)
        return EXIT_DROPS
    return 0
