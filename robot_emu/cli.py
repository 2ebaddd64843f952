"""`robot-emu`: the command line of the emulated flexible-joint robot.

Subcommands live one per module in robot_emu.commands.  Without --debug an
error becomes one clean `error: ...` line and exit status 2.
"""
from __future__ import annotations

import argparse
import sys

from robot_emu import __version__
from robot_emu.commands import (ArgumentParser, capture, conformance, convert, gains, launch,
                                monitor, node, record, replay, simulate, test)
from robot_emu.errors import UsageError
from robot_errors import RobotEmuError

COMMANDS = (simulate, gains, launch, node, monitor, record, replay, convert, capture, test,
            conformance)
EXPECTED_ERRORS = (RobotEmuError, OSError)     # one clean line; anything else is a bug


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="robot-emu",
        description="Emulator of a 7-axis flexible-joint robot: joint DSPs running the "
                    "Albu-Schaeffer/Hirzinger state-feedback law (C kernel), a robot "
                    "controller and the plant.")
    parser.add_argument("--version", action="version", version=f"robot-emu {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(f"error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except EXPECTED_ERRORS as exc:
        if args.debug:
            raise
        print(f"error: {one_line(str(exc))}", file=sys.stderr)
        return 2


def one_line(message: str) -> str:
    """An error message as the single line the CLI promises (a parser's message may wrap)."""
    return "; ".join(part.strip() for part in message.splitlines() if part.strip())


if __name__ == "__main__":
    sys.exit(main())
