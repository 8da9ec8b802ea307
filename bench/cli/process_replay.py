"""``canloop process-replay NODE``: replay one ECU on a recorded trace, diff its outputs.

Runs the node's real runtime and application in this process on virtual time (see
:mod:`bench.replay.process_replay`) and compares what it sends with the reference outputs in
``--ref`` (default ``traces/reference``). Exit 0 when every compared signal matches, 1 on a
mismatch (the diff table says which signal, when, by how much), 2 on unusable input.

``--update-refs`` replaces a node's reference outputs with the new ones when they differ.
``--new-input TRACE`` (with ``--update-refs``) first cuts a new input excerpt out of a run's
trace, then regenerates every node's reference outputs on it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.cli.commands import add_command
from bench.replay.process_replay import CONFIGS, format_comparison
from bench.replay.references import (
    REFERENCE_DIR,
    ReferenceError,
    ReferenceSet,
    Verdict,
    check_node,
    new_reference_input,
)
from bench.scenarios import SCENARIOS
from canloop import DEFAULT_DBC
from canloop.com.matrix import Matrix, MatrixError

ALL = "all"


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "process-replay")
    parser.add_argument("node", choices=[*sorted(CONFIGS), ALL])
    parser.add_argument(
        "--ref", type=Path, default=REFERENCE_DIR, help="reference folder (default %(default)s)"
    )
    parser.add_argument(
        "--update-refs",
        action="store_true",
        help="write the new outputs as the reference where they differ",
    )
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument(
        "--new-input",
        type=Path,
        metavar="TRACE",
        help="with --update-refs: cut a new input out of this run trace first",
    )
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), help="the run's scenario")
    parser.add_argument(
        "--window",
        default="28:53",
        help="seconds after RUN started to cut for --new-input (default %(default)s)",
    )
    parser.set_defaults(func=run)


def _window(text: str) -> tuple[float, float]:
    start, sep, end = text.partition(":")
    try:
        window = float(start), float(end)
    except ValueError:
        raise ReferenceError(f"--window {text!r}: expected START:END in seconds") from None
    if not sep or window[1] <= window[0]:
        raise ReferenceError(f"--window {text!r}: expected START:END with END > START")
    return window


def _report(verdict: Verdict, refs: ReferenceSet) -> None:
    run = verdict.run
    print(
        f"process replay {verdict.node} on {refs.input}: {run.inputs_fed} input frames, "
        f"{run.end - run.start:.1f} s replayed in {run.wall_seconds:.2f} s "
        f"({run.speedup:.0f}x real time), {len(run.outputs)} frames sent"
    )
    comparison = verdict.comparison
    if comparison is None:
        print(f"  new reference {verdict.reference} ({len(run.outputs)} frames)")
        return
    if verdict.updated:
        print(f"  updated {verdict.reference}; it differed from the new outputs:")
    elif comparison.ok:
        print(f"  PASS vs {verdict.reference}")
    else:
        print(f"  FAIL vs {verdict.reference}")
    print("  " + format_comparison(comparison).replace("\n", "\n  "))


def run(args: argparse.Namespace) -> int:
    try:
        if args.new_input is not None and not args.update_refs:
            raise ReferenceError("--new-input replaces the references: give --update-refs too")
        matrix = Matrix.load(args.dbc)
        if args.new_input is not None:
            if args.scenario is None:
                raise ReferenceError("--new-input needs --scenario (the nodes' arguments)")
            refs = new_reference_input(
                args.new_input,
                args.ref,
                matrix,
                scenario=args.scenario,
                window=_window(args.window),
            )
            for node in refs.node_args:
                refs.outputs(node).unlink(missing_ok=True)  # they belong to the old input
        else:
            refs = ReferenceSet.load(args.ref)
        # A new input makes every node's old outputs meaningless: all are regenerated.
        every = args.node == ALL or args.new_input is not None
        nodes = sorted(refs.node_args) if every else [args.node]
        verdicts = []
        for node in nodes:
            verdict = check_node(refs, node, matrix, update=args.update_refs)
            _report(verdict, refs)
            verdicts.append(verdict)
    except (MatrixError, ReferenceError, KeyError) as exc:
        reason = exc.args[0] if isinstance(exc, KeyError) else exc
        print(f"canloop process-replay: {reason}", file=sys.stderr)
        return 2
    return 0 if all(v.ok for v in verdicts) else 1
