"""One module per `robot-emu` subcommand: each has add_parser(subparsers) and run(args)."""
