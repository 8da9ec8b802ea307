"""SPaT of the next signal → the stop-line constraint the MAB's MPC needs (EPC_TrafficLight).

Input: ``ENV_SPaT``, an SAE J2735 MovementEvent list for the next signal on the route —
event 0 is the current state, events 1 and 2 the states that follow; each gives its state
(3 green, 2 yellow, 1 red, 0 dark) and the min / max / likely *end* time of that state in
seconds from when it was sent, and repeats the intersection and the distance to the stop
line (3276.7 m = no signal). Output: the stop line's distance and **one** interval
``[RedStart, RedEnd]`` (s from now) during which the ego must stay behind it, or none.

Rules (all in :func:`traffic_light`):

- *Usable input*: all three events fresh (the caller checks the timeouts), from the same
  intersection, event 0 not dark, a real distance. Anything else → ``Valid 0``: no signal
  information, no constraint (a dark signal is an uncontrolled junction here; the MAB then
  drives as on an open road, see ``ecu_firmware/mab/traffic_light.py``).
- *Age*: every time is shortened by the age of its frame, the distance by the ego's travel
  since (the three frames of one burst may straddle an EPC step).
- *The stop window* is the first run of events that are yellow or red (merged: a car that
  stops for the yellow stays stopped through the red), or — if none is known — the unknown
  state after the last known event (it may be red). Its start is the *likely* end of the
  state before it (LikelyTime, or MinEndTime when LikelyTime lies outside [min, max]); its
  end is the *latest* end of its last red (MaxEndTime; 409.5 = unknown → ``RED_UNKNOWN_END``
  = the DBC maximum, beyond any horizon). A red that ends earlier than that is no risk: the
  next SPaT removes the window. A red that ends later than the likely time could catch the
  ego planning to arrive "just at green" too close to stop, hence the latest end.
- *Go or stop* (the MPC never plans to cross a stop line with a red window anywhere in its
  horizon, so passing in the green is decided here, like a driver does). The yellow rule
  is "yellow counts as red for a car that can still stop comfortably" (reaction time plus
  ``comfortable_decel``); it is applied *at the yellow onset*, predicted along the "go"
  profile (the current speed, accelerating at ``go_accel`` up to v_des when slower):
    * **go** if at the yellow onset the ego will be past the line or too close to stop
      comfortably, and it reaches the line ``go_margin`` before the red (with the yellow
      already on: before the red, no margin: the dilemma zone is crossed, not braked in);
    * **stop** otherwise: the window as above. A red *now* that the car cannot stop
      comfortably for is sent as well: the MPC brakes as hard as it can, or — if even full
      braking cannot stop it before the line — ignores the line (it would only park in the
      junction).
  Deciding early what the yellow rule will say is what lets the eco-ACC coast towards a
  red it will have to stop for, instead of discovering it at the yellow.
  "go" is sent as ``Valid 1`` with ``RedStart = RedEnd = NO_RED``: a signal is ahead, no
  red concerns the ego. A go that stops working (the ego slowed behind a lead) turns into
  stop.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from enum import IntEnum

NO_SIGNAL_DISTANCE = 3276.7  # m, ENV_SPaT.DistanceToStopLine "no signal"
SPAT_TIME_UNKNOWN = 409.5  # s, ENV_SPaT end times at the DBC maximum mean "unknown"
NO_RED = 655.35  # s, EPC_TrafficLight.RedStart/RedEnd maximum: "no red concerns the ego"
RED_UNKNOWN_END = NO_RED  # an unknown red end is beyond any horizon
NO_LIGHT_DISTANCE = 6553.5  # m, EPC_TrafficLight.Distance when Valid is 0


class SignalState(IntEnum):
    """ENV_SPaT.SignalState value table."""

    DARK = 0
    RED = 1
    YELLOW = 2
    GREEN = 3


@dataclass(frozen=True)
class MovementEvent:
    """One decoded ENV_SPaT instance; ``age`` = seconds since its frame was received."""

    state: SignalState
    intersection_id: int
    distance: float  # m to the stop line
    min_end: float  # s from when it was sent
    max_end: float
    likely_end: float
    age: float = 0.0


@dataclass(frozen=True)
class TrafficLight:
    """What EPC_TrafficLight carries."""

    valid: bool
    distance: float  # m
    red_start: float  # s from now
    red_end: float  # s from now
    intersection_id: int


NO_LIGHT = TrafficLight(False, NO_LIGHT_DISTANCE, 0.0, 0.0, 0)


@dataclass(frozen=True)
class SpatParams:
    go_margin: float = 1.0  # s: reach the line this long before the window to go
    go_accel: float = 1.0  # m/s², assumed when slower than v_des (arrival estimate)
    comfortable_decel: float = 3.0  # m/s² (ITE yellow-interval practice: ~3.0-3.4)
    reaction_time: float = 0.5  # s: perception, EPC, MAB and actuator latency


def _aged(t: float, age: float) -> float:
    return t if t >= SPAT_TIME_UNKNOWN else max(0.0, t - age)


def _likely_end(event: MovementEvent) -> float:
    lo, hi = sorted((event.min_end, event.max_end))
    t = event.likely_end if lo <= event.likely_end <= hi else lo
    return _aged(t, event.age)


def _latest_end(event: MovementEvent) -> float:
    t = max(event.min_end, event.max_end, event.likely_end)
    return RED_UNKNOWN_END if t >= SPAT_TIME_UNKNOWN else _aged(t, event.age)


STOP_STATES = (SignalState.YELLOW, SignalState.RED)


@dataclass(frozen=True)
class StopWindow:
    start: float  # s: the first yellow (or red) of the window
    red_start: float  # s: its red proper (yellow may still be crossed)
    end: float  # s


def stop_window(events: list[MovementEvent]) -> StopWindow:
    """The first yellow/red run of ``events``, or the unknown state after the last known
    one (see the module docstring). ``NO_RED`` everywhere: no red can come."""
    start = 0.0  # when the event being looked at begins
    for i, event in enumerate(events):
        if event.state == SignalState.DARK:
            break  # the known future ends here
        if event.state in STOP_STATES:
            run = list(itertools.takewhile(lambda e: e.state in STOP_STATES, events[i:]))
            red_start, t = math.inf, start
            for e in run:
                if e.state == SignalState.RED:
                    red_start = min(red_start, t)
                t = _likely_end(e)
            # Never before the window's start: inconsistent SPaT (a later state said to end
            # before an earlier one) must not give a window that ends before it begins.
            end = max(_latest_end(run[-1]), start)
            if run[-1].state == SignalState.YELLOW and i + len(run) == len(events):
                red_start, end = min(red_start, t), RED_UNKNOWN_END  # a red follows
            return StopWindow(start, min(max(red_start, start), end), end)
        start = _likely_end(event)
        if start >= SPAT_TIME_UNKNOWN:
            return StopWindow(NO_RED, NO_RED, NO_RED)  # a state without end: no red known
    return StopWindow(start, start, RED_UNKNOWN_END)  # what comes next may be red


@dataclass(frozen=True)
class GoProfile:
    """The ego keeping its speed, or accelerating at ``accel`` up to ``top`` when slower."""

    speed: float
    top: float
    accel: float

    @property
    def ramp_time(self) -> float:
        if self.accel <= 0.0 or self.top <= self.speed:
            return 0.0
        return (self.top - self.speed) / self.accel

    def at(self, t: float) -> tuple[float, float]:
        """(distance travelled, speed) after ``t`` seconds."""
        ramp = min(t, self.ramp_time)
        v = self.speed + self.accel * ramp if ramp > 0.0 else self.speed
        travelled = self.speed * ramp + 0.5 * self.accel * ramp * ramp + v * (t - ramp)
        return travelled, v

    def time_to(self, distance: float) -> float:
        """Seconds to travel ``distance`` (inf if it never gets there)."""
        if distance <= 0.0:
            return 0.0
        ramp = self.ramp_time
        ramp_distance = self.at(ramp)[0]
        if ramp > 0.0 and distance <= ramp_distance:
            v = self.speed
            return (-v + math.sqrt(v * v + 2.0 * self.accel * distance)) / self.accel
        v = self.at(ramp)[1]
        return ramp + (distance - ramp_distance) / v if v > 0.0 else math.inf


def comfortable_stopping_distance(speed: float, params: SpatParams) -> float:
    v = max(speed, 0.0)
    return v * params.reaction_time + v * v / (2.0 * params.comfortable_decel)


def decide_go(distance: float, window: StopWindow, profile: GoProfile, params: SpatParams) -> bool:
    """The go/stop rule of the module docstring: True = pass, no constraint."""
    if window.start >= NO_RED:
        return True
    travelled, v_onset = profile.at(window.start)
    too_close = distance - travelled < comfortable_stopping_distance(v_onset, params)
    margin = params.go_margin if window.start > 0.0 else 0.0
    return too_close and profile.time_to(distance) <= window.red_start - margin


def traffic_light(
    events: list[MovementEvent] | None,
    *,
    speed: float | None,
    desired_speed: float,
    params: SpatParams,
) -> TrafficLight:
    """Pure: the EPC_TrafficLight content from fresh SPaT events and the ego speed."""
    if not events or speed is None:
        return NO_LIGHT  # without our own speed, go/stop cannot be decided
    ahead = _next_signal(events, speed)
    if ahead is None:
        return NO_LIGHT
    first, v, distance = ahead
    window = stop_window(events)
    profile = GoProfile(v, max(v, desired_speed), params.go_accel)
    if decide_go(distance, window, profile, params):
        return TrafficLight(True, distance, NO_RED, NO_RED, first.intersection_id)
    return TrafficLight(True, distance, window.start, window.end, first.intersection_id)


def _next_signal(
    events: list[MovementEvent], speed: float
) -> tuple[MovementEvent, float, float] | None:
    """(current event, ego speed >= 0, distance to its stop line dead-reckoned over the
    frame's age), or None when the events name no usable signal: mixed intersections, a
    dark signal, or none within range."""
    first = events[0]
    if (
        any(e.intersection_id != first.intersection_id for e in events)
        or first.state == SignalState.DARK
        or first.distance >= NO_SIGNAL_DISTANCE
    ):
        return None
    v = max(speed, 0.0)
    return first, v, max(0.0, first.distance - v * first.age)


NO_GREEN_WAVE_LIMIT = 0.0  # EPC_RoutePlan.GreenWaveMin / Max: no bound


@dataclass(frozen=True)
class GreenWave:
    """EPC_RoutePlan.GreenWaveMin / GreenWaveMax, m/s (0: no bound)."""

    min_speed: float = NO_GREEN_WAVE_LIMIT
    max_speed: float = NO_GREEN_WAVE_LIMIT


NO_GREEN_WAVE = GreenWave()


def green_intervals(events: list[MovementEvent]) -> list[tuple[float, float, float]]:
    """(start, yellow onset, red onset) of each green in ``events``, s from now (likely
    times; inf where unknown)."""
    greens: list[list[float]] = []
    start = 0.0
    for event in events:
        if event.state == SignalState.DARK:
            break
        end = _likely_end(event)
        end = math.inf if end >= SPAT_TIME_UNKNOWN else end
        if event.state == SignalState.GREEN:
            greens.append([start, end, end])
        elif event.state == SignalState.YELLOW and greens and greens[-1][2] == start:
            greens[-1][2] = end  # the yellow after a green: crossing allowed until it ends
        elif event.state == SignalState.YELLOW and start == 0.0:
            greens.append([0.0, 0.0, end])  # yellow now: the tail of a green
        if not math.isfinite(end):
            break
        start = end
    else:
        if events and events[-1].state == SignalState.RED:
            greens.append([start, math.inf, math.inf])  # the state after a red is a green
        elif greens and greens[-1][2] == start and events[-1].state == SignalState.GREEN:
            greens[-1][2] = math.inf  # a yellow of unknown length follows
    return [(a, b, c) for a, b, c in greens]


def green_wave(
    events: list[MovementEvent] | None,
    *,
    speed: float | None,
    desired_speed: float,
    params: SpatParams,
) -> GreenWave:
    """Pure: the green-wave speed range for the next signal (see the module docstring)."""
    if not events or speed is None or desired_speed <= 0.0:
        return NO_GREEN_WAVE
    ahead = _next_signal(events, speed)
    if ahead is None:
        return NO_GREEN_WAVE
    _first, v, distance = ahead
    if distance <= 0.0:
        return NO_GREEN_WAVE
    # the EPC's own arrival estimate (current speed, 1 m/s² up to v_des), as for go / stop
    earliest = GoProfile(v, max(v, desired_speed), params.go_accel).time_to(distance)
    margin = params.go_margin
    for start, onset, red in green_intervals(events):
        first_arrival = max(start + margin if start > 0.0 else 0.0, earliest)
        # in the green if it can, else (the go rule's dilemma-zone crossing) in the yellow
        last_arrival = onset - margin if onset - margin >= first_arrival else red - margin
        if last_arrival < first_arrival:
            continue  # this green cannot be made
        low = distance / last_arrival if math.isfinite(last_arrival) else NO_GREEN_WAVE_LIMIT
        high = distance / first_arrival if start > 0.0 else NO_GREEN_WAVE_LIMIT
        return GreenWave(min(low, NO_RED), min(high, NO_RED))
    return NO_GREEN_WAVE
