"""Closed-loop metrics of an urban corridor run, from the trace alone (vectorised).

Every figure is computed over RUN up to the moment the ego's front crosses the route end
(``travel_end``, interpolated on PLANT_Pose at 100 Hz), so the eco-ACC and the baseline are
compared over exactly the same distance whatever the bench's stop latency was.

Definitions (the choices, and why):

- **travel time**: RUN start (the plant starts moving) to the route end.
- **energy per km**: net battery energy (PLANT_Energy.BatteryEnergy, regeneration counted
  back) over the distance driven; also in Wh/km. Traction and friction-brake energies are
  the plant's counters over the same span.
- **behind moving traffic**: ``LeadPresent`` and ``LeadSpeed > MOVING_LEAD_SPEED`` (1 m/s).
  d_min(v) = d0 + t_h v is a following distance; in a standing or creeping queue (a red
  light, a lead pulling away from a stop line at walking pace) SUMO's drivers stop 2.5 m
  apart, the ego's standstill rule is its own d0 and the radar's lead changes as the queue
  compacts, so the criterion is about car following, as the issue says. 1 m/s is well above
  the radar's speed noise and below any following speed.
- **emergency (cut-in)**: a vehicle changing into the ego lane closer than d_min(v). The
  ground truth has no vehicle id, so a cut-in is a gap that shrinks by more than
  ``CUT_IN_JUMP`` (3 m) in one 0.1 s frame (a 30 m/s closing speed: no followed lead does
  that; a lead appearing counts from "no lead", 655.35 m) to below d_min. It lasts until the
  gap is back above d_min, plus ``EMERGENCY_HOLD``. The ego is answerable for the gaps it
  closes, not for those others open in front of it: emergencies are left out of the gap
  criterion, and their friction braking (the safety constraint acting, not a lack of
  foresight) is reported apart from the routine share the brake criterion judges. A gap
  below d_min that the ego closed itself is never an emergency.
- **stop**: the speed falling below ``STOP_SPEED`` after having been above ``MOVE_SPEED``
  (hysteresis: creeping in a queue is not a new stop each time). The start is not a stop.
- **cloud plan**: ``cloud_plan_share`` is the share of RUN (to the route end) in which
  EPC_CloudPlan said Valid; ``cloud_fallback_s`` the seconds after the first valid plan in
  which it did not (stale, rejected or waiting: the MAB on its own eco cruise), with the
  intervals in ``cloud_fallbacks``. Both 0 without a cloud plan.
- **rates**: bench.trace.rates over RUN after ``bench.analysis.metrics.WARMUP``; the worst
  relative error of a mean period against its DBC cycle.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from bench.analysis.metrics import WARMUP, d_min, solve_time_figures
from bench.analysis.signals import Series
from bench.trace import Trace, rates
from ecu_firmware.eco_acc.model import MpcParams

Floats = npt.NDArray[np.float64]
Bools = npt.NDArray[np.bool_]

MOVING_LEAD_SPEED = 1.0  # m/s: a lead faster than this is moving traffic
STOP_SPEED = 0.5  # m/s: below this the ego has stopped
MOVE_SPEED = 2.0  # m/s: above this it is moving again
EMERGENCY_HOLD = 2.0  # s after the gap is back above d_min still counted as the emergency
CUT_IN_JUMP = 3.0  # m: a gap shrinking by more than this in one frame belongs to a new lead
NO_LEAD_GAP = 655.35  # m, ENV_GroundTruth.TrueGap with no vehicle ahead

URBAN_MESSAGES = (
    "ENV_GroundTruth",
    "PLANT_VehicleState",
    "PLANT_Pose",
    "PLANT_Energy",
    "MAB_LongCmd",
    "MAB_MpcStatus",
    "EPC_RoutePlan",
    "EPC_TrafficLight",
    "EPC_Lead",
    "EPC_CloudPlan",
)


def urban_series(trace: Trace) -> dict[str, Series]:
    """The urban messages' signals as :class:`Series` (empty ones for a missing message)."""
    out = {}
    for name in URBAN_MESSAGES:
        message = trace.decoded.messages.get(name)
        if message is None:
            signals = [s.name for s in trace.matrix.get(name).message.signals]
            out[name] = Series(np.array([]), {s: np.array([]) for s in signals})
        else:
            values = {k: np.asarray(v, dtype=np.float64) for k, v in message.signals.items()}
            out[name] = Series(message.t, values)
    return out


def crossing_time(t: Floats, station: Floats, target: float) -> float:
    """When ``station`` first reaches ``target`` (linear between samples); NaN if never."""
    reached = np.flatnonzero(station >= target)
    if not len(reached):
        return float("nan")
    k = int(reached[0])
    if k == 0:
        return float(t[0])
    s0, s1 = station[k - 1], station[k]
    return float(t[k - 1] + (t[k] - t[k - 1]) * (target - s0) / (s1 - s0))


def count_stops(
    speed: Floats, stop_speed: float = STOP_SPEED, move_speed: float = MOVE_SPEED
) -> int:
    """Moving → stopped transitions with hysteresis (see the module docstring)."""
    if not len(speed):
        return 0
    # 1 stopped, 0 moving, -1 in between (keeps the previous state); the start is stopped
    # if slower than move_speed.
    mark = np.where(speed < stop_speed, 1, np.where(speed > move_speed, 0, -1))
    if mark[0] == -1:
        mark[0] = 1
    known = np.where(mark >= 0, np.arange(len(mark)), 0)
    state = mark[np.maximum.accumulate(known)]
    return int(np.count_nonzero((state[1:] == 1) & (state[:-1] == 0)))


def cut_ins(
    t: Floats, gap: Floats, lead: Bools, margin: Floats, hold: float = EMERGENCY_HOLD
) -> list[tuple[float, float]]:
    """Spans from each cut-in below d_min until the gap is back above it, plus ``hold``
    (bus time; see the module docstring). ``margin`` = gap - d_min(v) per sample."""
    seen = np.where(lead, gap, NO_LEAD_GAP)
    jumps = np.flatnonzero(np.diff(seen) < -CUT_IN_JUMP) + 1
    recovered = ~lead | (margin >= 0.0)
    out: list[tuple[float, float]] = []
    for k in jumps[margin[jumps] < 0.0]:
        after = np.flatnonzero(recovered[k:])
        end = float(t[k + after[0]]) if len(after) else float(t[-1])
        if out and t[k] <= out[-1][1]:
            # a second cut-in inside the first one's recovery: one emergency, lasting
            # until the gap has recovered from the second as well
            out[-1] = (out[-1][0], max(out[-1][1], end + hold))
            continue
        out.append((float(t[k]), end + hold))
    return out


def inside(t: Floats, intervals: list[tuple[float, float]]) -> Bools:
    """Which of ``t`` lie in any of the closed ``intervals``."""
    found = np.zeros(len(t), dtype=np.bool_)
    for a, b in intervals:
        found |= (t >= a) & (t <= b)
    return found


def energy_at(energy: Series, signal: str, t: float) -> float:
    """A PLANT_Energy counter at ``t`` since the first frame (linear between frames)."""
    if not len(energy):
        return float("nan")
    values = energy[signal]
    return float(np.interp(t, energy.t, values) - values[0])


def urban_metrics(
    trace: Trace, *, route_length: float, params: MpcParams | None = None
) -> dict[str, Any]:
    """The metrics of the RUN window ``trace`` of an urban run (see the module docstring)."""
    params = params or MpcParams()
    s = urban_series(trace)
    truth, state, pose = s["ENV_GroundTruth"], s["PLANT_VehicleState"], s["PLANT_Pose"]
    energy, status = s["PLANT_Energy"], s["MAB_MpcStatus"]
    start = trace.start
    final_station = float(truth["EgoStation"].max(initial=0.0))
    end = crossing_time(pose.t, pose["Station"], route_length)
    completed = bool(np.isfinite(end))
    if not completed:
        end = float(pose.t[-1]) if len(pose) else trace.end
    start_station = float(pose["Station"][0]) if len(pose) else float("nan")
    distance_km = ((route_length if completed else final_station) - start_station) / 1e3

    # Everything below: RUN start to the route end.
    on_route = truth.t <= end
    v_ego = np.interp(truth.t, state.t, state["VehicleSpeed"]) if len(state) else truth.t * 0
    margin = truth["TrueGap"] - d_min(v_ego, params)
    lead = truth["LeadPresent"] > 0
    emergencies = cut_ins(truth.t, truth["TrueGap"], lead, margin)
    moving = on_route & lead & (truth["LeadSpeed"] > MOVING_LEAD_SPEED)
    judged = moving & ~inside(truth.t, emergencies)
    worst = int(np.argmin(np.where(judged, margin, np.inf))) if judged.any() else -1

    traction = energy_at(energy, "TractionEnergy", end)
    brake = energy_at(energy, "BrakeEnergy", end)
    battery = energy_at(energy, "BatteryEnergy", end)
    brake_steps = np.diff(energy["BrakeEnergy"], prepend=energy["BrakeEnergy"][:1])
    counted = energy.t <= end
    emergency_brake = float(brake_steps[counted & inside(energy.t, emergencies)].sum())
    routine_brake = brake - emergency_brake

    driving = state.t <= end
    speed = state["VehicleSpeed"][driving]
    table = [
        r
        for r in rates.rate_rows(trace.decoded, trace.matrix, start + WARMUP, trace.end)
        if r.cycle_ms
    ]
    worst_rate = max(table, key=lambda r: abs(r.mean_error)) if table else None
    solved = status["SolverStatus"] == 0

    def at_truth(k: int, signal: str) -> float:
        return float(truth[signal][k]) if k >= 0 else float("nan")

    return {
        "route_length_m": route_length,
        "route_completed": completed,
        "final_station": final_station,
        "travel_time_s": end - start if completed else float("nan"),
        "distance_km": distance_km,
        "red_light_violation": bool(truth["RedLightViolation"].max(initial=0) > 0),
        "collision": bool(truth["Collision"].max(initial=0) > 0),
        "moving_gap_margin": float(margin[worst]) if worst >= 0 else float("inf"),
        "moving_gap_margin_time_s": float(truth.t[worst] - start) if worst >= 0 else float("nan"),
        "moving_gap_margin_station": at_truth(worst, "EgoStation"),
        "moving_gap_margin_lead_speed": at_truth(worst, "LeadSpeed"),
        "min_gap_any": float(truth["TrueGap"][on_route & lead].min(initial=np.inf)),
        "min_gap_margin_any": float(margin[on_route & lead].min(initial=np.inf)),
        "traction_energy_kj": traction,
        "brake_energy_kj": brake,
        "battery_energy_kj": battery,
        "brake_energy_share": brake / traction if traction > 0 else float("inf"),
        "emergencies": [
            {
                "kind": "cut-in",
                "start_s": a - start,
                "end_s": b - start,
                "station": float(np.interp(a, truth.t, truth["EgoStation"])),
                "gap_m": float(np.interp(a, truth.t, truth["TrueGap"])),
                "brake_energy_kj": float(brake_steps[counted & inside(energy.t, [(a, b)])].sum()),
            }
            for a, b in emergencies
        ],
        "cut_ins": len(emergencies),
        "emergency_brake_energy_kj": emergency_brake,
        "routine_brake_energy_share": routine_brake / traction if traction > 0 else float("inf"),
        "energy_kj_per_km": battery / distance_km if distance_km > 0 else float("nan"),
        "energy_wh_per_km": battery / 3.6 / distance_km if distance_km > 0 else float("nan"),
        "mean_speed": float(distance_km * 1e3 / (end - start)) if end > start else float("nan"),
        "max_speed": float(speed.max(initial=0.0)),
        "stops": count_stops(speed),
        "fallback_frames": int(status["FallbackActive"][status.t <= end].sum()),
        "infeasible_frames": int(np.count_nonzero(status["SolverStatus"][status.t <= end] == 2)),
        **solve_time_figures(status["SolveTime"][solved], missing_p99=float("nan")),
        "worst_rate_error": abs(worst_rate.mean_error) if worst_rate else float("inf"),
        "worst_rate_message": worst_rate.label if worst_rate else "",
        **cloud_plan_figures(s["EPC_CloudPlan"], start, end),
    }


def cloud_plan_figures(plan: Series, start: float, end: float) -> dict[str, Any]:
    """The cloud plan's share of RUN and its fallbacks (see the module docstring)."""
    on_route = plan.t <= end
    t, valid = plan.t[on_route], plan["Valid"][on_route] > 0
    if not valid.any():
        return {"cloud_plan_share": 0.0, "cloud_fallback_s": 0.0, "cloud_fallbacks": []}
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    first = int(np.argmax(valid))
    spans = []
    k = first
    while k < t.size:
        if valid[k]:
            k += 1
            continue
        j = k
        while j < t.size and not valid[j]:
            j += 1
        spans.append((float(t[k]) - start, float(t[j - 1]) + period - start))
        k = j
    return {
        "cloud_plan_share": float(valid.sum() * period / (end - start)) if end > start else 0.0,
        "cloud_fallback_s": float(sum(b - a for a, b in spans)),
        "cloud_fallbacks": [{"start_s": a, "end_s": b} for a, b in spans],
    }
