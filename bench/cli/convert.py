"""``canloop convert IN OUT``: between every trace format, without losing frames or flags.

Formats by suffix through python-can's registries: ``.log`` (candump -L), ``.asc``,
``.blf``, ``.mcap`` (canloop's writer, raw frames plus DBC-decoded channels), ``.mf4`` (ASAM
MDF4, asammdf's bus logging); ``.csv`` (SavvyCAN/GVRET or python-can) as a source only.
Timestamps stay absolute (ASC is read with its header date, not relative to the first
frame). Channels keep their names in .log and .mcap, their numbers elsewhere. The
output must not exist: a conversion never overwrites a trace. ``--salvage`` reads a cut-off
trace (a killed recorder, a copy cut short) up to its last complete frame, which every other
command refuses: the frames are saved to a new file, the broken one stays as it is.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.cli.commands import add_command
from bench.trace.reading import read_trace
from bench.trace.writers import open_writer

LOSSLESS_SUFFIXES = (".log", ".asc", ".blf", ".mcap", ".mf4")
SOURCE_SUFFIXES = (*LOSSLESS_SUFFIXES, ".csv")  # CSV: no CAN FD or remote flag to write


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "convert")
    parser.add_argument("source", type=Path)
    parser.add_argument("target", type=Path)
    parser.add_argument(
        "--salvage",
        action="store_true",
        help="read a truncated SOURCE up to its last complete frame",
    )
    parser.set_defaults(func=run)


def convert(source: Path, target: Path, *, salvage: bool = False) -> int:
    """Write every frame of ``source`` to ``target``; the number of frames."""
    for path, allowed in ((source, SOURCE_SUFFIXES), (target, LOSSLESS_SUFFIXES)):
        if path.suffix.lower() not in allowed:
            raise ValueError(f"{path}: suffix {path.suffix!r} is not one of {allowed}")
    if target.exists():
        raise FileExistsError(f"{target} exists; a conversion never overwrites a trace")
    if not target.parent.is_dir():
        raise FileNotFoundError(f"{target}: folder {target.parent} does not exist")
    # All of it first: a broken input leaves no output at all.
    frames = read_trace(source, salvage=salvage)
    partial = target.with_name(f".{target.name}.partial{target.suffix}")
    writer = open_writer(partial)
    try:
        for msg in frames:
            writer.on_message_received(msg)
    except BaseException:
        writer.stop()
        partial.unlink(missing_ok=True)
        raise
    writer.stop()
    partial.replace(target)  # the target appears complete or not at all
    return len(frames)


def run(args: argparse.Namespace) -> int:
    try:
        count = convert(args.source, args.target, salvage=args.salvage)
    except (ValueError, OSError) as exc:  # TraceReadError is a ValueError; exists, no folder
        print(f"canloop convert: {exc}", file=sys.stderr)
        return 2
    print(f"{args.source} -> {args.target}: {count} frames")
    return 0
