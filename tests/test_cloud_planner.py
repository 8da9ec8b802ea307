"""The cloud planner (issue 18): its energy model, the DP against a brute-force optimum on
small grids, requests refused field by field, and the HTTP service."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import time
from typing import Any

import numpy as np
import pytest
from aiohttp.test_utils import TestClient, TestServer
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.perf.planner_suite import corridor
from cloud.planner.dp import Grid, NoPlanError, plan
from cloud.planner.energy import Vehicle, step_energy, step_time
from cloud.planner.request import PlanRequest, RequestError, Route, Signal, State, parse
from cloud.service import answer, application

CAR = Vehicle()


def test_a_steady_cruise_costs_its_road_load_through_the_drive() -> None:
    v, ds = 12.0, 100.0
    road_load = CAR.mass * 9.81 * CAR.rolling + 0.5 * 1.2 * CAR.drag_area * v * v
    expected = road_load * ds / CAR.drive_efficiency + CAR.aux_power * ds / v
    assert float(step_energy(CAR, v, v, ds, 0.0)) == pytest.approx(expected, rel=1e-9)
    assert float(step_time(v, v, ds)) == pytest.approx(ds / v)


def test_braking_regenerates_up_to_the_regeneration_limit() -> None:
    gentle = float(step_energy(CAR, 10.0, 9.0, 20.0, 0.0))  # ~ -0.5 m/s²
    assert gentle < 0.0
    hard = float(step_energy(CAR, 10.0, 0.0, 20.0, 0.0))  # -2.5 m/s²: beyond 4 kN
    wheel = CAR.mass * (0 - 100) / 40 + CAR.mass * 9.81 * CAR.rolling
    assert wheel < -CAR.max_regen_force
    assert hard > -CAR.max_regen_force * CAR.regen_efficiency * 20.0 - 1e-6
    assert math.isinf(float(step_energy(CAR, 10.0, 0.0, 10.0, 0.0)))  # -5 m/s²: not allowed
    assert math.isinf(float(step_energy(CAR, 0.0, 0.0, 10.0, 0.0)))  # cannot move at all


def test_a_climb_costs_more_than_the_flat_and_a_descent_less() -> None:
    flat, up, down = (float(step_energy(CAR, 10.0, 10.0, 50.0, g)) for g in (0.0, 0.05, -0.05))
    assert down < flat < up


# -- the DP against brute force --------------------------------------------------------------


def brute_force(request: PlanRequest, grid: Grid) -> float:
    """The least cost over every speed sequence on the grid's stations and speeds, and every
    wait at each stop line (in the grid's time steps), by enumeration."""
    stations = np.arange(request.state.station, request.route.length + 1e-9, grid.step)
    speeds = np.arange(0.0, request.route.speed_limit + 1e-9, grid.speed_step)
    lines = {round((s.station - stations[0]) / grid.step): s for s in request.signals}
    v0 = float(speeds[np.argmin(np.abs(speeds - request.state.speed))])
    per_second = request.time_weight + request.vehicle.aux_power
    best = math.inf
    for tail in itertools.product(speeds, repeat=stations.size - 1):
        sequence = (v0, *tail)
        cost, t, feasible = 0.0, 0.0, True
        for k in range(1, stations.size):
            ds = float(stations[k] - stations[k - 1])
            e = float(step_energy(request.vehicle, sequence[k - 1], sequence[k], ds, 0.0))
            if not math.isfinite(e):
                feasible = False
                break
            dt = float(step_time(sequence[k - 1], sequence[k], ds))
            cost += e + request.time_weight * dt
            t += dt
            signal = lines.get(k)
            if signal is None:
                continue
            if sequence[k] > 0.0:
                if not signal.green_at(t):
                    feasible = False
                    break
            else:  # stand until the next green (waiting longer never pays here: no later line)
                leave = signal.next_green(t, grid.time_step / 100)
                cost += per_second * (leave - t)
                t = leave
        if feasible and t <= request.horizon:
            best = min(best, cost)
    return best


@settings(max_examples=25, deadline=None)
@given(
    start=st.sampled_from([0.0, 1.0, 2.0, 3.0]),
    weight=st.floats(0.0, 3000.0),
    cycle=st.floats(6.0, 20.0),
    green_share=st.floats(0.2, 0.8),
    offset=st.floats(0.0, 20.0),
    line=st.integers(1, 4),
)
def test_the_plan_is_the_brute_force_optimum_on_a_small_grid(  # noqa: PLR0917 (hypothesis)
    start: float, weight: float, cycle: float, green_share: float, offset: float, line: int
) -> None:
    grid = Grid(step=5.0, speed_step=1.0, time_step=0.02)
    signal = Signal(1, 5.0 * line, cycle, offset, green_share * cycle)
    request = PlanRequest(
        Route(25.0, 4.0), (signal,), State(0.0, start, 0.0), CAR, weight, horizon=40.0
    )
    expected = brute_force(request, grid)
    try:
        found = plan(request, grid)
    except NoPlanError:
        assert math.isinf(expected)
        return
    per_bin = (weight + CAR.aux_power) * grid.time_step
    assert found.cost == pytest.approx(expected, rel=1e-6, abs=2 * per_bin + 1e-6)
    assert found.signals_met
    assert found.speeds[0] == start
    accel = np.diff(found.speeds**2) / (2 * np.diff(found.stations))
    assert (accel <= CAR.max_accel + 1e-9).all() and (accel >= -CAR.max_decel - 1e-9).all()


def test_a_red_that_cannot_be_met_is_waited_out_at_the_line() -> None:
    # Green only from 60 s: a car 40 m away at 10 m/s cannot crawl that long (the speed
    # grid's lowest speed above 0 covers 40 m in 40 s), so it stops at the line and waits.
    signal = Signal(1, 40.0, greens=((60.0, 90.0),))
    request = PlanRequest(Route(80.0, 10.0), (signal,), State(0.0, 10.0, 0.0), CAR, 100.0)
    found = plan(request, Grid(step=5.0, speed_step=1.0, time_step=0.05))
    at_line = int(np.argmin(np.abs(found.stations - 40.0)))
    assert found.signals_met
    assert found.speeds[at_line] == 0.0
    assert found.times[at_line] == pytest.approx(60.0, abs=0.05)  # leaves as the green starts


def test_no_plan_within_the_horizon_is_said() -> None:
    signal = Signal(1, 20.0, greens=((500.0, 510.0),))
    request = PlanRequest(Route(40.0, 10.0), (signal,), State(0.0, 5.0, 0.0), CAR, horizon=100)
    with pytest.raises(NoPlanError, match="within the 100 s horizon"):
        plan(request, Grid(step=5.0))


# -- requests ---------------------------------------------------------------------------------


def corridor_request() -> dict[str, Any]:
    """make bench's 2.5 km arterial with five fixed-time signals, the car at rest, at 100 s."""
    raw = corridor()
    raw["state"]["time"] = 100.0
    return raw


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.pop("route"), "route: want an object"),
        (lambda r: r["route"].update(length=-5), r"route.length: -5 is outside"),
        (lambda r: r["route"].update(lenght=5), "route.lenght: unknown field"),
        (lambda r: r["state"].update(speed="fast"), "state.speed: want a finite number"),
        (lambda r: r["state"].update(station=2600), "state.station: 2600 is outside"),
        (lambda r: r["signals"][1].update(green=100), r"signals\[1\].green: 100 is outside"),
        (lambda r: r["signals"][0].pop("id"), r"signals\[0\].id: want an integer"),
        (lambda r: r["signals"].append({"id": 9, "station": 5, "greens": [[3, 1]]}),
         r"signals\[5\].greens\[0\]: want \[start, end\]"),
        (lambda r: r.update(vehicle={"mass": 0}), "vehicle.mass must be > 0"),
        (lambda r: r.update(horizon=1e9), "request.horizon: 1000000000.0 is outside"),
    ],
)  # fmt: skip
def test_a_bad_request_names_the_field(change: Any, message: str) -> None:
    raw = corridor_request()
    change(raw)
    with pytest.raises(RequestError, match=message):
        parse(raw)


def test_the_corridor_plan_meets_every_green_in_about_a_second() -> None:
    started = time.perf_counter()
    reply = answer(corridor_request())
    took = time.perf_counter() - started
    print(f"corridor plan: {took:.3f} s, {reply['energy_wh'] / 2.5:.1f} Wh/km, "
          f"{reply['travel_time_s']:.1f} s")  # fmt: skip
    assert reply["signals_met"]
    assert reply["points"][0][:2] == [0.0, 100.0] and reply["points"][-1][0] == 2500.0
    assert all(v <= 17.88 + 1e-9 for _s, _t, v in reply["points"])
    assert reply["valid_until"] > reply["valid_from"] == 100.0
    assert len(reply["plan_id"]) == 16 and reply["plan_id"] == answer(corridor_request())["plan_id"]
    assert took < 10.0  # the target is 1 s (make bench measures it); this only catches a blow-up


# -- the service ----------------------------------------------------------------------------


def test_the_service_answers_plans_and_bad_requests_and_stays_up() -> None:
    async def scenario() -> None:
        async with TestClient(TestServer(application())) as client:
            good = await client.post("/plan", json=corridor_request())
            assert good.status == 200
            body = await good.json()
            assert body["signals_met"] and body["points"]
            broken = await client.post("/plan", data=b"{not json")
            assert broken.status == 400 and "not JSON" in (await broken.json())["error"]
            bad = corridor_request()
            bad["state"]["speed"] = -1
            refused = await client.post("/plan", json=bad)
            assert refused.status == 400
            assert (await refused.json())["error"].startswith("state.speed: -1 is outside")
            hopeless = corridor_request()
            hopeless["horizon"] = 20
            none = await client.post("/plan", json=hopeless)
            assert none.status == 422 and "horizon" in (await none.json())["error"]
            health = await client.get("/health")
            assert health.status == 200 and (await health.json())["ok"]

    asyncio.run(scenario())


def test_the_reply_is_json_serialisable_as_it_stands() -> None:
    json.dumps(answer(corridor_request()))
