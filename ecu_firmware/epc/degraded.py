"""The EPC when its own inputs fail: say "unknown", never "nothing there".

Fusion (:mod:`.fusion`) and the SPaT rule (:mod:`.spat`) read an empty radar list as "no
lead" and missing SPaT as "no signal". Both are right only while the sensors work: a lost
radar or a lost SPaT must not turn into an open road for the MAB. So, after fusion
(the reactions are tabled in ``docs/safe_states.md``):

- **inputs checked first**: an ego speed outside [-0.5, 70] m/s counts as missing; a V2V
  forecast with a point above 70 m/s is ignored (V2V only improves economy); a radar
  object with a range rate beyond ``MAX_RANGE_RATE`` makes the radar unusable.
- **lead unknown**: without a usable ego speed (range rate means nothing without it) or
  without every radar instance fresh and plausible, EPC_Lead says *unknown*: ``Valid 1``
  with ``Source none`` (a combination fusion never sends), Distance 0, Speed 0 — the MAB
  takes it as a missing lead and falls back to the bounded deceleration; a receiver that
  knows nothing of the convention sees an obstacle at 0 m and brakes.
- **signal lost**: with a signal ahead known from SPaT, a SPaT that goes stale makes
  EPC_TrafficLight the worst case: ``Valid 1``, the remembered stop line dead-reckoned with
  the ego speed, red from now, end unknown. The MAB stops before the line if it still can
  (and ignores it if it cannot, as for any red) and waits there until SPaT returns; the
  worst case ends when the dead-reckoned line has been passed. A fresh SPaT that says "no
  signal" or puts the stop line further away while the remembered line is more than
  ``PASSED_MARGIN`` ahead (a stop line does not vanish before the car has passed it) is
  treated the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ecu_firmware.epc.fusion import LeadEstimate, LeadSource, RadarObject
from ecu_firmware.epc.spat import RED_UNKNOWN_END, TrafficLight

MAX_REVERSE_SPEED = 0.5  # m/s
MAX_SPEED = 70.0  # m/s: ego, V2V
MAX_RANGE_RATE = 100.0  # m/s: beyond it a radar object is not a car on this road
PASSED_MARGIN = 5.0  # m: a remembered line closer than this may be passed or switched
LINE_TOLERANCE = 5.0  # m a stop line may move away between SPaT samples (dead reckoning)

#: EPC_Lead when the EPC cannot tell (see the module docstring).
LEAD_UNKNOWN = LeadEstimate(True, 0.0, 0.0, LeadSource.NONE)


def plausible_speed(speed: float | None) -> float | None:
    """The ego speed, or None when it is missing or cannot be a car's."""
    if speed is None or not -MAX_REVERSE_SPEED <= speed <= MAX_SPEED:
        return None
    return speed


def plausible_v2v(points: np.ndarray | None) -> np.ndarray | None:
    if points is None or not bool(np.all(points <= MAX_SPEED)):
        return None
    return points


def radar_plausible(objects: list[RadarObject]) -> bool:
    """No valid radar object moves faster relative to the ego than a car can."""
    return all(abs(o.range_rate) <= MAX_RANGE_RATE for o in objects if o.valid)


def radar_usable(objects: list[RadarObject], expected: int) -> bool:
    """Every radar instance fresh (the caller keeps fresh ones only) and plausible."""
    return len(objects) == expected and radar_plausible(objects)


def lead_or_unknown(lead: LeadEstimate, *, ego_ok: bool, radar_ok: bool) -> LeadEstimate:
    return lead if ego_ok and radar_ok else LEAD_UNKNOWN


@dataclass(frozen=True)
class SignalMemory:
    """The stop line ahead as last known from a fresh SPaT, dead-reckoned since."""

    distance: float  # m, now
    intersection_id: int
    time: float
    speed: float  # m/s, the last plausible ego speed (for dead reckoning without one)


def _moved_away(memory: SignalMemory, light: TrafficLight) -> bool:
    if not light.valid:
        return True  # "no signal" while a line is still ahead
    return light.distance > memory.distance + LINE_TOLERANCE


def hold_lost_signal(
    memory: SignalMemory | None,
    light: TrafficLight,
    *,
    spat_fresh: bool,
    speed: float | None,
    now: float,
) -> tuple[SignalMemory | None, TrafficLight]:
    """The light to send and the memory after this step (see the module docstring)."""
    if memory is not None:
        v = speed if speed is not None else memory.speed
        memory = replace(
            memory,
            distance=memory.distance - max(v, 0.0) * max(0.0, now - memory.time),
            time=now,
            speed=v,
        )
        if memory.distance <= PASSED_MARGIN and not light.valid and spat_fresh:
            memory = None  # passed (or about to): the road says what comes next
    # Stale: held until SPaT returns or the car has passed the remembered line (a car that
    # stopped for it waits). Fresh but contradicting the memory: believed only near the line.
    lost = memory is not None and (
        (not spat_fresh and memory.distance > 0.0)
        or (spat_fresh and memory.distance > PASSED_MARGIN and _moved_away(memory, light))
    )
    if lost and memory is not None:
        worst = TrafficLight(True, memory.distance, 0.0, RED_UNKNOWN_END, memory.intersection_id)
        return memory, worst
    if light.valid and spat_fresh:
        memory = SignalMemory(
            light.distance, light.intersection_id, now, speed if speed is not None else 0.0
        )
    elif memory is not None and memory.distance <= 0.0:
        memory = None
    return memory, light
