"""``python tools/vcan_guest.py``: prepare, check, or run one command in the guest."""
from __future__ import annotations

import argparse
import shlex
import shutil
import signal
import sys

from .cache import (BUSYBOX_PACKAGE, GUEST_SCRATCH, GuestError, PREPARE_COMMANDS, PREREQ_EXIT,
                    PrerequisiteError, REQUIRED_COMMANDS, _missing_message, _read_current,
                    cache_dir, find_static_busybox, missing_packages, prepare)
from .initramfs import initramfs_path
from .qemu import run_in_guest


def _check() -> int:
    ok = True
    for cmd, pkg in REQUIRED_COMMANDS.items():
        path = shutil.which(cmd)
        ok &= path is not None
        print(f"{'ok' if path else 'MISSING':8} {cmd:22} {path or 'apt-get install ' + pkg}")
    bb = find_static_busybox()
    ok &= bb is not None
    print(f"{'ok' if bb else 'MISSING':8} {'static busybox':22} "
          f"{bb or 'apt-get install ' + BUSYBOX_PACKAGE}")
    for cmd, pkg in PREPARE_COMMANDS.items():
        path = shutil.which(cmd)
        print(f"{'ok' if path else 'missing':8} {cmd + ' (for --prepare)':22} "
              f"{path or 'apt-get install ' + pkg}")
    cache = cache_dir()
    manifest = _read_current(cache)
    if manifest is None:
        ok = False
        print(f"{'MISSING':8} {'guest kernel':22} none in {cache}: run --prepare")
    else:
        print(f"{'ok':8} {'guest kernel':22} {manifest['package']} {manifest['deb_version']} "
              f"in {manifest['dir']}")
        try:
            initrd = initramfs_path(manifest, build=False)
            there = initrd.is_file()
            print(f"{'ok' if there else 'stale':8} {'initramfs':22} "
                  f"{initrd if there else 'rebuilt on next run or --prepare'}")
        except PrerequisiteError:
            pass
    print("ready" if ok else "not ready")
    return 0 if ok else 1


def _parse_env(items: list[str]) -> dict[str, str]:
    env = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise argparse.ArgumentTypeError(f"--env wants K=V, got {item!r}")
        env[k] = v
    return env


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vcan_guest.py",
        description="Run ONE command in a throwaway QEMU (TCG) guest with real SocketCAN: "
                    "vcan0 and vcan1 up with mtu 72 (CAN FD), lo up with multicast, the host's "
                    "/ shared read-only as the guest's root, TMPDIR on a scratch tmpfs. "
                    "Prints the command's stdout/stderr and exits with its status.",
        epilog="Exit status: the command's; 124 on timeout; 2 if a prerequisite is missing. "
               "Cache: $ROBOT_EMU_GUEST_CACHE or ~/.cache/robot-emu/vcan-guest. "
               "Example: python tools/vcan_guest.py -- candump -n 1 vcan0")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--prepare", action="store_true",
                      help="only fetch/unpack the guest kernel and build the initramfs into the "
                           "cache (needs apt and the network), then exit")
    mode.add_argument("--check", action="store_true",
                      help="print which prerequisites and cache entries are present or missing; "
                           "exit 0 if a guest can boot")
    p.add_argument("--timeout-s", type=float, default=600.0, metavar="S",
                   help="kill the guest after S seconds of wall time, boot included, and exit "
                        "124 (default: %(default)s)")
    p.add_argument("--cwd", metavar="DIR",
                   help="directory to run the command in (default: the current directory; "
                        "the host's paths are the guest's)")
    p.add_argument("--env", action="append", default=[], metavar="K=V",
                   help="set an environment variable for the command (repeatable); adds to "
                        "PATH, HOME, LANG, VIRTUAL_ENV, PYTHONPATH, CI from the host and "
                        f"TMPDIR={GUEST_SCRATCH}")
    p.add_argument("--memory-mb", type=int, default=1024, metavar="MB",
                   help="guest memory (default: %(default)s)")
    p.add_argument("--smp", type=int, default=2, metavar="N",
                   help="guest CPUs (default: %(default)s)")
    p.add_argument("--keep-logs", metavar="DIR",
                   help="copy the console log, QEMU command line, cmd.sh and result files "
                        "into DIR")
    p.add_argument("--times", action="store_true",
                   help="after the command, print the boot and total wall times to stderr")
    p.add_argument("--debug", action="store_true",
                   help="show a traceback instead of one 'error: ...' line")
    p.add_argument("command", nargs=argparse.REMAINDER, metavar="-- COMMAND ARGS...",
                   help="the command to run in the guest, after '--'")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if "--" in argv:
        i = argv.index("--")
        args = parser.parse_args(argv[:i])
        if args.command:
            parser.error(f"unexpected arguments before '--': {args.command}")
        args.command = argv[i + 1:]
    else:
        args = parser.parse_args(argv)
    try:
        if args.check:
            return _check()
        if args.prepare:
            prepare(log=lambda s: print(f"vcan_guest: {s}", file=sys.stderr))
            return 0
        if not args.command:
            parser.error("no command given (put it after '--')")
        env = _parse_env(args.env)

        def on_output(name: str, data: bytes) -> None:
            stream = sys.stdout if name == "stdout" else sys.stderr
            stream.buffer.write(data)
            stream.flush()

        def on_term(signum, frame):
            raise KeyboardInterrupt
        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGHUP, on_term)
        missing = missing_packages()
        if missing:
            raise PrerequisiteError(_missing_message(missing))
        if _read_current(cache_dir()) is None:
            print("vcan_guest: no guest kernel cached yet; preparing", file=sys.stderr)
            prepare(log=lambda s: print(f"vcan_guest: {s}", file=sys.stderr))
        res = run_in_guest(args.command, timeout_s=args.timeout_s, cwd=args.cwd, env=env,
                           memory_mb=args.memory_mb, smp=args.smp, keep_logs=args.keep_logs,
                           on_output=on_output)
        if res.timed_out:
            print(f"error: timed out after {args.timeout_s:g} s (guest killed): "
                  f"{shlex.join(args.command)}", file=sys.stderr)
        elif args.times:
            print(f"vcan_guest: boot {res.boot_s:.1f} s, total {res.wall_s:.1f} s, "
                  f"exit {res.returncode}", file=sys.stderr)
        return res.returncode
    except KeyboardInterrupt:
        print("error: interrupted (guest killed)", file=sys.stderr)
        return 130
    except PrerequisiteError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return PREREQ_EXIT
    except (GuestError, OSError, ValueError, argparse.ArgumentTypeError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
