"""One module per `robot-emu` subcommand: each has add_parser(subparsers) and run(args).

Here: what they share: the parser class (a refused command line is one ``error:``
line, as every other error), the help formatter, ``type=`` callables made from the
libraries' parsers, and the flag groups several subcommands take.
"""

import argparse
from typing import Callable

from robot_emu.errors import UsageError
from robot_errors import RobotEmuError


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose refusal is a UsageError (the CLI prints it as one line)."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def parsed_by(parse: Callable[[str], object], what: str) -> Callable[[str], object]:
    """A ``type=`` for argparse from a library parser: its error becomes argparse's,
    which names the flag; ``what`` is the value's name in argparse's messages."""
    def convert(text: str):
        try:
            return parse(text)
        except RobotEmuError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    convert.__name__ = what
    return convert


def add_frame_selection(group, *, start_help: str, end_help: str) -> None:
    """--start-s, --end-s and --ids, as convert and replay take them."""
    from robot_bus.capture.replay import parse_ids
    group.add_argument("--start-s", type=float, metavar="S", help=start_help)
    group.add_argument("--end-s", type=float, metavar="S", help=end_help)
    group.add_argument("--ids", metavar="LIST", type=parsed_by(parse_ids, "CAN ID list"),
                       help="only these CAN IDs: comma list of IDs and inclusive ranges, "
                            "e.g. 0x080,0x200,0x181-0x187")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each default shown once: appended only where it says something (not None, not
    False for a switch) and where the help text does not already state it."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default     # --help and --version: SUPPRESS; a switch: False
        if default is None or default is False or default is argparse.SUPPRESS \
                or "default" in text.lower():
            return text
        return super()._get_help_string(action)
