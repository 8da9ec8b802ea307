"""``canloop replay TRACE --bus SPEC``: play a recorded trace onto live buses."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

import can

from bench.cli.commands import add_command
from bench.replay.player import E2ERefresher, IdFilter, play
from bench.trace import read_trace
from canloop import DEFAULT_DBC
from canloop.argtypes import non_negative_float
from canloop.busspec import BusSpecError, open_bus, parse_bus_spec
from canloop.com.matrix import Matrix, MatrixError
from canloop.com.secoc import KeyRing, default_key_path


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "replay")
    parser.add_argument("trace", type=Path)
    parser.add_argument("--bus", default=None, help="bus spec for every frame not mapped")
    parser.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="CHANNEL=SPEC",
        help="frames of the trace's CHANNEL go to bus SPEC (repeatable)",
    )
    parser.add_argument(
        "--speed",
        type=non_negative_float,
        default=1.0,
        help="time factor (2 = twice as fast; 0 = as fast as possible)",
    )
    parser.add_argument("--loop", type=int, default=1, help="play the trace this many times")
    parser.add_argument(
        "--include", default=None, metavar="IDS", help="only these IDs, e.g. 0x100,0x110-0x11F"
    )
    parser.add_argument("--exclude", default=None, metavar="IDS", help="never these IDs")
    parser.add_argument(
        "--refill-e2e",
        action="store_true",
        help="fresh alive counters and CRCs for E2E messages (needs the DBC), and fresh "
        "freshness values and MACs for authenticated ones (needs the SecOC key)",
    )
    parser.add_argument(
        "--key-file",
        type=Path,
        default=None,
        help="SecOC key for --refill-e2e (default $CANLOOP_KEY_FILE or "
        "~/.config/canloop/secoc.key; never created by replay)",
    )
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.set_defaults(func=run)


def _targets(args: argparse.Namespace) -> dict[str | None, str]:
    targets: dict[str | None, str] = {}
    for item in args.map:
        channel, eq, spec = item.partition("=")
        if not eq or not channel or not spec:
            raise ValueError(f"--map {item!r}: expected CHANNEL=SPEC, e.g. can0=canloop:demo")
        targets[channel] = spec
    if args.bus:
        targets[None] = args.bus
    if not targets:
        raise ValueError("give --bus SPEC and/or --map CHANNEL=SPEC")
    for spec in targets.values():
        parse_bus_spec(spec)
    return targets


def _replay_keys(given: Path | None) -> KeyRing:
    """The key to re-sign authenticated messages with; without one they keep their old MAC."""
    if given is not None:
        return KeyRing.load(given, create=False)
    path = default_key_path()
    if not path.exists() and not path.is_symlink():
        print(
            f"canloop replay: no SecOC key at {path}: authenticated messages keep their "
            "recorded MAC (receivers will reject them)",
            file=sys.stderr,
        )
        return KeyRing.absent()
    return KeyRing.load(path, create=False)


def run(args: argparse.Namespace) -> int:
    try:
        targets = _targets(args)
        id_filter = IdFilter.parse(args.include, args.exclude)
        if args.speed < 0 or args.loop < 1:
            raise ValueError("--speed must be >= 0 and --loop >= 1")
        refresher = (
            E2ERefresher(Matrix.load(args.dbc), keys=_replay_keys(args.key_file))
            if args.refill_e2e
            else None
        )
        frames = read_trace(args.trace)
    except (ValueError, BusSpecError, MatrixError) as exc:  # TraceReadError, KeyFileError too
        print(f"canloop replay: {exc}", file=sys.stderr)
        return 2
    with contextlib.ExitStack() as stack:
        buses: dict[str | None, can.BusABC] = {}
        try:
            for channel, spec in targets.items():
                parsed = parse_bus_spec(spec)
                extra = {"client_name": "replay"} if parsed.is_embedded else {}
                buses[channel] = stack.enter_context(open_bus(parsed, **extra))
        except BusSpecError as exc:
            print(f"canloop replay: {exc}", file=sys.stderr)
            return 2
        stats = play(
            frames,
            buses,
            speed=args.speed,
            loops=args.loop,
            id_filter=id_filter,
            transform=refresher,
        )
    print(
        f"{stats.sent} frames replayed ({stats.filtered} filtered, {stats.unmapped} on "
        f"unmapped channels); worst lateness {stats.max_lateness * 1e3:.2f} ms"
        + (
            f"; {refresher.refreshed} E2E frames refilled ({refresher.signed} re-authenticated)"
            if refresher
            else ""
        )
    )
    return 0
