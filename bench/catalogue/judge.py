"""How a catalogue run is judged: metrics from its trace, then the criteria every ACC case
shares and the case's own (by metric name, with success and acceptable bounds).

Shared criteria (ACC remit): no contact; the ISO 15622 / 22179 limits on automatic
deceleration (2 s mean) and negative jerk (1 s mean), as the worst ratio of measured to
limit (bench.catalogue.limits); a steady-state time gap of at least 0.8 s; at most
``limits.MAX_TRACTION_SWITCHES_PER_MIN`` traction-to-coast switches a minute in steady
following (a drivability bound of this project's); every message at its DBC rate. Cases
beyond an ACC's remit report their impact speed instead of failing on contact (Euro NCAP's
way: bands of impact speed).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bench.analysis.run_context import RunContext, Verdicts
from bench.analysis.signals import decode_messages
from bench.catalogue import following, limits
from bench.catalogue import set_speed as set_speed_response
from bench.catalogue.case import Bound, Case, Criterion
from bench.trace import rates
from bench.trace.checks import WARMUP

MESSAGES = (
    "ENV_GroundTruth",
    "PLANT_VehicleState",
    "MAB_LongCmd",
    "MAB_MpcStatus",
    "ENV_DriverInput",
)
MIN_TIME_GAP = 0.8  # s, ISO 15622's shortest steady-state time gap
RATE_TOLERANCE = 0.05
# Steady following: the lead ahead, speeds matched, no manoeuvre.
STEADY_SPEED_DIFFERENCE = 0.5  # m/s
STEADY_ACCEL = 0.3  # m/s²
TRACTION_CHATTER = "traction-to-coast switches in steady following"
# Shared criteria that do not apply (pass, "no steady following") when never measurable.
STEADY_ONLY = ("steady_time_gap", "traction_switches_per_min")


def case_metrics(context: RunContext) -> dict[str, Any]:
    start, end = context.window
    series = decode_messages(context.messages, context.matrix, MESSAGES)
    truth = series["ENV_GroundTruth"].window(start, end)
    state = series["PLANT_VehicleState"].window(start, end)
    command = series["MAB_LongCmd"].window(start, end)
    t, v, a = state.t, state["VehicleSpeed"], state["LongAccel"]
    present = truth["LeadPresent"] > 0
    gap = np.where(present, truth["TrueGap"], np.inf)
    v_at_truth = np.interp(truth.t, t, v) if len(t) else np.zeros(len(truth))
    closing = v_at_truth - truth["LeadSpeed"]
    decel, jerk = limits.deceleration_check(t, v, a), limits.jerk_check(t, v, a)
    collided = truth["Collision"] > 0
    first_contact = int(np.argmax(collided)) if collided.any() else None
    # Steady following: neither car manoeuvres (a lead that has begun to brake is not
    # steady following, though the ego has not answered yet).
    steady = (
        present
        & (v_at_truth > 1.0)
        & (np.abs(closing) < STEADY_SPEED_DIFFERENCE)
        & (np.abs(np.interp(truth.t, t, a)) < STEADY_ACCEL)
        & ~following.manoeuvring(truth.t, truth["LeadSpeed"], STEADY_ACCEL)
    )
    time_gap = truth["TrueGap"][steady] / v_at_truth[steady]
    table = rates.rate_table(context.messages, context.matrix, start + WARMUP, end)
    steady_since = float(truth.t[steady][0]) if steady.any() else end
    steady_at_command = (
        np.interp(command.t, truth.t, steady.astype(float)) > 0.5
        if len(truth)
        else np.zeros(len(command), dtype=bool)
    )
    driver = series["ENV_DriverInput"].window(start, end)
    steps = set_speed_response.set_speed_steps(
        driver.t, driver["SetSpeed"], driver["AccEnabled"], t, v
    )
    return {
        "run_seconds": end - start,
        "collision": bool(collided.any()),
        "impact_speed": float(closing[first_contact]) if first_contact is not None else 0.0,
        "min_gap": float(gap.min(initial=np.inf)),
        "final_gap": float(gap[-1]) if len(gap) else math.inf,
        "min_speed": float(v.min(initial=np.inf)),
        "final_speed": float(v[-1]) if len(v) else math.nan,
        "max_speed": float(v.max(initial=0.0)),
        # At the end, against the lead then ahead (nan: no lead at the end).
        "final_speed_error": float(abs(closing[-1])) if len(truth) and present[-1] else math.nan,
        # The ego's speed swing over the lead's, from the lead's first manoeuvre on (string
        # stability, bench.catalogue.following).
        "speed_swing_ratio": following.speed_swing_ratio(
            truth.t[present], v_at_truth[present], truth["LeadSpeed"][present]
        ),
        "max_decel": float(-a.min(initial=0.0)),
        "decel_limit_ratio": decel.worst_ratio,
        "jerk_limit_ratio": jerk.worst_ratio,
        "steady_time_gap": float(time_gap.min()) if time_gap.size else math.nan,
        "steady_seconds": float(np.sum(np.diff(truth.t)[steady[1:]])) if len(truth) > 1 else 0.0,
        # Traction-to-coast switches a minute while following steadily (nan: never).
        "traction_switches_per_min": limits.traction_switches_per_minute(
            command.t, command["TractionForceReq"], since=steady_since, where=steady_at_command
        ),
        # Each change of the driver's set speed (nan: none): the slowest to reach, the worst
        # overshoot (bench.catalogue.set_speed).
        "set_speed_changes": len(steps),
        "set_speed_reach_time": set_speed_response.worst_reach_time(steps),
        "set_speed_overshoot": set_speed_response.worst_overshoot(steps),
        "fallback_frames": int(series["MAB_MpcStatus"].window(start, end)["FallbackActive"].sum()),
        "worst_rate_error": max((abs(r.mean_error) for r in table), default=0.0),
    }


def shared_criteria(case: Case) -> list[Criterion]:
    """What every case of the ACC remit must meet, before its own criteria."""
    found = [
        Criterion("message rates within 5 %", "worst_rate_error", Bound(high=RATE_TOLERANCE)),
    ]
    if case.remit == "acc":
        found = [
            Criterion("no contact", "collision", Bound(high=0.0)),
            Criterion("ISO deceleration limit (2 s mean)", "decel_limit_ratio", Bound(high=1.0)),
            Criterion("ISO negative jerk limit (1 s mean)", "jerk_limit_ratio", Bound(high=1.0)),
            Criterion(
                "steady-state time gap", "steady_time_gap", Bound(low=MIN_TIME_GAP), units="s"
            ),
            Criterion(
                TRACTION_CHATTER,
                "traction_switches_per_min",
                Bound(high=limits.MAX_TRACTION_SWITCHES_PER_MIN),
                units="1/min",
            ),
            *found,
        ]
    return found


def judge(case: Case, metrics: dict[str, Any]) -> Verdicts:
    """criterion name -> (passed, measured, limit as text). A criterion whose metric could
    not be measured (nan: e.g. no steady following in a stop case) passes as not applicable
    only when it is a shared steady-following one (time gap, traction chatter); a case's own
    criteria must be measurable."""
    verdicts: Verdicts = {}
    for criterion in (*shared_criteria(case), *case.criteria):
        if criterion.metric not in metrics:
            raise KeyError(
                f"{case.name}: criterion {criterion.name!r} has no metric {criterion.metric!r} "
                f"(metrics: {', '.join(sorted(metrics))})"
            )
        measured = float(metrics[criterion.metric])
        limit = criterion.success.text() + (f" {criterion.units}" if criterion.units else "")
        if math.isnan(measured) and criterion.metric in STEADY_ONLY:
            verdicts[f"{criterion.name} (no steady following)"] = (True, measured, limit)
            continue
        passed = criterion.success.holds(measured)
        if not passed and criterion.acceptable is not None and criterion.acceptable.holds(measured):
            passed, limit = True, f"{limit} (acceptable: {criterion.acceptable.text()})"
        verdicts[criterion.name] = (passed or criterion.optional, measured, limit)
    return verdicts
