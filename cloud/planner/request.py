"""What the EPC asks the planner: the route, the signals along it, the car's state and the
vehicle parameters it may know. Parsed from JSON with one clear error per bad field.

    {"route": {"length": 2500, "speed_limit": 17.88,
               "limits": [{"from": 0, "to": 800, "limit": 13.9}],     # optional
               "grades": [{"from": 0, "to": 400, "grade": 0.02}]},    # optional
     "signals": [{"id": 1, "station": 420, "cycle": 90, "green_start": 12, "green": 40},
                 {"id": 2, "station": 900, "greens": [[0, 18], [60, 102]]}],
     "state": {"station": 0, "speed": 0, "time": 1712.4},
     "vehicle": {"mass": 1900, ...},                                  # optional, see Vehicle
     "time_weight": 1500, "horizon": 600}                             # optional

Signal times are seconds after the request's ``state.time``: a periodic plan (``cycle``,
the first green's start ``green_start`` and its length ``green``) or explicit green windows
(``greens``, a SPaT forecast). A signal may be green at most ``horizon`` seconds ahead.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cloud.planner.energy import Vehicle

DEFAULT_TIME_WEIGHT = 1500.0  # J per second of travel time (~ the cost of 1.5 kW)
DEFAULT_HORIZON = 600.0  # s
MAX_HORIZON = 3600.0  # s
MAX_LENGTH = 50_000.0  # m: a planner request is a corridor, not a country


class RequestError(ValueError):
    """A request that cannot be planned; the message names the field and what is wrong."""


@dataclass(frozen=True)
class Segment:
    start: float
    end: float
    value: float


@dataclass(frozen=True)
class Route:
    length: float
    speed_limit: float
    limits: tuple[Segment, ...] = ()
    grades: tuple[Segment, ...] = ()

    def limit_at(self, station: float) -> float:
        for seg in self.limits:
            if seg.start <= station < seg.end:
                return seg.value
        return self.speed_limit

    def grade_at(self, station: float) -> float:
        for seg in self.grades:
            if seg.start <= station < seg.end:
                return seg.value
        return 0.0


@dataclass(frozen=True)
class Signal:
    id: int
    station: float
    cycle: float = 0.0  # s; 0: explicit windows
    green_start: float = 0.0
    green: float = 0.0
    greens: tuple[tuple[float, float], ...] = ()

    def green_at(self, t: float) -> bool:
        if self.greens:
            return any(a <= t < b for a, b in self.greens)
        return (t - self.green_start) % self.cycle < self.green

    def longest_red(self) -> float:
        """The longest time the signal is not green (s): what a car may have to stand."""
        if self.greens:
            gaps = [
                b0 - a1 for (_a0, a1), (b0, _b1) in zip(self.greens, self.greens[1:], strict=False)
            ]
            return max([self.greens[0][0], *gaps])
        return self.cycle - self.green

    def green_array(self, times: NDArray[np.floating[Any]]) -> NDArray[np.bool_]:
        """:meth:`green_at` of every element of ``times``."""
        if self.greens:
            green = np.zeros(times.shape, dtype=bool)
            for a, b in self.greens:
                green |= (times >= a) & (times < b)
            return green
        return np.asarray(np.mod(times - self.green_start, self.cycle) < self.green)

    def next_green(self, t: float, step: float) -> float:
        """The first time >= ``t`` (on a ``step`` grid) at which the signal is green."""
        probe = t
        for _ in range(int(MAX_HORIZON / step) + 1):
            if self.green_at(probe):
                return probe
            probe += step
        return math.inf


@dataclass(frozen=True)
class State:
    station: float
    speed: float
    time: float


@dataclass(frozen=True)
class PlanRequest:
    route: Route
    signals: tuple[Signal, ...]
    state: State
    vehicle: Vehicle = Vehicle()  # noqa: RUF009 (frozen: one shared default is safe)
    time_weight: float = DEFAULT_TIME_WEIGHT
    horizon: float = DEFAULT_HORIZON


def parse(raw: Any) -> PlanRequest:
    """A :class:`PlanRequest` from decoded JSON, or :class:`RequestError`."""
    body = _table(raw, "request")
    _only(body, "request", {"route", "signals", "state", "vehicle", "time_weight", "horizon"})
    route = _route(_table(body.get("route"), "route"))
    state_raw = _table(body.get("state"), "state")
    _only(state_raw, "state", {"station", "speed", "time"})
    state = State(
        _number(state_raw, "station", "state", low=0.0, high=route.length),
        _number(state_raw, "speed", "state", low=0.0, high=100.0),
        _number(state_raw, "time", "state", default=0.0),
    )
    if state.station >= route.length:
        raise RequestError("state.station: the car is at or past the route's end")
    signals_raw = body.get("signals", [])
    if not isinstance(signals_raw, list):
        raise RequestError("signals: want a list")
    signals = tuple(_signal(s, f"signals[{i}]", route) for i, s in enumerate(signals_raw))
    vehicle = _vehicle(body.get("vehicle", {}))
    return PlanRequest(
        route,
        signals,
        state,
        vehicle,
        _number(body, "time_weight", "request", default=DEFAULT_TIME_WEIGHT, low=0.0),
        _number(body, "horizon", "request", default=DEFAULT_HORIZON, low=1.0, high=MAX_HORIZON),
    )


def _route(raw: Mapping[str, Any]) -> Route:
    _only(raw, "route", {"length", "speed_limit", "limits", "grades"})
    length = _number(raw, "length", "route", low=1.0, high=MAX_LENGTH)
    limit = _number(raw, "speed_limit", "route", low=0.5, high=70.0)
    limits = _segments(raw.get("limits", []), "route.limits", "limit", 0.5, 70.0)
    grades = _segments(raw.get("grades", []), "route.grades", "grade", -0.3, 0.3)
    return Route(length, limit, limits, grades)


def _segments(raw: Any, where: str, key: str, low: float, high: float) -> tuple[Segment, ...]:
    if not isinstance(raw, list):
        raise RequestError(f"{where}: want a list of {{from, to, {key}}}")
    out = []
    for i, item in enumerate(raw):
        table = _table(item, f"{where}[{i}]")
        _only(table, f"{where}[{i}]", {"from", "to", key})
        start = _number(table, "from", f"{where}[{i}]")
        end = _number(table, "to", f"{where}[{i}]")
        if end <= start:
            raise RequestError(f"{where}[{i}]: 'to' ({end}) must be greater than 'from'")
        out.append(Segment(start, end, _number(table, key, f"{where}[{i}]", low=low, high=high)))
    return tuple(out)


def _signal(raw: Any, where: str, route: Route) -> Signal:
    table = _table(raw, where)
    _only(table, where, {"id", "station", "cycle", "green_start", "green", "greens"})
    ident = table.get("id")
    if not isinstance(ident, int) or isinstance(ident, bool):
        raise RequestError(f"{where}.id: want an integer, not {ident!r}")
    station = _number(table, "station", where, low=0.0, high=route.length)
    if "greens" in table:
        windows = table["greens"]
        if not isinstance(windows, list) or not windows:
            raise RequestError(f"{where}.greens: want a non-empty list of [start, end]")
        pairs = []
        for k, pair in enumerate(windows):
            if (
                not isinstance(pair, list)
                or len(pair) != 2
                or not all(_is_number(x) for x in pair)
                or not pair[0] < pair[1]
            ):
                raise RequestError(f"{where}.greens[{k}]: want [start, end] with start < end")
            pairs.append((float(pair[0]), float(pair[1])))
        return Signal(ident, station, greens=tuple(sorted(pairs)))
    cycle = _number(table, "cycle", where, low=1.0, high=600.0)
    green = _number(table, "green", where, low=0.0, high=cycle)
    start = _number(table, "green_start", where, default=0.0)
    return Signal(ident, station, cycle, start, green)


def _vehicle(raw: Any) -> Vehicle:
    table = _table(raw, "vehicle")
    names = {f.name for f in fields(Vehicle)}
    _only(table, "vehicle", names)
    values = {k: _number(table, k, "vehicle") for k in table}
    vehicle = Vehicle(**values)
    try:
        vehicle.check()
    except ValueError as exc:
        raise RequestError(str(exc)) from None
    return vehicle


def _table(raw: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(raw, Mapping):
        raise RequestError(f"{where}: want an object, not {type(raw).__name__}")
    return raw


def _only(table: Mapping[str, Any], where: str, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise RequestError(
            f"{where}.{unknown[0]}: unknown field (fields: {', '.join(sorted(allowed))})"
        )


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _number(
    table: Mapping[str, Any],
    key: str,
    where: str,
    *,
    default: float | None = None,
    low: float = -math.inf,
    high: float = math.inf,
) -> float:
    if key not in table:
        if default is None:
            raise RequestError(f"{where}.{key}: missing")
        return default
    value = table[key]
    if not _is_number(value):
        raise RequestError(f"{where}.{key}: want a finite number, not {value!r}")
    if not low <= value <= high:
        raise RequestError(f"{where}.{key}: {value} is outside [{low:g}, {high:g}]")
    return float(value)
