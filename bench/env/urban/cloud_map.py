"""The route map the EPC carries for the cloud plan (``--cloud-map``): the ego route's
length and speed limit, and every stop line with the green windows of its signal in run
time (the seconds since the bench's RUN; run time 0 is SUMO time ``WARMUP``), as a city's
published signal timing would give them. Greens only: the planner never plans to cross in
a yellow.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bench.env.urban import DATA_DIR, WARMUP, EgoRoute
from bench.env.urban.config import parse_signals, signal_timelines
from bench.env.urban.corridor import load_corridor
from bench.env.urban.signals import EGO_GROUP, SignalState, intervals


def cloud_map(route: EgoRoute, signals: str, until: float) -> dict[str, Any]:
    """The map for a run of ``signals`` (``--signals``) over run time [0, ``until``]."""
    corridor = load_corridor(DATA_DIR)
    timelines = signal_timelines(corridor, parse_signals(signals, DATA_DIR), WARMUP + until)
    lines = []
    for line in route.stop_lines:
        greens = intervals(timelines[line.intersection][EGO_GROUP], SignalState.GREEN,
                           WARMUP, WARMUP + until)  # fmt: skip
        lines.append(
            {
                "id": line.intersection,
                "station": round(line.station, 2),
                "greens": [[round(a - WARMUP, 3), round(b - WARMUP, 3)] for a, b in greens],
            }
        )
    return {
        "route": {"length": round(route.length, 2), "speed_limit": route.speed_limit},
        "signals": lines,
    }


def write_cloud_map(path: Path, route: EgoRoute, signals: str, until: float) -> Path:
    path.write_text(json.dumps(cloud_map(route, signals, until), indent=1))
    return path
