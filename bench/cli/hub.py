"""``canloop hub NAME``: run an embedded bus hub in the foreground."""

from __future__ import annotations

import argparse

from bench.cli.commands import add_command
from canloop.embedded import hub


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "hub")
    parser.add_argument("name", help="embedded bus name, e.g. demo")
    parser.add_argument("--idle-exit", type=float, default=None, metavar="SECONDS")
    parser.add_argument("--clock", choices=("real", "virtual"), default="real")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    argv = [args.name, "--clock", args.clock]
    if args.idle_exit is not None:
        argv += ["--idle-exit", str(args.idle_exit)]
    return hub.main(argv)
