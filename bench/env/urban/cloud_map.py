"""The route map the EPC carries for the cloud plan (``--cloud-map``): the ego route's
length and speed limit, and every stop line with the green windows of its signal in run
time (the seconds since the bench's RUN; run time 0 is SUMO time ``WARMUP``), as a city's
published signal timing would give them. Greens only: the planner never plans to cross in
a yellow.

Each stop line also carries the time its queue needs to clear at the start of a green
(``queue_clearance``), estimated from the city's turning-movement counts as a traffic
engineer would: the eastbound through and right-turn volume per lane arriving during the
red (uniform arrivals, scaled by the run's traffic multiplier), discharged at the
saturation headway after the start-up lost time. The EPC lets the plan reach the line only
that long after the green starts (``ecu_firmware/epc/cloud_plan.py``). An empty corridor's
queues are 0.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bench.env.urban import DATA_DIR, WARMUP, EgoRoute
from bench.env.urban.config import parse_signals, signal_timelines
from bench.env.urban.corridor import ApproachCount, load_corridor
from bench.env.urban.signals import EGO_GROUP, SignalState, intervals

# Highway Capacity Manual defaults as commonly quoted (base saturation flow 1900 veh/h per
# lane, i.e. ~1.9 s headway; start-up lost time 2 s); not checked against the HCM itself.
SATURATION_HEADWAY = 1.9  # s per vehicle leaving a queue
START_UP_LOST_TIME = 2.0  # s before the queue moves at that rate


def queue_clearance(count: ApproachCount, lanes: int, red: float, traffic_scale: float) -> float:
    """Seconds after a green's start until the ego lane's queue has cleared (0: none)."""
    arrivals = traffic_scale * (count.through + count.right) / max(lanes, 1) * red / 3600.0
    return 0.0 if arrivals <= 0.0 else START_UP_LOST_TIME + SATURATION_HEADWAY * arrivals


def cloud_map(
    route: EgoRoute, signals: str, until: float, traffic_scale: float = 1.0
) -> dict[str, Any]:
    """The map for a run of ``signals`` (``--signals``) over run time [0, ``until``]."""
    corridor = load_corridor(DATA_DIR)
    timelines = signal_timelines(corridor, parse_signals(signals, DATA_DIR), WARMUP + until)
    lines = []
    for line in route.stop_lines:
        greens = intervals(timelines[line.intersection][EGO_GROUP], SignalState.GREEN,
                           WARMUP, WARMUP + until)  # fmt: skip
        row = corridor.plan[line.intersection]
        red = row.cycle - (row.arterial_split - row.yellow - row.all_red)
        count = corridor.counts[line.intersection, "W"]
        lines.append(
            {
                "id": line.intersection,
                "station": round(line.station, 2),
                "greens": [[round(a - WARMUP, 3), round(b - WARMUP, 3)] for a, b in greens],
                "queue_clearance": round(
                    queue_clearance(count, corridor.arterial.lanes, red, traffic_scale), 2
                ),
            }
        )
    return {
        "route": {"length": round(route.length, 2), "speed_limit": route.speed_limit},
        "signals": lines,
    }


def write_cloud_map(
    path: Path, route: EgoRoute, signals: str, until: float, traffic_scale: float = 1.0
) -> Path:
    path.write_text(json.dumps(cloud_map(route, signals, until, traffic_scale), indent=1))
    return path
