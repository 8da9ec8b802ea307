"""The process-replay reference folder: one recorded input trace, one output trace per node.

Layout (``traces/reference/`` by default, committed to the repository)::

    manifest.json   where the input came from, the replay window, each node's arguments
    input.blf       an excerpt of a real closed-loop run (every frame on the bus)
    MAB.blf         what MAB sent when replayed on input.blf (the reference outputs)
    EPC.blf         the same for EPC

The output traces are replay outputs, not the live run's: a replay is exact, so the check is
exact, and a reference changes only when someone asks for it (``--update-refs``) after
deciding that the new behaviour is the intended one.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from bench.replay.process_replay import (
    CONFIGS,
    Comparison,
    ReplayRun,
    compare_outputs,
    config_for,
    replay_node,
)
from bench.scenarios import SCENARIOS
from bench.trace import TraceReadError, from_messages, load_frames, read_trace
from bench.trace.writers import open_writer
from canloop.com.matrix import Matrix
from canloop.com.node import CONTROL_MESSAGE, Application, ScenarioState

REFERENCE_DIR = Path(__file__).resolve().parents[2] / "traces" / "reference"
MANIFEST = "manifest.json"
INPUT_NAME = "input.blf"


class ReferenceError(ValueError):
    """A reference folder that cannot be used; the message names the file."""


@dataclass(frozen=True)
class ReferenceSet:
    directory: Path
    input_name: str
    start: float  # replay window, bus time of the input trace
    end: float
    node_args: dict[str, list[str]]  # node -> its command-line arguments in the run
    source: dict[str, Any]

    @property
    def input(self) -> Path:
        return self.directory / self.input_name

    def outputs(self, node: str) -> Path:
        return self.directory / f"{node}.blf"

    @classmethod
    def load(cls, directory: Path) -> ReferenceSet:
        path = directory / MANIFEST
        try:
            raw = json.loads(path.read_text())
            return cls(
                directory=directory,
                input_name=str(raw["input"]),
                start=float(raw["start"]),
                end=float(raw["end"]),
                node_args={str(k): [str(a) for a in v] for k, v in raw["nodes"].items()},
                source=dict(raw.get("source", {})),
            )
        except FileNotFoundError:
            raise ReferenceError(
                f"{path}: no such manifest (is {directory} a reference folder?)"
            ) from None
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ReferenceError(f"{path}: not a process-replay manifest: {exc!r}") from exc

    def save(self) -> None:
        manifest = {
            "description": "process-replay references: canloop process-replay NODE --ref DIR",
            "input": self.input_name,
            "start": self.start,
            "end": self.end,
            "nodes": self.node_args,
            "source": self.source,
        }
        (self.directory / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")


def write_trace(path: Path, frames: Sequence[can.Message]) -> None:
    """Write ``frames`` to ``path`` (format by suffix), replacing it only once complete."""
    partial = path.with_name(f".{path.name}.partial{path.suffix}")
    writer = open_writer(partial)
    try:
        for frame in frames:
            writer.on_message_received(frame)
    finally:
        writer.stop()
    partial.replace(path)


@dataclass(frozen=True)
class Verdict:
    node: str
    run: ReplayRun
    reference: Path
    comparison: Comparison | None  # None: there was no reference yet
    updated: bool  # the reference file was (re)written

    @property
    def ok(self) -> bool:
        """Matches the reference, or the reference was replaced by what it does now."""
        return self.updated or (self.comparison is not None and self.comparison.ok)


def check_node(
    refs: ReferenceSet,
    node: str,
    matrix: Matrix,
    *,
    app: Application | None = None,
    update: bool = False,
) -> Verdict:
    """Replay ``node`` on the reference input and diff against its reference outputs.

    ``app``: replay this application instead of the one the node's arguments build (to
    try a change, or in tests). ``update``: write the new outputs as the reference if they
    differ from it (or there is none).
    """
    config = config_for(node)
    if node not in refs.node_args:
        raise ReferenceError(f"{refs.directory / MANIFEST}: no entry for node {node}")
    path = refs.outputs(node)
    if not path.exists() and not update:
        raise ReferenceError(
            f"{path}: no reference outputs for {node}; make them with --update-refs"
        )
    try:
        frames = read_trace(refs.input)
        expected = load_frames(path) if path.exists() else None
    except TraceReadError as exc:
        raise ReferenceError(str(exc)) from exc
    app = app or config.build_app(matrix, refs.node_args[node])
    run = replay_node(node, app, matrix, frames, start=refs.start, end=refs.end)
    comparison = None
    if expected is not None:
        got = from_messages(run.outputs)
        comparison = compare_outputs(expected, got, matrix, config, origin=refs.start)
    # An unchanged behaviour keeps its file: the ignored signals (CPU time) differ on every
    # run, and rewriting would only make noise in the repository.
    write = update and (comparison is None or not comparison.ok)
    if write:
        write_trace(path, run.outputs)
    return Verdict(node, run, path, comparison, write)


def run_start(frames: Sequence[can.Message], matrix: Matrix) -> float:
    """Bus time of the first ``BENCH_Control`` frame saying RUN."""
    control = matrix.get(CONTROL_MESSAGE)
    for frame in frames:
        if (
            frame.arbitration_id == control.frame_id
            and len(frame.data) == control.length
            and int(control.decode(frame.data)["ScenarioState"]) == ScenarioState.RUN
        ):
            return frame.timestamp
    raise ReferenceError(f"no {CONTROL_MESSAGE} frame with ScenarioState RUN in the trace")


def new_reference_input(
    trace: Path,
    directory: Path,
    matrix: Matrix,
    *,
    scenario: str,
    window: tuple[float, float],
) -> ReferenceSet:
    """Cut ``window`` (seconds after RUN started) out of a run's trace as the new input.

    Each node's arguments come from the scenario's process table, so the replayed
    application is configured as it was in the run. The node outputs must be regenerated
    afterwards (they belong to the old input).
    """
    if scenario not in SCENARIOS:
        raise ReferenceError(f"no scenario {scenario!r} (have {sorted(SCENARIOS)})")
    try:
        frames = read_trace(trace)
    except TraceReadError as exc:
        raise ReferenceError(str(exc)) from exc
    begin = run_start(frames, matrix)
    start, end = begin + window[0], begin + window[1]
    excerpt = [f for f in frames if start <= f.timestamp < end]
    if not excerpt:
        raise ReferenceError(f"{trace}: no frames between {window[0]} and {window[1]} s of RUN")
    directory.mkdir(parents=True, exist_ok=True)
    write_trace(directory / INPUT_NAME, excerpt)
    # A format need not keep the absolute time base: BLF stores no start time before 1990,
    # so a virtual-time excerpt (bus time from 0) reads back shifted to start at 0. The
    # window follows what the input file gives back, or it would select nothing of it.
    shift = read_trace(directory / INPUT_NAME)[0].timestamp - excerpt[0].timestamp
    start, end = start + shift, end + shift
    args = {p.name: list(p.args) for p in SCENARIOS[scenario].processes if p.name in CONFIGS}
    refs = ReferenceSet(
        directory=directory,
        input_name=INPUT_NAME,
        start=start,
        end=end,
        node_args=args,
        source={
            "trace": trace.name,
            "scenario": scenario,
            "window_after_run_start_s": list(window),
            "frames": len(excerpt),
        },
    )
    refs.save()
    return refs
