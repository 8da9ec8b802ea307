"""Urban-route figures from a trace: a time–space diagram with each signal's red intervals
at its stop line, and speed and wheel force over position (the paper's urban figures).

``time_space_figure`` and ``profile_figure`` are ``canloop report``'s two files;
``urban_report`` is ``canloop run urban``'s report.png, all three panels in one figure.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bench.analysis.plotting import pyplot
from bench.analysis.signals import Series
from bench.analysis.spat import SignalTimeline
from bench.env.urban import DATA_DIR, WARMUP
from bench.env.urban.config import parse_signals, signal_timelines
from bench.env.urban.corridor import load_corridor
from bench.env.urban.signals import EGO_GROUP, SignalState, StopLine, intervals

if TYPE_CHECKING:
    from matplotlib.axes import Axes

BAND = 6.0  # points: line width of a signal-state bar


def plan_signal_timelines(
    stop_lines: Sequence[StopLine], signals: str, start: float, end: float
) -> list[SignalTimeline]:
    """The ego's signal states at every stop line over RUN [start, end] (bus time), from the
    run's signal source (``--signals``) rather than the SPaT the trace holds: the whole
    picture, also for signals while they were not the next one. Run time 0 (the bench's
    RUN) is SUMO time ``WARMUP``."""
    corridor = load_corridor(DATA_DIR)
    timelines = signal_timelines(
        corridor, parse_signals(signals, DATA_DIR), WARMUP + (end - start) + 1.0
    )
    shift = start - WARMUP  # SUMO time -> bus time
    t0, t1 = WARMUP, WARMUP + (end - start)

    def bus(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
        return [(a + shift, b + shift) for a, b in spans]

    out = []
    for line in stop_lines:
        ego = timelines[line.intersection][EGO_GROUP]
        out.append(
            SignalTimeline(
                intersection=line.intersection,
                stop_line=line.station,
                red=bus(intervals(ego, SignalState.RED, t0, t1)),
                yellow=bus(intervals(ego, SignalState.YELLOW, t0, t1)),
                green=bus(intervals(ego, SignalState.GREEN, t0, t1)),
            )
        )
    return out


def draw_time_space(
    ax: Axes, series: dict[str, Series], timelines: Sequence[SignalTimeline], start: float
) -> None:
    """Ego (and lead) station over time; red / yellow intervals drawn at each stop line."""
    truth = series["ENV_GroundTruth"]
    ax.plot(truth.t - start, truth["EgoStation"], color="C0", label="ego")
    lead = truth["LeadPresent"] > 0
    if lead.any():
        lead_station = np.where(lead, truth["EgoStation"] + truth["TrueGap"], np.nan)
        ax.plot(truth.t - start, lead_station, color="C1", linewidth=0.8, label="front vehicle")
    draw_cloud_plan(ax, series, start)
    for line in timelines:
        for spans, color in ((line.red, "red"), (line.yellow, "gold")):
            for a, b in spans:
                ax.hlines(line.stop_line, a - start, b - start, colors=color, linewidth=BAND)
        bars = [a for a, _b in (*line.red, *line.yellow)]
        ax.annotate(
            f"signal {line.intersection}",
            ((min(bars) if bars else start) - start, line.stop_line),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=8,
        )
    ax.plot([], [], color="red", linewidth=BAND, label="red")
    ax.plot([], [], color="gold", linewidth=BAND, label="yellow")
    ax.set_xlabel("time since run start [s]")
    ax.set_ylabel("station [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")


def draw_cloud_plan(ax: Axes, series: dict[str, Series], start: float) -> None:
    """With a cloud plan: the plan's ghost car (the ego's station plus EPC_CloudPlan.Behind)
    and, shaded, the spans after the first plan in which there was none (the fallback to
    the on-board eco cruise)."""
    plan, truth = series.get("EPC_CloudPlan"), series["ENV_GroundTruth"]
    if plan is None or not len(plan) or not len(truth):
        return  # a trace from before the cloud plan, or without one
    valid = plan["Valid"] > 0
    if not valid.any():
        return
    ego = np.interp(plan.t, truth.t, truth["EgoStation"])
    ghost = np.where(valid, ego + plan["Behind"], np.nan)
    ax.plot(plan.t - start, ghost, color="C2", linestyle="--", linewidth=0.9,
            label="cloud plan (ghost car)")  # fmt: skip
    t = plan.t - start
    after = np.arange(t.size) >= int(np.argmax(valid))
    lost = after & ~valid
    edges = np.flatnonzero(np.diff(np.concatenate(([0], lost.astype(np.int8), [0]))))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(t[a], t[b - 1], color="grey", alpha=0.2,
                   label="no cloud plan: on-board eco" if k == 0 else None)  # fmt: skip


def draw_profile(
    ax_speed: Axes,
    ax_force: Axes,
    series: dict[str, Series],
    timelines: Sequence[SignalTimeline],
) -> None:
    """Speed and wheel force over the ego's station, stop lines marked."""
    truth, state = series["ENV_GroundTruth"], series["PLANT_VehicleState"]
    cmd, plan = series["MAB_LongCmd"], series["EPC_RoutePlan"]

    def station(t: np.ndarray) -> np.ndarray:
        return np.asarray(
            np.interp(t, truth.t, truth["EgoStation"]) if len(truth) else t * np.nan, dtype=float
        )

    ax_speed.plot(station(state.t), state["VehicleSpeed"], label="ego speed")
    if len(plan):
        ax_speed.plot(station(plan.t), plan["DesiredSpeed"], ":", label="v_des")
    ax_speed.set_ylabel("speed [m/s]")
    ax_force.plot(station(state.t), state["WheelForce"], label="wheel force (plant)")
    if len(cmd):
        at = station(cmd.t)
        ax_force.plot(at, cmd["TractionForceReq"], linewidth=0.8, label="traction request")
        ax_force.plot(at, cmd["BrakeForceReq"], linewidth=0.8, label="brake request")
    ax_force.set_ylabel("force [N]")
    ax_force.set_xlabel("station [m]")
    for ax in (ax_speed, ax_force):
        for line in timelines:
            ax.axvline(line.stop_line, color="red", linestyle="--", linewidth=0.8)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
    for line in timelines:
        ax_speed.annotate(
            f"signal {line.intersection}",
            (line.stop_line, 0.0),
            xytext=(3, 3),
            textcoords="offset points",
            fontsize=8,
        )


def time_space_figure(
    series: dict[str, Series],
    timelines: Sequence[SignalTimeline],
    start: float,
    path: Path,
    title: str,
) -> None:
    """Ego (and lead) station over time; red / yellow intervals drawn at each stop line."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 6))
    draw_time_space(ax, series, timelines, start)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def profile_figure(
    series: dict[str, Series],
    timelines: Sequence[SignalTimeline],
    path: Path,
    title: str,
) -> None:
    """Speed and wheel force over the ego's station, stop lines marked."""
    plt = pyplot()
    fig, (ax_speed, ax_force) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    draw_profile(ax_speed, ax_force, series, timelines)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def urban_report(
    series: dict[str, Series],
    timelines: Sequence[SignalTimeline],
    start: float,
    path: Path,
    title: str,
) -> None:
    """report.png of an urban run: the time–space diagram above speed and wheel force over
    position (the paper's Fig. 8/9 layout)."""
    plt = pyplot()
    fig = plt.figure(figsize=(10, 13))
    grid = fig.add_gridspec(3, 1, height_ratios=(2.2, 1, 1))
    ax_ts = fig.add_subplot(grid[0])
    ax_speed = fig.add_subplot(grid[1])
    ax_force = fig.add_subplot(grid[2], sharex=ax_speed)
    draw_time_space(ax_ts, series, timelines, start)
    draw_profile(ax_speed, ax_force, series, timelines)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
