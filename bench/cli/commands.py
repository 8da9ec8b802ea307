"""The ``canloop`` subcommands: each one's name, the module that implements it, and its line
of help in ``canloop --help``.

The table exists so that ``canloop CMD`` imports only CMD's module: a command needs only its
own module, and the others (aiohttp for the planner, Ray for campaigns, the scenarios)
cost 0.7 s of imports on this machine and several seconds in the guest kernel of the
SocketCAN tests, where every system call is slow.
"""

from __future__ import annotations

import argparse

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("bench.cli.run", "run a scenario and judge it from its trace"),
    "demo": ("bench.cli.run", "the main job: canloop run catchup"),  # run.DEMO_SCENARIO
    "catalogue": ("bench.cli.catalogue", "list or run the standard test-case catalogue"),
    "campaign": ("bench.cli.campaign", "run a campaign file's matrix of runs"),
    "compare": ("bench.cli.compare", "eco-ACC against the baseline controller over several seeds"),
    "restbus": ("bench.cli.restbus", "run every node as a restbus simulation; rate table"),
    "stats": ("bench.cli.stats", "message rates, decode errors and bus load of a trace"),
    "convert": ("bench.cli.convert", "convert a trace between .log/.asc/.blf/.mcap/.mf4"),
    "record": ("bench.cli.record", "record a bus to a trace file"),
    "replay": ("bench.cli.replay", "replay a trace onto a bus (canplayer-like)"),
    "process-replay": (
        "bench.cli.process_replay",
        "replay one ECU on a recorded trace and diff its outputs",
    ),
    "report": ("bench.cli.report", "figures, rate/jitter table and bus load of a run"),
    "dbc": ("bench.cli.dbc", "print the DBC's messages and nominal bus load"),
    "diag": ("bench.cli.diag", "UDS with one ECU: DTCs, DIDs, sessions, reset, routines"),
    "hub": ("bench.cli.hub", "run the hub of an embedded bus in the foreground"),
    "keys": ("bench.cli.keys", "create or show the SecOC key of the actuator commands"),
    "planner": ("bench.cli.planner", "the cloud planner: serve it, or plan one request"),
}


def add_command(
    sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str, **kwargs: object
) -> argparse.ArgumentParser:
    """The parser of command ``name``, with its help from the table."""
    return sub.add_parser(name, help=COMMANDS[name][1], **kwargs)  # type: ignore[arg-type]
