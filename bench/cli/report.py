"""``canloop report DIR``: figures like the paper's and a rate/jitter table from a run's trace.

The figure type comes from what the trace holds: SPaT frames naming real stop lines make it
an urban run (time–space diagram with red intervals, speed and wheel force over position),
otherwise the ground truth and vehicle state make it car following (gap, speed and wheel
force over time). Next to the PNGs, ``report.md`` holds the per-message rate and jitter
table of the RUN phase (after a warm-up), the bus load, and what the DBC could not decode.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.analysis.metrics import WARMUP
from bench.analysis.report import following_report
from bench.analysis.report_urban import profile_figure, time_space_figure
from bench.analysis.signals import Series
from bench.analysis.spat import has_stop_lines, signal_timelines
from bench.cli.commands import add_command
from bench.trace import DecodedTrace, FrameArrays, TraceReadError, bus_load, decode, load_frames
from bench.trace.rates import RateRow, rate_rows
from canloop import DEFAULT_DBC
from canloop.com.matrix import Matrix, MatrixError
from canloop.com.node import CONTROL_MESSAGE, ScenarioState

TRACE_SUFFIXES = (".log", ".asc", ".blf", ".mcap", ".trc", ".csv")
FOLLOWING = ("ENV_GroundTruth", "PLANT_VehicleState", "EPC_Lead", "MAB_LongCmd", "EPC_RoutePlan")


class ReportError(ValueError):
    """Nothing to report on; the message names the folder or file."""


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "report")
    parser.add_argument("folder", type=Path, help="run folder holding trace.<log|asc|blf|mcap>")
    parser.add_argument("--trace", help="file name of the trace in FOLDER (default: trace.*)")
    parser.add_argument("--out", type=Path, help="write the report here (default: FOLDER)")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.set_defaults(func=run)


def find_trace(folder: Path, name: str | None = None) -> Path:
    if not folder.is_dir():
        raise ReportError(f"{folder}: not a folder")
    if name is not None:
        path = folder / name
        if not path.is_file():
            raise ReportError(f"{path}: no such trace")
        return path
    found = sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() in TRACE_SUFFIXES and not p.name.startswith(".")
    )
    named = [p for p in found if p.stem == "trace"]
    if named:
        return named[0]
    if len(found) == 1:
        return found[0]
    if not found:
        raise ReportError(f"{folder}: no trace ({', '.join(TRACE_SUFFIXES)}) in this folder")
    names = ", ".join(p.name for p in found)
    raise ReportError(f"{folder}: several traces ({names}); choose one with --trace")


def run_window(frames: FrameArrays, decoded: DecodedTrace) -> tuple[float, float]:
    """RUN start to its end (READOUT or STOP) from BENCH_Control; the whole trace where it
    has none."""
    t = frames.timestamp
    start, end = float(t.min()), float(t.max())
    control = decoded.messages.get(CONTROL_MESSAGE)
    if control is not None and len(control.t):
        state = np.asarray(control.signals["ScenarioState"])
        running = np.flatnonzero(state == ScenarioState.RUN)
        if len(running):
            start = float(control.t[running[0]])
            stops = np.flatnonzero((state != ScenarioState.RUN) & (control.t > start))
            end = float(control.t[stops[0]]) if len(stops) else end
    return start, end


def _series(decoded: DecodedTrace, matrix: Matrix, names: Sequence[str]) -> dict[str, Series]:
    out = {}
    for name in names:
        message = decoded.messages.get(name)
        if message is None:
            signals = [s.name for s in matrix.get(name).message.signals]
            out[name] = Series(np.array([]), {s: np.array([]) for s in signals})
        else:
            values = {k: np.asarray(v, dtype=float) for k, v in message.signals.items()}
            out[name] = Series(message.t, values)
    return out


@dataclass(frozen=True)
class Report:
    kind: str  # "urban", "car following" or "none"
    figures: list[Path]
    markdown: Path


def _rate_markdown(rows: Sequence[RateRow]) -> list[str]:
    lines = [
        "| message | DBC cycle ms | frames | mean period ms | error % | min ms | max ms "
        "| jitter (std) ms | rel std |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        cycle = f"{r.cycle_ms:.0f}" if r.cycle_ms else "-"
        error = f"{100 * r.mean_error:.2f}" if r.cycle_ms else "-"
        lines.append(
            f"| {r.label} | {cycle} | {r.count} | {r.mean_ms:.3f} | {error} | {r.min_ms:.2f} "
            f"| {r.max_ms:.2f} | {r.std_ms:.3f} | {r.rel_std:.4f} |"
        )
    return lines


def make_report(trace: Path, out: Path, matrix: Matrix) -> Report:
    frames = load_frames(trace)
    if not len(frames):
        raise ReportError(f"{trace}: the trace holds no frames")
    decoded = decode(frames, matrix)
    start, end = run_window(frames, decoded)
    out.mkdir(parents=True, exist_ok=True)
    title = f"canloop report: {trace.parent.name}/{trace.name}"
    have = {name for name, m in decoded.messages.items() if len(m.t)}
    figures: list[Path] = []
    needed = {"ENV_GroundTruth", "PLANT_VehicleState"}
    if has_stop_lines(decoded) and needed <= have:
        kind = "urban"
        series = _series(decoded, matrix, FOLLOWING)
        timelines = signal_timelines(decoded)
        figures = [out / "urban-time-space.png", out / "urban-profile.png"]
        time_space_figure(series, timelines, start, figures[0], title)
        profile_figure(series, timelines, figures[1], title)
    elif needed <= have:
        kind = "car following"
        series = _series(decoded, matrix, FOLLOWING)
        figures = [out / "following.png"]
        following_report(series, start, figures[0], title)
    else:
        kind = "none"
    load = bus_load(frames, matrix.bitrate)
    mean_load, peak_load = load.mean_percent, load.peak_percent
    rows = rate_rows(decoded, matrix, start + WARMUP, end)
    lines = [
        f"# {title}",
        "",
        f"Trace `{trace.name}`: {len(frames)} frames over "
        f"{float(frames.timestamp.max() - frames.timestamp.min()):.1f} s; "
        f"analysed window {end - start:.1f} s; figure type: {kind}.",
        "",
    ]
    if kind == "none":
        lines += [
            "No figure: the trace has no ENV_GroundTruth and PLANT_VehicleState frames.",
            "",
        ]
    lines += [f"![{p.stem}]({p.name})" for p in figures] + ([""] if figures else [])
    if kind == "urban":
        lines += ["## Signals", "", "| signal | stop line m | red intervals (s after start) |"]
        lines += ["|---:|---:|---|"]
        for line in signal_timelines(decoded):
            spans = ", ".join(f"{a - start:.1f}–{b - start:.1f}" for a, b in line.red) or "-"
            lines.append(f"| {line.intersection} | {line.stop_line:.1f} | {spans} |")
        lines.append("")
    lines += [
        "## Bus load",
        "",
        f"{mean_load:.1f} % mean, {peak_load:.1f} % in the busiest second "
        f"(exact bit stuffing, {matrix.bitrate // 1000} kbit/s).",
        "",
        f"## Message rates and jitter (from {WARMUP:.0f} s after the start of RUN)",
        "",
        *_rate_markdown(rows),
        "",
    ]
    problems = []
    if decoded.unknown_ids:
        unknown = ", ".join(f"0x{k:X} ({v})" for k, v in sorted(decoded.unknown_ids.items()))
        problems.append(f"- frames of IDs the DBC does not describe: {unknown}")
    for name, count in decoded.length_mismatch.items():
        problems.append(f"- {name}: {count} frames with a length the DBC does not allow")
    if decoded.error_frames:
        problems.append(f"- {decoded.error_frames} error frames")
    if problems:
        lines += ["## Not decoded", "", *problems, ""]
    markdown = out / "report.md"
    markdown.write_text("\n".join(lines))
    return Report(kind, figures, markdown)


def run(args: argparse.Namespace) -> int:
    try:
        matrix = Matrix.load(args.dbc)
        trace = find_trace(args.folder, args.trace)
        report = make_report(trace, args.out or args.folder, matrix)
    except (MatrixError, ReportError, TraceReadError) as exc:
        print(f"canloop report: {exc}", file=sys.stderr)
        return 2
    print(f"{trace}: {report.kind} run")
    for path in (*report.figures, report.markdown):
        print(f"  wrote {path}")
    return 0
