"""A catalogue run's report.png: what the case is judged on, over the RUN window.

Four panels: speeds (ego, the actor in its path from ground truth, the driver's set speed
and the route plan's v_des); gap and time gap to that actor; the ego's acceleration with
its 2 s mean and ISO 15622 / 22179's deceleration limit at the ego's speed
(bench.catalogue.limits); the traction and brake requests (traction-to-coast chatter shows
here).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.analysis.plotting import pyplot
from bench.analysis.signals import Series
from bench.catalogue import limits

MESSAGES = (
    "ENV_GroundTruth",
    "PLANT_VehicleState",
    "MAB_LongCmd",
    "EPC_RoutePlan",
    "ENV_DriverInput",
)


def catalogue_report(series: dict[str, Series], start: float, path: Path, title: str) -> None:
    truth, state, cmd = (
        series["ENV_GroundTruth"],
        series["PLANT_VehicleState"],
        series["MAB_LongCmd"],
    )
    plan, driver = series["EPC_RoutePlan"], series["ENV_DriverInput"]
    plt = pyplot()
    fig, (ax_v, ax_gap, ax_a, ax_f) = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    t, v, a = state.t - start, state["VehicleSpeed"], state["LongAccel"]
    present = truth["LeadPresent"] > 0
    lead_speed = np.where(present, truth["LeadSpeed"], np.nan)
    ax_v.plot(t, v, label="ego")
    ax_v.plot(truth.t - start, lead_speed, label="actor in path (ground truth)")
    if len(driver) and (driver["AccEnabled"] > 0).any():
        set_speed = np.where(driver["AccEnabled"] > 0, driver["SetSpeed"], np.nan)
        ax_v.step(driver.t - start, set_speed, "--", where="post", label="driver's set speed")
    ax_v.plot(plan.t - start, plan["DesiredSpeed"], ":", label="v_des (EPC_RoutePlan)")
    ax_v.set_ylabel("speed [m/s]")
    ax_v.legend(loc="best", fontsize=8)
    gap = np.where(present, truth["TrueGap"], np.nan)
    ax_gap.plot(truth.t - start, gap, label="gap (ground truth)")
    ax_gap.set_ylabel("gap [m]")
    if not present.any():
        ax_gap.text(0.5, 0.5, "no actor in the ego's path", transform=ax_gap.transAxes, ha="center")
    ax_tg = ax_gap.twinx()
    v_at_truth = np.interp(truth.t, state.t, v) if len(state) else np.zeros(len(truth))
    moving = v_at_truth > limits.TIME_GAP_MIN_SPEED_MPS
    time_gap = np.where(present & moving, gap / np.maximum(v_at_truth, 1e-3), np.nan)
    ax_tg.plot(truth.t - start, time_gap, color="tab:green", linewidth=0.8, label="time gap")
    ax_tg.axhline(0.8, color="tab:green", linestyle=":", linewidth=0.8, label="0.8 s (ISO)")
    ax_tg.set_ylabel("time gap [s]")
    ax_tg.set_ylim(0.0, 4.0)
    ax_gap.legend(loc="upper left", fontsize=8)
    ax_tg.legend(loc="upper right", fontsize=8)
    ax_a.plot(t, a, linewidth=0.8, label="ego acceleration")
    if len(t) > 1:
        mean = limits.window_mean(state.t, a, limits.DECEL_WINDOW_S)
        ax_a.plot(t, mean, label=f"{limits.DECEL_WINDOW_S:g} s mean")
        ax_a.plot(t, -limits.deceleration_limit(v), "r--", label="ISO deceleration limit")
    ax_a.set_ylabel("acceleration [m/s²]")
    ax_a.legend(loc="lower left", fontsize=8)
    ax_f.plot(cmd.t - start, cmd["TractionForceReq"], linewidth=0.8, label="traction request")
    ax_f.plot(cmd.t - start, cmd["BrakeForceReq"], linewidth=0.8, label="brake request")
    ax_f.set_ylabel("force [N]")
    ax_f.set_xlabel("time since run start [s]")
    ax_f.legend(loc="upper right", fontsize=8)
    for ax in (ax_v, ax_gap, ax_a, ax_f):
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
