"""One module per `robot-emu` subcommand: each has add_parser(subparsers) and run(args)."""

import argparse


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each default shown once: appended only where it says something (not None, not
    False for a switch) and where the help text does not already state it."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if "%(default)" in text or "default" in text.lower() or default is None \
                or default is False or default is argparse.SUPPRESS \
                or isinstance(action, (argparse._StoreTrueAction, argparse._HelpAction,
                                       argparse._VersionAction)):
            return text
        return super()._get_help_string(action)
