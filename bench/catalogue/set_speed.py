"""How the ego answers a change of the driver's set speed (ISO 15622's speed control, no
lead): the time it takes to reach the new set speed, and how far it goes past it.

Pure numpy over the trace's ENV_DriverInput (the driver's set speed, sampled at its cycle)
and PLANT_VehicleState (the ego's speed). A *change* is a sample whose SetSpeed differs
from the previous one while the ACC is on; its response lasts until the next change or the
end of the window. Figures are this project's: the standards' text is not public, and
neither the reach tolerance nor the overshoot bound of the catalogue case is quoted from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

REACH_TOLERANCE = 0.5  # m/s: "at the set speed" (ISO 15622 gives no public figure)
CHANGE = 0.005  # m/s: half of SetSpeed's 0.01 resolution


@dataclass(frozen=True)
class SetSpeedStep:
    time: float  # s, when the driver changed the set speed
    before: float  # m/s, the set speed before
    target: float  # m/s, the new set speed
    reach_time: float  # s from the change until |v - target| <= tolerance (inf: never)
    overshoot: float  # m/s past the target in the change's direction (0: none)


def set_speed_steps(
    t_set: npt.ArrayLike,
    set_speed: npt.ArrayLike,
    enabled: npt.ArrayLike,
    t: npt.ArrayLike,
    v: npt.ArrayLike,
    *,
    tolerance: float = REACH_TOLERANCE,
) -> list[SetSpeedStep]:
    """Every change of the set speed in ``(t_set, set_speed, enabled)`` with the ego's
    response in ``(t, v)``."""
    times, targets = np.asarray(t_set, float), np.asarray(set_speed, float)
    on = np.asarray(enabled, float) > 0.5
    speed_t, speed = np.asarray(t, float), np.asarray(v, float)
    changes = [
        i for i in range(1, times.size) if on[i] and abs(targets[i] - targets[i - 1]) > CHANGE
    ]
    steps = []
    for n, i in enumerate(changes):
        until = times[changes[n + 1]] if n + 1 < len(changes) else math.inf
        window = (speed_t >= times[i]) & (speed_t < until)
        before, target = float(targets[i - 1]), float(targets[i])
        response = (speed_t[window], speed[window])
        steps.append(_response(float(times[i]), (before, target), response, tolerance))
    return steps


def _response(
    time: float,
    change: tuple[float, float],
    response: tuple[np.ndarray, np.ndarray],
    tolerance: float,
) -> SetSpeedStep:
    (before, target), (t, v) = change, response
    there = np.flatnonzero(np.abs(v - target) <= tolerance)
    reach = float(t[there[0]] - time) if there.size else math.inf
    direction = 1.0 if target >= before else -1.0
    past = direction * (v - target)
    overshoot = float(max(0.0, past.max(initial=0.0)))
    return SetSpeedStep(time, before, target, reach, overshoot)


def worst_reach_time(steps: list[SetSpeedStep]) -> float:
    """The longest time to reach a new set speed (nan: the set speed never changed)."""
    return max((s.reach_time for s in steps), default=math.nan)


def worst_overshoot(steps: list[SetSpeedStep]) -> float:
    """The largest overshoot of a new set speed (nan: the set speed never changed)."""
    return max((s.overshoot for s in steps), default=math.nan)
