"""One module per `robot-emu` subcommand: each has add_parser(subparsers) and run(args)."""

import argparse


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
