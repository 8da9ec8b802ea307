"""The long-term plan: a dynamic programme over station x speed x time.

The state is (station k, speed v, arrival time t) on a grid: stations every ``step`` metres
from the car to the route's end, speeds every ``speed_step`` up to the station's limit,
times in bins of ``time_step`` seconds. A move from station k to k + 1 goes from speed v0 to
v1 at a constant acceleration within the vehicle's limits; it costs its battery energy
(:mod:`.energy`) plus ``time_weight`` joules per second it takes. At a stop line the car may
stand at speed 0 for as long as it likes (paying the time weight and the auxiliary power),
and it may only be at the line during a green: arriving at speed > 0 in a red, or leaving it
in a red, is not a move. The plan is the least-cost path from the car's state to the end.

Each (speed, bin) cell keeps one label, its cheapest, with its exact arrival time: moves
add their exact durations, so no rounding builds up along the route (rounding each move to
whole bins put a car 2.8 s late at a green 2 km on), and the signals judge exact times. The
one approximation is the bin itself: two labels in one bin keep the cheaper, which need not
be the one a later green would have preferred. With bins fine enough that no two labels
share one, the plan is the optimum: the tests compare it with a brute-force search over
every speed sequence and wait on small grids. A stop line sits on its nearest station.

All moves of one station at once with numpy (the pairs the acceleration limits allow, over
the bins that hold labels): about 0.4 s for the 2.5 km corridor at the default grid on this
machine (``python -m bench.perf --suite planner``). The default bin is 0.75 s: on the urban
corridor's plans its cost is within 1 % of 0.5 s bins' (1186 against 1179 kJ from the start,
0.1-0.8 % from two stations further on) at a third of the compute (0.43 against 1.35 s);
1 s bins cost 0.6-1.3 % more again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cloud.planner.energy import Vehicle, step_energy, step_time
from cloud.planner.request import PlanRequest, Signal


@dataclass(frozen=True)
class Grid:
    step: float = 20.0  # m between stations
    speed_step: float = 1.0  # m/s
    time_step: float = 0.75  # s per time bin (see the module docstring)


GRID = Grid()
Table = NDArray[np.float32]  # costs, exact times, moves: (speed, bin) or (v0, v1)


@dataclass(frozen=True)
class Plan:
    stations: NDArray[np.float64]  # m, from the car's station to the route end
    speeds: NDArray[np.float64]  # m/s at each station
    times: NDArray[np.float64]  # s after the request's time, recomputed from the speeds
    energy: float  # J from the battery along the plan
    cost: float  # J: energy + time weight x travel time (on the grid)
    signals_met: bool  # the exact times meet every green


class NoPlanError(ValueError):
    """No path reaches the route's end inside the horizon (the message says why)."""


def plan(request: PlanRequest, grid: Grid = GRID) -> Plan:
    """The least-cost plan for ``request`` on ``grid`` (see the module docstring)."""
    start, length = request.state.station, request.route.length
    count = max(1, math.ceil((length - start) / grid.step - 1e-9))
    stations = np.minimum(start + grid.step * np.arange(count + 1), length)
    top = max(request.route.limit_at(s) for s in stations)
    speeds = np.arange(0.0, top + 1e-9, grid.speed_step)
    bins = int(request.horizon / grid.time_step) + 1
    lines = _stop_lines(request.signals, stations)
    vehicle, weight = request.vehicle, request.time_weight

    # Each cell keeps its best label's cost and its exact arrival time (within the bin):
    # moves add their exact duration, so no rounding error builds up along the route.
    # float32: half the memory traffic of the moves; a cost of ~1 MJ keeps 0.1 J, an
    # arrival time of 600 s keeps 0.1 ms.
    cost: Table = np.full((speeds.size, bins), np.inf, dtype=np.float32)
    exact: Table = np.zeros((speeds.size, bins), dtype=np.float32)
    v_start = int(np.argmin(np.abs(speeds - request.state.speed)))
    cost[v_start, 0] = 0.0
    steps: list[_Step] = []
    for k in range(count):
        ds = float(stations[k + 1] - stations[k])
        grade = request.route.grade_at(0.5 * (stations[k] + stations[k + 1]))
        limit = request.route.limit_at(float(stations[k + 1]))
        energy = step_energy(vehicle, speeds[:, None], speeds[None, :], ds, grade)
        seconds = step_time(speeds[:, None], speeds[None, :], ds)
        move: Table = (energy + weight * np.where(np.isfinite(seconds), seconds, 0.0)).astype(
            np.float32
        )
        duration: Table = seconds.astype(np.float32)
        step = _Step(
            np.full(cost.shape, -1, dtype=np.int16), np.zeros(cost.shape, dtype=np.int32), None
        )
        cost, exact = _move(cost, exact, move, duration, speeds <= limit + 1e-9, grid, step)
        if k + 1 in lines:
            signal = request.signals[lines[k + 1]]
            cost, exact, step.waited = _at_the_line(
                cost, exact, signal, grid.time_step, weight + vehicle.aux_power
            )
        steps.append(step)
    if not np.isfinite(cost).any():
        raise NoPlanError(
            f"no plan reaches the route end ({length:.0f} m) within the {request.horizon:.0f} s "
            "horizon: raise the horizon or check the signals' greens"
        )
    v, t = (int(x) for x in np.unravel_index(int(np.argmin(cost)), cost.shape))
    total = float(cost[v, t])
    path = [v]
    for step in reversed(steps):
        while step.waited is not None and path[-1] == 0 and step.waited[t]:
            t -= 1  # stood at the line: the same station, one bin earlier
        v0, t0 = int(step.source_speed[path[-1], t]), int(step.source_bin[path[-1], t])
        path.append(v0)
        t = t0
    chosen = speeds[np.asarray(path[::-1])]
    exact_times = _times_along(stations, chosen, lines, request.signals, grid.time_step)
    energy_j = _energy_along(vehicle, stations, chosen, request, exact_times)
    met = all(request.signals[i].green_at(float(exact_times[k])) for k, i in lines.items())
    return Plan(stations, chosen, exact_times, energy_j, total, met)


@dataclass
class _Step:
    """What one station's move remembers for the way back, per (speed, bin) it reached."""

    source_speed: NDArray[np.int16]  # the speed index it came from (-1: unreached)
    source_bin: NDArray[np.int32]  # the time bin it came from
    waited: NDArray[np.bool_] | None  # at a stop line: stood still to be in this bin


def _move(  # noqa: PLR0917 (the move's arrays, all needed)
    cost: Table,
    exact: Table,
    move: Table,
    duration: Table,
    allowed: NDArray[np.bool_],
    grid: Grid,
    step: _Step,
) -> tuple[Table, Table]:
    """One station ahead: every (v0 -> v1) move from every reached cell, into the bin of its
    exact arrival time, keeping each target cell's cheapest label. All moves at once, over
    the bins that hold labels only."""
    bins = cost.shape[1]
    new_cost = np.full_like(cost, np.inf)
    new_exact = np.zeros_like(exact)
    reached = np.isfinite(cost)
    live = np.flatnonzero(reached.any(axis=1))
    if live.size == 0:
        return new_cost, new_exact  # nothing got this far: no plan (said by plan())
    columns = np.flatnonzero(reached[live].any(axis=0))
    lo, hi = int(columns[0]), int(columns[-1]) + 1
    to = np.flatnonzero(allowed)
    src_cost, src_exact = cost[live, lo:hi], exact[live, lo:hi]  # (L, W)
    # Only the moves the acceleration limits allow: (source row, target speed) pairs.
    pl, pa = np.nonzero(np.isfinite(move[np.ix_(live, to)]))
    if pl.size == 0:
        return new_cost, new_exact
    arrival = src_exact[pl] + duration[live[pl], to[pa]][:, None]  # (P, W)
    value = src_cost[pl] + move[live[pl], to[pa]][:, None]
    target = np.rint(arrival * np.float32(1.0 / grid.time_step)).astype(np.int32)
    ok = np.isfinite(value) & (target < bins)
    # A label's arrival grows with its bin and two labels more than one bin apart never
    # share a target bin: collisions within a pair are between neighbours only.
    same = ok[:, 1:] & ok[:, :-1] & (target[:, 1:] == target[:, :-1])
    first_dearer = value[:, :-1] > value[:, 1:]
    ok[:, :-1] &= ~(same & first_dearer)
    ok[:, 1:] &= ~(same & ~first_dearer)
    p, w = np.nonzero(ok)
    if p.size == 0:
        return new_cost, new_exact
    t = target[p, w]
    cell = to[pa[p]] * bins + t  # the target cell, flat over (speed, bin)
    val = value[p, w]
    best = np.full(cost.size, np.inf, dtype=np.float32)
    np.minimum.at(best, cell, val)
    won = val == best[cell]  # ties: the last of them writes, any is the optimum
    cell, p, w, t = cell[won], p[won], w[won], t[won]
    flat_cost, flat_exact = new_cost.reshape(-1), new_exact.reshape(-1)
    flat_cost[cell] = best[cell]
    flat_exact[cell] = arrival[p, w]
    step.source_speed.reshape(-1)[cell] = live[pl[p]]
    step.source_bin.reshape(-1)[cell] = lo + w
    return new_cost, new_exact


def _stop_lines(signals: tuple[Signal, ...], stations: NDArray[np.float64]) -> dict[int, int]:
    """Station index -> signal index, each stop line on its nearest station (not the car's)."""
    lines: dict[int, int] = {}
    for i, signal in enumerate(signals):
        if stations[0] < signal.station <= stations[-1]:
            k = int(np.argmin(np.abs(stations - signal.station)))
            lines[max(k, 1)] = i
    return lines


def _at_the_line(
    cost: Table,
    exact: Table,
    signal: Signal,
    time_step: float,
    per_second: float,
) -> tuple[Table, Table, NDArray[np.bool_]]:
    """At a stop line: standing still costs ``per_second``; the car may be at the line
    moving, or leave it, only in a green. Returns the costs, the exact times and the bins
    where standing was cheaper than arriving."""
    bins = cost.shape[1]
    per_bin = per_second * time_step
    ramp = per_bin * np.arange(bins)
    stood = np.minimum.accumulate(cost[0] - ramp) + ramp
    # Standing longer than the signal's longest red never pays: beyond the last arrival by
    # that much the car would stand through a whole green. (It also keeps the bins that
    # hold labels, and so the work of the next moves, to the arrivals' span.)
    arrivals = np.flatnonzero(np.isfinite(cost[0]))
    if arrivals.size:
        stood[int(arrivals[-1]) + int(signal.longest_red() / time_step) + 1 :] = np.inf
    waited = stood < cost[0] - 1e-9
    out, out_exact = cost.copy(), exact.copy()
    out[0] = np.where(waited, stood, cost[0])
    out_exact[0] = np.where(waited, np.arange(bins) * time_step, exact[0])
    out[~signal.green_array(out_exact)] = np.inf
    return out, out_exact, waited


def _times_along(
    stations: NDArray[np.float64],
    speeds: NDArray[np.float64],
    lines: dict[int, int],
    signals: tuple[Signal, ...],
    time_step: float,
) -> NDArray[np.float64]:
    """Arrival times along the plan from its speeds (exact); a stop at a line lasts until
    its next green."""
    times = np.zeros(stations.size)
    for k in range(1, stations.size):
        times[k] = times[k - 1] + float(
            step_time(speeds[k - 1], speeds[k], float(stations[k] - stations[k - 1]))
        )
        if k in lines and speeds[k] == 0.0:
            times[k] = signals[lines[k]].next_green(times[k], time_step)
    return times


def _energy_along(
    vehicle: Vehicle,
    stations: NDArray[np.float64],
    speeds: NDArray[np.float64],
    request: PlanRequest,
    times: NDArray[np.float64],
) -> float:
    total = 0.0
    for k in range(stations.size - 1):
        ds = float(stations[k + 1] - stations[k])
        grade = request.route.grade_at(0.5 * (stations[k] + stations[k + 1]))
        total += float(step_energy(vehicle, speeds[k], speeds[k + 1], ds, grade))
    moving = sum(
        float(step_time(speeds[k], speeds[k + 1], float(stations[k + 1] - stations[k])))
        for k in range(stations.size - 1)
    )
    standing = max(0.0, float(times[-1]) - moving)
    return total + vehicle.aux_power * standing
