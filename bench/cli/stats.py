"""``canloop stats TRACE``: per-message counts, rates and periods, decode errors, bus load.

Reads every format :func:`bench.trace.read_trace` reads (``.log``, ``.asc``, ``.blf``,
``.mcap``, ``.mf4``, ``.csv`` of python-can or SavvyCAN/GVRET, ...), decodes with the DBC at
once per message (:mod:`bench.trace`), and prints — or with ``--json`` emits — one row per
message instance with count, mean rate, period mean / min / max / relative std and the DBC
cycle time; frames the DBC does not describe (unknown IDs) or whose length disagrees with
it, counted; and the bus load over the trace and in its busiest second.

Malformed frames do not stop it: a line that is not a frame, or a frame that cannot be one
(an 11-bit ID above 0x7FF, a DLC the data does not fill, ...), is counted, listed with its
line or frame number and the reason, and left out of every figure. A file that is not a
trace at all (no frame in it, a broken container, a cut-off end) is still refused.

Bus load counts every frame's exact length on the wire — its own stuff bits and CRC, as
``canbusload -e`` does, CAN FD's data phase at the data bit rate (:mod:`bench.trace.busload`)
— and, next to it, the worst-case bound (Davis et al. 2007) a schedulability analysis uses.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from bench.cli.commands import add_command
from bench.trace import (
    DecodedTrace,
    FrameArrays,
    Malformed,
    TraceReadError,
    bus_load,
    decode,
    from_messages,
    read_trace_tolerant,
)
from bench.trace.rates import rate_rows
from canloop import DEFAULT_DBC
from canloop.com.matrix import Matrix, MatrixError

MALFORMED_PRINTED = 10  # malformed lines / frames listed in the text summary
MALFORMED_IN_JSON = 100  # ... and in --json


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "stats")
    parser.add_argument("trace", type=Path)
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.set_defaults(func=run)


def summarise(
    frames: FrameArrays,
    decoded: DecodedTrace,
    matrix: Matrix,
    malformed: list[Malformed] | None = None,
) -> dict[str, Any]:
    t = frames.timestamp
    duration = float(t.max() - t.min()) if len(t) > 1 else 0.0
    exact = bus_load(frames, matrix.bitrate)
    bound = bus_load(frames, matrix.bitrate, worst_case=True)
    rows = []
    for row in rate_rows(decoded, matrix):
        entry = row.as_dict()
        entry["label"] = row.label
        entry["frame_id"] = matrix.get(row.name).frame_id
        entry["rate_hz"] = 1e3 / row.mean_ms if row.mean_ms > 0 else math.inf
        entry["length_mismatch"] = decoded.length_mismatch.get(row.name, 0)
        rows.append(entry)
    return {
        "frames": decoded.frames_total,
        "duration_s": duration,
        "error_frames": decoded.error_frames,
        "remote_frames": decoded.remote_frames,
        "messages": rows,
        "length_mismatch": decoded.length_mismatch,
        "unknown_ids": {f"0x{k:X}": v for k, v in sorted(decoded.unknown_ids.items())},
        "diagnostic_frames": decoded.diagnostic_frames,
        "bus_load_percent": exact.mean_percent,
        "peak_second_load_percent": exact.peak_percent,
        "peak_second_start": exact.peak_start,
        "bus_load_worst_case_percent": bound.mean_percent,
        "peak_second_load_worst_case_percent": bound.peak_percent,
        "bitrate": matrix.bitrate,
        "malformed_count": len(malformed or []),
        "malformed": [m.as_dict() for m in (malformed or [])[:MALFORMED_IN_JSON]],
    }


def _print(path: Path, summary: dict[str, Any]) -> None:
    print(
        f"{path}: {summary['frames']} frames over {summary['duration_s']:.3f} s; "
        f"{summary['error_frames']} error, {summary['remote_frames']} remote frames"
    )
    _print_malformed(summary)
    print(
        f"{'message':<24} {'id':>5} {'count':>7} {'Hz':>8} {'mean':>8} {'min':>7} "
        f"{'max':>7} {'rel std':>7} {'DBC':>5} {'bad len':>7}"
    )
    for r in summary["messages"]:
        cycle = f"{r['cycle_ms']:.0f}" if r["cycle_ms"] else "-"
        print(
            f"{r['label']:<24} {r['frame_id']:>#5x} {r['count']:>7} {r['rate_hz']:>8.2f} "
            f"{r['mean_ms']:>8.3f} {r['min_ms']:>7.2f} {r['max_ms']:>7.2f} "
            f"{r['rel_std']:>7.4f} {cycle:>5} {r['length_mismatch']:>7}"
        )
    for name, count in summary["length_mismatch"].items():
        if not any(r["name"] == name for r in summary["messages"]):
            print(f"{name}: {count} frames with a length the DBC does not allow")
    if summary["diagnostic_frames"]:
        print(f"diagnostic (UDS on ISO-TP) frames: {summary['diagnostic_frames']}")
    unknown = summary["unknown_ids"]
    if unknown:
        shown = ", ".join(f"{k} ({v})" for k, v in list(unknown.items())[:12])
        more = f" and {len(unknown) - 12} more" if len(unknown) > 12 else ""
        print(f"unknown IDs: {sum(unknown.values())} frames: {shown}{more}")
    print(
        f"bus load {summary['bus_load_percent']:.1f} % mean, "
        f"{summary['peak_second_load_percent']:.1f} % in the busiest second "
        f"(exact stuffing, {summary['bitrate'] // 1000} kbit/s); worst-case bound "
        f"{summary['bus_load_worst_case_percent']:.1f} % mean, "
        f"{summary['peak_second_load_worst_case_percent']:.1f} % busiest second"
    )


def _print_malformed(summary: dict[str, Any]) -> None:
    count = summary["malformed_count"]
    if not count:
        return
    print(f"{count} malformed (left out of every figure below):")
    for m in summary["malformed"][:MALFORMED_PRINTED]:
        where = ", ".join(f"{key} {m[key]}" for key in ("line", "frame") if m[key] is not None)
        shown = f": {m['text']!r}" if m["text"] and m["frame"] is None else ""
        print(f"  {where or 'file'}: {m['reason']}{shown}")
    if count > MALFORMED_PRINTED:
        print(f"  ... and {count - MALFORMED_PRINTED} more (--json lists {MALFORMED_IN_JSON})")


def run(args: argparse.Namespace) -> int:
    try:
        matrix = Matrix.load(args.dbc)
        contents = read_trace_tolerant(args.trace)
    except (MatrixError, TraceReadError) as exc:
        print(f"canloop stats: {exc}", file=sys.stderr)
        return 2
    frames = from_messages(contents.frames)
    summary = summarise(frames, decode(frames, matrix), matrix, contents.malformed)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print(args.trace, summary)
    return 0
