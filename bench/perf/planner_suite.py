"""The cloud planner's compute time (issue 18: under 1 s for the 2.5 km corridor).

The corridor request of tests/test_cloud_planner.py (five fixed-time signals, the car at
rest at the start) planned on the default grid (0.75 s bins), against the same request on
the finer grid of 0.5 s bins, measured in the same run: median and p99 over the repeats,
and the plans' energy per km and travel time.
"""

from __future__ import annotations

import time
from typing import Any

from bench.perf.report import Row
from canloop.stats import median, percentile
from cloud.planner.dp import GRID, Grid, plan
from cloud.planner.request import parse

TARGET_S = 1.0
FINE_TIME_STEP = 0.5  # s: the bins the default was chosen against (cloud/planner/dp.py)
SIGNALS = ((420, 10), (900, 40), (1400, 70), (1950, 5), (2300, 50))  # station m, green start s


def corridor() -> dict[str, Any]:
    return {
        "route": {"length": 2500, "speed_limit": 17.88},
        "signals": [
            {"id": i, "station": s, "cycle": 90, "green_start": off, "green": 45}
            for i, (s, off) in enumerate(SIGNALS, start=1)
        ],
        "state": {"station": 0, "speed": 0, "time": 0.0},
    }


def run(quick: bool = False) -> tuple[list[Row], dict[str, Any]]:
    request = parse(corridor())
    coarse = Grid(GRID.step, GRID.speed_step, FINE_TIME_STEP)  # the baseline: finer bins
    times: dict[str, list[float]] = {"default": [], "coarse": []}
    found = {}
    for _ in range(3 if quick else 10):
        for name, grid in (("default", GRID), ("coarse", coarse)):
            started = time.perf_counter()
            found[name] = plan(request, grid)
            times[name].append(time.perf_counter() - started)
    best = found["default"]
    km = request.route.length / 1000.0
    rows = [
        Row("planner", "2.5 km corridor plan, median", "s", median(times["default"]),
            median(times["coarse"]), f"{coarse.time_step:g} s bins", False,
            f"<= {TARGET_S:g} s", median(times["default"]) <= TARGET_S),
        Row("planner", "  p99", "s", percentile(times["default"], 99),
            percentile(times["coarse"], 99), f"{coarse.time_step:g} s bins", False, "-", None),
        Row("planner", "  plan's energy", "Wh/km", best.energy / 3600 / km,
            found["coarse"].energy / 3600 / km, f"{coarse.time_step:g} s bins", False, "-",
            None),
        Row("planner", "  plan's travel time", "s", float(best.times[-1]),
            float(found["coarse"].times[-1]), f"{coarse.time_step:g} s bins", False, "-", None),
    ]  # fmt: skip
    return rows, {"seconds": times, "signals_met": best.signals_met}
