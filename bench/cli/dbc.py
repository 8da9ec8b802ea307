"""``canloop dbc``: the communication matrix, its nominal bus load, and a picture of it."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import graphviz

from bench.analysis.network_graph import network_graph, to_dot
from bench.cli.commands import add_command
from canloop import DEFAULT_DBC
from canloop.com.matrix import Matrix, MatrixError, nominal_bus_load

GRAPH_SUFFIXES = (".svg", ".png", ".dot")
PNG_DPI = 120  # dot's 72 dpi makes the small print of the node boxes hard to read


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "dbc")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--graph",
        action="append",
        metavar="FILE",
        help="draw who sends what to whom at what rate into FILE.svg or FILE.png (needs "
        "Graphviz's dot), or write the graph's DOT source to FILE.dot; may be repeated",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        matrix = Matrix.load(args.dbc)
    except MatrixError as exc:
        print(f"canloop dbc: {exc}", file=sys.stderr)
        return 2
    if args.graph:
        return _write_graphs(matrix, [Path(p) for p in args.graph])
    rows, total = nominal_bus_load(matrix)
    if args.json:
        print(
            json.dumps(
                {
                    "bitrate": matrix.bitrate,
                    "load_percent": total,
                    "messages": [vars(r) for r in rows],
                },
                indent=2,
            )
        )
        return 0
    print(f"{args.dbc}: {len(matrix.messages)} messages, {matrix.bitrate // 1000} kbit/s")
    print(
        f"{'id':>5} {'message':<22} {'sender':<6} {'cycle':>6} {'frames/s':>8} "
        f"{'bits':>5} {'load %':>7}  e2e"
    )
    for row in rows:
        spec = matrix.get(row.name)
        print(
            f"{row.frame_id:>#5x} {row.name:<22} {','.join(spec.senders):<6} "
            f"{row.cycle_ms:>4.0f}ms {row.frames_per_s:>8.0f} {row.bits_per_frame:>5} "
            f"{row.load_percent:>7.2f}  {'counter+crc' if spec.e2e else ''}"
            f"{f'+mac{spec.secoc.mac_length}' if spec.secoc else ''}"
        )
    print(f"nominal bus load (worst-case bit stuffing): {total:.1f} %")
    return 0


def _write_graphs(matrix: Matrix, paths: list[Path]) -> int:
    """Every file rendered before any is written: a failure leaves no half of a set."""
    for path in paths:
        if path.suffix.lower() not in GRAPH_SUFFIXES:
            suffix = f"suffix {path.suffix!r}" if path.suffix else "no suffix"
            print(
                f"canloop dbc: --graph {path}: {suffix}, want one of {', '.join(GRAPH_SUFFIXES)}",
                file=sys.stderr,
            )
            return 2
    graph = network_graph(matrix)
    outputs: dict[Path, bytes] = {}
    for path in paths:
        fmt = path.suffix.lower().lstrip(".")
        if fmt == "dot":
            outputs[path] = to_dot(graph).encode()
            continue
        source = graphviz.Source(to_dot(graph, dpi=PNG_DPI if fmt == "png" else None))
        try:
            outputs[path] = source.pipe(format=fmt)
        except graphviz.ExecutableNotFound:
            print(
                f"canloop dbc: --graph {path} needs Graphviz's dot program, not found on "
                "PATH: install Graphviz (apt-get install graphviz), or write FILE.dot",
                file=sys.stderr,
            )
            return 2
        except graphviz.CalledProcessError as exc:
            error = (exc.stderr or b"").decode(errors="replace").strip().splitlines()
            print(f"canloop dbc: dot failed on {path}: {error[:1]}", file=sys.stderr)
            return 2
    for path, data in outputs.items():
        try:
            path.write_bytes(data)
        except OSError as exc:
            print(f"canloop dbc: cannot write {path}: {exc.strerror}", file=sys.stderr)
            return 2
        print(f"wrote {path}")
    return 0
