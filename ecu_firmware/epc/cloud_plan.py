"""The cloud's long-term plan on board: what the EPC asks for, checks, and sends on as
EPC_CloudPlan (pure; the network side is :mod:`ecu_firmware.epc.cloud_client`).

**Asking.** The EPC carries the map of its route (``--cloud-map``: stations, speed limit,
the signals' stop lines and their published green windows in run time, the seconds since
the bench's RUN). A request (:func:`plan_request`) is that map from the car's station on,
the greens shifted to the request's time, and the car's state: its station (PLANT_Pose, as
a GNSS fix matched to the map would give it), speed and run time. The planner's reply is
checked before it counts (:func:`accept_plan`): its HMAC-SHA256 signature under the key
the EPC shares with the planner (``--cloud-key``; a planner is an attack surface too), its
fields, and that it is a plan from the car's recent past.

**Tracking.** The plan is a "ghost car": its station and speed at every run time
(:func:`ghost`), moving at constant acceleration between the plan's stations and standing at
a stop line until the green it planned for. The speed the MAB is asked for
(:func:`plan_reference`) is the ghost's speed plus ``gain`` x the distance the car is behind
it, clipped to ``max_correction``: a car held up by traffic catches up gently; a car that is
ahead waits for the ghost. The MAB's MPC tracks that speed as its reference and still owns
every constraint (gap, stop line, speed limit).

**Replanning** (:func:`replan_reason`): no plan yet, the plan about to expire, or the car
more than ``max_deviation`` metres from the ghost (traffic held it up or let it run); and a
live SPaT of the next signal that disagrees with the map's greens by more than
``spat_tolerance`` (an actuated controller, a changed plan): the map takes the SPaT's green
(:func:`spat_corrected`) and the EPC asks again.

**Falling back**: EPC_CloudPlan says Valid 0 with its state (waiting, stale, rejected) when
there is no usable plan, and the MAB drives its own eco cruise; a plan past its validity is
not used.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np

SIGNATURE_HEADER = "X-Plan-Signature"  # hex HMAC-SHA256 of the reply body


class PlanState(IntEnum):
    """EPC_CloudPlan.State value table."""

    OFF = 0  # no cloud plan configured
    WAITING = 1  # asked, nothing usable received yet
    TRACKING = 2  # a valid plan is tracked
    STALE = 3  # the plan has expired and no new one came
    REJECTED = 4  # the last reply failed its signature or its checks
    DONE = 5  # the car is past the plan's end


class CloudMapError(ValueError):
    """A ``--cloud-map`` file that cannot be used; the message names the file and field."""


@dataclass(frozen=True)
class Signal:
    """A stop line on the map: its signal's greens (run time) and, if the map knows it, the
    seconds its queue needs to clear at a green's start (else CloudConfig's)."""

    id: int
    station: float
    greens: tuple[tuple[float, float], ...]
    queue_clearance: float | None = None


@dataclass(frozen=True)
class CloudMap:
    """The route and its signals as the EPC knows them (times are run times)."""

    route: Mapping[str, Any]  # the planner request's "route" object
    signals: tuple[Signal, ...]

    @classmethod
    def load(cls, path: Path) -> CloudMap:
        try:
            raw = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CloudMapError(f"--cloud-map {path}: {exc}") from None
        try:
            route = raw["route"]
            float(route["length"])
            signals = tuple(
                Signal(
                    int(s["id"]),
                    float(s["station"]),
                    tuple((float(a), float(b)) for a, b in s["greens"]),
                    float(s["queue_clearance"]) if "queue_clearance" in s else None,
                )
                for s in raw["signals"]
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CloudMapError(
                f"--cloud-map {path}: want {{route: {{length, speed_limit}}, signals: "
                f"[{{id, station, greens: [[start, end], ...], queue_clearance?}}]}} ({exc!r})"
            ) from None
        return cls(route, signals)

    @property
    def length(self) -> float:
        return float(self.route["length"])


@dataclass(frozen=True)
class CloudConfig:
    gain: float = 0.2  # 1/s: m/s of reference per metre behind the ghost
    max_correction: float = 2.0  # m/s the reference may differ from the ghost's speed
    max_deviation: float = 25.0  # m from the ghost that asks for a new plan
    renew_before: float = 5.0  # s before a plan's validity ends, a new one is asked for
    horizon: float = 600.0  # s of signal greens sent with a request
    time_weight: float | None = None  # J/s; None: the planner's default
    max_age: float = 2.0  # s: a reply whose plan starts longer ago than this is refused
    # s after a green's start that the plan may reach the line, where the map does not say:
    # the queue that waited through the red is still moving off before then (the planner
    # knows no traffic).
    # Urban seeds 1-5 (virtual time): 0 s 100.2 Wh/km, 6 s 91.8, 12 s 97.2 (on-board eco
    # 98.5): arriving at the green's start meets the queue's tail, later squeezes the
    # windows so that the plan must hurry between them.
    queue_clearance: float = 6.0
    spat_tolerance: float = 1.0  # s a SPaT green may differ from the map's before it replans


@dataclass(frozen=True)
class CloudPlan:
    plan_id: str
    valid_until: float  # run time
    stations: np.ndarray  # m
    times: np.ndarray  # run time at each station (departure, after any stand at a line)
    speeds: np.ndarray  # m/s

    @property
    def end(self) -> float:
        return float(self.stations[-1])


class PlanRejectedError(ValueError):
    """A reply that is not a plan the EPC may use (the message says why)."""


def spat_corrected(
    signal: Signal, greens: list[tuple[float | None, float | None]], config: CloudConfig
) -> Signal | None:
    """The map's signal with the live SPaT's greens where they disagree, or None when they
    agree. ``greens``: (start, end) in run time from the SPaT (start None: green already;
    end None: its end unknown)."""
    windows = list(signal.greens)
    changed = False
    for start, end in greens:
        lo = start if start is not None else (end if end is not None else None)
        if lo is None:
            continue
        hi = end if end is not None else lo + 1e-3
        overlapping = [w for w in windows if w[0] < hi and w[1] > lo] or [
            w for w in windows if w[0] <= lo <= w[1]
        ]
        if len(overlapping) == 1:
            a, b = overlapping[0]
            agrees = (start is None or abs(a - start) <= config.spat_tolerance) and (
                end is None or abs(b - end) <= config.spat_tolerance
            )
            if agrees:
                continue
            new = (a if start is None else start, b if end is None else end)
        else:  # the map has no green there, or several: the SPaT's window stands
            if start is None or end is None:
                continue  # too little known to draw a window
            new = (start, end)
        windows = sorted([w for w in windows if w not in overlapping] + [new])
        changed = True
    return replace(signal, greens=tuple(windows)) if changed else None


def sign(body: bytes, key: bytes) -> str:
    return hmac.new(key, body, hashlib.sha256).hexdigest()


def accept_plan(body: bytes, signature: str | None, key: bytes, now: float,
                config: CloudConfig) -> CloudPlan:  # fmt: skip
    """The plan in a reply ``body``, or :class:`PlanRejectedError`: a signature that does not
    verify, a body that is not a plan, or a plan from before ``now - max_age``."""
    if signature is None or not hmac.compare_digest(sign(body, key), signature):
        raise PlanRejectedError("signature does not verify")
    try:
        raw = json.loads(body)
        points = np.asarray(raw["points"], dtype=float)
        plan = CloudPlan(
            str(raw["plan_id"]),
            float(raw["valid_until"]),
            points[:, 0].copy(),
            points[:, 1].copy(),
            points[:, 2].copy(),
        )
        start = float(raw["valid_from"])
        int(plan.plan_id, 16)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise PlanRejectedError(f"not a plan: {exc!r}") from None
    if (
        plan.stations.size < 2
        or not np.all(np.isfinite(points))
        or np.any(np.diff(plan.stations) <= 0)
        or np.any(np.diff(plan.times) < 0)
        or np.any(plan.speeds < 0)
    ):
        raise PlanRejectedError("not a plan: stations must rise, times not fall, speeds >= 0")
    if start < now - config.max_age or start > now + config.max_age:
        raise PlanRejectedError(f"plan starts at {start:.1f} s, now is {now:.1f} s")
    return plan


def plan_request(
    cloud_map: CloudMap, *, station: float, speed: float, now: float, config: CloudConfig
) -> dict[str, Any]:
    """The planner request (``cloud/planner/request.py``'s format) for the car's state."""
    station = min(max(station, 0.0), cloud_map.length - 1.0)
    signals = []
    for signal in cloud_map.signals:
        if signal.station <= station:
            continue
        clear = config.queue_clearance if signal.queue_clearance is None else signal.queue_clearance
        windows = [
            [round(max(a + clear - now, 0.0), 3), round(b - now, 3)]
            for a, b in signal.greens
            if b > now and a + clear < b and a - now < config.horizon
        ]
        if windows:
            signals.append({"id": signal.id, "station": signal.station, "greens": windows})
    request: dict[str, Any] = {
        "route": dict(cloud_map.route),
        "signals": signals,
        "state": {
            "station": round(station, 2),
            "speed": round(max(speed, 0.0), 2),
            "time": round(now, 3),
        },
        "horizon": config.horizon,
    }
    if config.time_weight is not None:
        request["time_weight"] = config.time_weight
    return request


def ghost(plan: CloudPlan, now: float) -> tuple[float, float]:
    """(station, speed) of the plan at run time ``now``: constant acceleration from station
    to station, then standing at the next one until the plan leaves it."""
    times, stations, speeds = plan.times, plan.stations, plan.speeds
    if now <= times[0]:
        return float(stations[0]), float(speeds[0])
    k = int(np.searchsorted(times, now, side="right")) - 1
    if k >= stations.size - 1:
        return float(stations[-1]), float(speeds[-1])
    v0, v1 = float(speeds[k]), float(speeds[k + 1])
    ds = float(stations[k + 1] - stations[k])
    moving = 2.0 * ds / (v0 + v1) if v0 + v1 > 0 else math.inf
    tau = now - float(times[k])
    if tau >= moving:  # arrived, standing until the plan's departure
        return float(stations[k + 1]), v1
    accel = (v1 - v0) / moving
    return float(stations[k]) + v0 * tau + 0.5 * accel * tau * tau, v0 + accel * tau


def plan_reference(
    plan: CloudPlan, *, station: float, now: float, config: CloudConfig
) -> tuple[float, float]:
    """(the speed the MAB is asked for, metres behind the ghost; negative: ahead)."""
    ghost_station, ghost_speed = ghost(plan, now)
    behind = ghost_station - station
    correction = min(max(config.gain * behind, -config.max_correction), config.max_correction)
    return max(0.0, ghost_speed + correction), behind


def replan_reason(
    plan: CloudPlan | None, *, station: float, now: float, config: CloudConfig
) -> str | None:
    """Why a new plan is needed now, or None."""
    if plan is None:
        return "no plan"
    if station >= plan.end:
        return None
    if now >= plan.valid_until - config.renew_before:
        return "expiring"
    behind = ghost(plan, now)[0] - station
    if abs(behind) > config.max_deviation:
        return f"deviation {behind:+.0f} m"
    return None
