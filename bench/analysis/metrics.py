"""Closed-loop metrics of a car-following run, computed from the trace alone."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import can
import numpy as np

from bench.analysis import fallbacks
from bench.analysis.signals import Series, decode_messages
from bench.trace import rates
from canloop.com.matrix import Matrix
from canloop.stats import median, percentile
from ecu_firmware.eco_acc.model import MpcParams

WARMUP = 1.0  # s after RUN before rate statistics count

MESSAGES = (
    "ENV_GroundTruth",
    "PLANT_VehicleState",
    "MAB_LongCmd",
    "MAB_MpcStatus",
    "PLANT_Energy",
    "EPC_Lead",
    "EPC_RoutePlan",
)
assert set(fallbacks.VITAL_INPUTS) <= set(MESSAGES)


def d_min(speed: np.ndarray, params: MpcParams) -> np.ndarray:
    return np.asarray(params.d_min_standstill + params.time_headway * speed, dtype=float)


def following_metrics(
    frames: list[can.Message],
    matrix: Matrix,
    window: tuple[float, float],
    settle_window: float,
    mpc_period: float = 0.1,
) -> tuple[dict[str, Any], dict[str, Series]]:
    start, end = window
    decoded = decode_messages(frames, matrix, MESSAGES)
    series = {k: v.window(start, end) for k, v in decoded.items()}
    truth, state = series["ENV_GroundTruth"], series["PLANT_VehicleState"]
    status, energy = series["MAB_MpcStatus"], series["PLANT_Energy"]
    params = MpcParams()
    speed_at_truth = np.interp(truth.t, state.t, state["VehicleSpeed"])
    margin = truth["TrueGap"] - d_min(speed_at_truth, params)
    settle = truth.t >= end - settle_window
    settle_error = np.abs(speed_at_truth[settle] - truth["LeadSpeed"][settle])
    traction_kj = float(energy["TractionEnergy"][-1]) if len(energy) else 0.0
    brake_kj = float(energy["BrakeEnergy"][-1]) if len(energy) else 0.0
    solved = status["SolverStatus"] == 0
    table = rates.rate_table(frames, matrix, start + WARMUP, end)
    worst = max(table, key=lambda r: abs(r.mean_error))
    metrics: dict[str, Any] = {
        "run_seconds": end - start,
        "collision": bool(truth["Collision"].max(initial=0) > 0),
        "min_gap": float(truth["TrueGap"].min(initial=np.inf)),
        "min_gap_margin": float(margin.min(initial=np.inf)),
        "final_gap": float(truth["TrueGap"][-1]) if len(truth) else float("nan"),
        # The settled gap against d_min at the settled speed: the MPC's target spacing.
        "final_gap_margin": float(margin[-1]) if len(margin) else float("nan"),
        "max_speed": float(state["VehicleSpeed"].max(initial=0.0)),
        "final_speed": float(state["VehicleSpeed"][-1]) if len(state) else float("nan"),
        "settle_speed_error": float(settle_error.max()) if settle_error.size else np.inf,
        "traction_energy_kj": traction_kj,
        "brake_energy_kj": brake_kj,
        "battery_energy_kj": float(energy["BatteryEnergy"][-1]) if len(energy) else 0.0,
        "brake_energy_share": brake_kj / traction_kj if traction_kj > 0 else float("inf"),
        **solve_time_figures(status["SolveTime"][solved], missing_p99=float("inf")),
        "mpc_period_ms": mpc_period * 1e3,
        "fallback_frames": int(status["FallbackActive"].sum()),
        **fallback_figures(decoded, status, matrix),
        "mpc_status_frames": len(status),
        "worst_rate_error": abs(worst.mean_error),
        "worst_rate_message": worst.label,
    }
    return metrics, series


def fallback_figures(
    decoded: Mapping[str, Series], status: Series, matrix: Matrix
) -> dict[str, Any]:
    """Fallback episodes by cause (bench.analysis.fallbacks): frames no input gap explains,
    the largest vital-input gap around any episode, and each episode's cause."""
    inputs = {name: decoded[name] for name in fallbacks.VITAL_INPUTS}
    cycles = {name: float(matrix.get(name).cycle_time or 0.0) for name in inputs}
    found = fallbacks.episodes(status, inputs, cycles)
    return {
        "unexplained_fallback_frames": fallbacks.unexplained_frames(found),
        "largest_input_gap_ms": max((e.gap * 1e3 for e in found), default=0.0),
        "fallback_episodes": [
            {"start": e.start, "frames": e.frames, "cause": e.cause} for e in found
        ],
    }


def solve_time_from_stats(nodes: Mapping[str, Any]) -> dict[str, float]:
    """The MAB's MPC solve times from its stats file (virtual time: SolveTime stays off the
    bus so traces are reproducible; the MAB reports its measured CPU times when it stops).
    Missing figures are NaN, which fails any criterion on them."""
    app = ((nodes.get("MAB") or {}).get("stats") or {}).get("app") or {}
    return {
        "solve_time_median_ms": float(app.get("solve_time_median_ms", math.nan)),
        "solve_time_p99_ms": float(app.get("solve_time_p99_ms", math.nan)),
    }


def solve_time_figures(times_ms: np.ndarray, *, missing_p99: float) -> dict[str, float]:
    """Median and p99 of the MPC's solve times (ms); NaN / ``missing_p99`` without any."""
    if not times_ms.size:
        return {"solve_time_median_ms": float("nan"), "solve_time_p99_ms": missing_p99}
    return {
        "solve_time_median_ms": median(times_ms),
        "solve_time_p99_ms": percentile(times_ms, 99),
    }
