"""``canloop`` command line: one module per subcommand, each adding its own parser.

Only the module of the command being run is imported (bench/cli/commands.py says why); the
others are listed in ``canloop --help`` from the table, with their line of help.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from bench.cli.commands import COMMANDS

_OPTIONS_WITH_A_VALUE = ("--log-level",)


def main(argv: Sequence[str] | None = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="canloop", description="CAN-first ECU bench")
    parser.add_argument("--log-level", default="WARNING")
    sub = parser.add_subparsers(dest="command", required=True)
    chosen = command_of(arguments)
    chosen_module = COMMANDS[chosen][0] if chosen is not None else None
    for name, (module, help_line) in COMMANDS.items():
        if module != chosen_module:
            sub.add_parser(name, help=help_line)  # listed; its options come with its module
        elif name == chosen:
            importlib.import_module(module).add_parser(sub)  # all of its module's commands
        # else: another command of the chosen one's module, which added it
    args = parser.parse_args(arguments)
    logging.basicConfig(
        level=args.log_level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    return int(args.func(args))


def command_of(arguments: Sequence[str]) -> str | None:
    """The subcommand ``arguments`` name (None for none, or one that does not exist: then
    argparse says what is wrong)."""
    skip = False
    for argument in arguments:
        if skip:
            skip = False
        elif argument in _OPTIONS_WITH_A_VALUE:
            skip = True
        elif not argument.startswith("-"):
            return argument if argument in COMMANDS else None
    return None


if __name__ == "__main__":
    sys.exit(main())
