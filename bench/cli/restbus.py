"""``canloop restbus``: every DBC node as a restbus simulation, and the rate table.

Each node runs as its own process sending its DBC messages with start values (correct IDs,
cycle times, counters, CRCs, heartbeats) while the bench sequences, records and supervises;
then every message's measured period against its DBC cycle time. A check of the bus, the
COM layer and the timing of a machine, without any application.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench.cli.commands import add_command
from bench.harness.run import TRACES_DIR, new_run_dir, run_bench
from bench.harness.sequencer import Timing
from bench.scenarios.processes import DEMO_PROCESSES
from bench.trace import from_messages, rates, read_trace
from bench.trace.busload import exact_bits
from canloop import DEFAULT_DBC
from canloop.argtypes import positive_float
from canloop.busspec import DEFAULT_BUS_SPEC, BusSpecError, parse_bus_spec
from canloop.com.matrix import Matrix, MatrixError, nominal_bus_load


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "restbus")
    parser.add_argument("--bus", default=DEFAULT_BUS_SPEC, help="bus spec (default %(default)s)")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument("--duration", type=positive_float, default=10.0, help="seconds in RUN")
    parser.add_argument("--out", type=Path, default=TRACES_DIR, help="folder for run folders")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        matrix = Matrix.load(args.dbc)
        parse_bus_spec(args.bus)  # a bad spec fails before any folder or process exists
    except (MatrixError, BusSpecError) as exc:
        print(f"canloop restbus: {exc}", file=sys.stderr)
        return 2
    if args.out.exists() and not args.out.is_dir():
        print(
            f"canloop restbus: --out {args.out} is a file, not a folder for runs", file=sys.stderr
        )
        return 2
    run_dir = new_run_dir(args.out, "restbus")
    print(
        f"canloop restbus: {len(DEMO_PROCESSES)} node processes on {args.bus}, "
        f"{args.duration:.0f} s; run folder {run_dir}"
    )
    try:
        result = run_bench(
            DEMO_PROCESSES,
            bus_spec=args.bus,
            matrix=matrix,
            timing=Timing(run_time=args.duration),
            run_dir=run_dir,
        )
    except BusSpecError as exc:
        print(f"canloop restbus: {exc}", file=sys.stderr)
        return 2
    if result.startup_failed or result.run_window is None:
        print(
            f"canloop restbus: not every node came up; see the node logs in {run_dir / 'logs'}",
            file=sys.stderr,
        )
        return 1
    start, end = result.run_window
    frames = read_trace(result.trace)
    table = rates.rate_table(frames, matrix, start + 1.0, end)  # 1 s warm-up
    print()
    print(rates.format_rate_table(table))
    _rows, nominal = nominal_bus_load(matrix)
    in_window = [f for f in frames if start <= f.timestamp < end]
    bits = int(exact_bits(from_messages(in_window)).total.sum())
    measured = 100.0 * bits / (end - start) / matrix.bitrate
    print(
        f"\n{result.frames_recorded} frames recorded; {len(in_window) / (end - start):.0f} "
        f"frames/s during RUN; bus load {measured:.1f} % measured (exact stuffing), "
        f"{nominal:.1f} % nominal (worst-case stuffing, {matrix.bitrate // 1000} kbit/s)"
    )
    worst = max(table, key=lambda r: abs(r.mean_error))
    print(f"worst mean-period error: {worst.label} {100 * worst.mean_error:+.2f} %")
    for name, record in result.nodes.items():
        print(f"node {name}: exit code {record['exit_code']}")
    print(f"trace: {result.trace}\nsummary: {run_dir / 'summary.json'}")
    (run_dir / "rates.json").write_text(json.dumps([r.as_dict() for r in table], indent=2))
    return 0
