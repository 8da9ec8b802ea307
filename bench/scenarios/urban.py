"""Eco-ACC in an urban corridor (Kim et al. 2018, section 3.B; Bae et al. 2022).

The ego starts standing at the west end of the bundled 2.5 km arterial (8 signalized
intersections, SUMO traffic from counts, the timing plan or a replayed controller log) and
drives east to the end of its route; the run ends there. No V2V: the lead comes from the
radar alone, the MAB assumes the worst case for it (it may brake to a stop at any moment);
SPaT gives the next signal's timing. ``--controller baseline`` puts the conventional IDM ACC
in the MAB instead of the eco-ACC, through the same plant, traffic and seed.

Judged from the trace alone (bench.analysis.urban_metrics): the route completes; RedLightViolation
and Collision never set; TrueGap >= d_min - 0.5 m behind moving traffic; friction braking
below 2 % of the traction energy (the eco-ACC decelerates by coasting and regeneration)
except in emergencies; every periodic message within 5 % of its DBC rate.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from bench.analysis.metrics import solve_time_from_stats
from bench.analysis.report_urban import plan_signal_timelines, urban_report
from bench.analysis.urban_metrics import URBAN_MESSAGES, urban_metrics, urban_series
from bench.cloud_link.model import LinkConfig, parse_link
from bench.cloud_link.services import EXCHANGES, CloudServiceError, cloud_services
from bench.env.urban import DATA_DIR, EGO_START_STATION, SPEED_LIMIT, EgoRoute, ego_route
from bench.env.urban.cloud_map import write_cloud_map
from bench.env.urban.config import parse_signals
from bench.scenarios.base import SERVICES, RunContext, Scenario, ScenarioOption, ServiceContext
from bench.scenarios.processes import ProcessSpec
from canloop.com.rx import Receiver
from canloop.faults import FaultPlan

SEED = 1
CONTROLLERS = ("eco", "baseline")  # ecu_firmware.mab.app.CONTROLLERS
#: Safety net: the route takes ~200-300 s (2.5 km at up to 17.9 m/s with red lights); a run
#: still going after this has stalled somewhere, and fails.
MAX_RUN_TIME = 900.0

D_MIN_MARGIN = 0.5  # m below d_min tolerated behind moving traffic
BRAKE_ENERGY_SHARE = 0.02  # friction brake energy / traction energy, emergencies aside
RATE_TOLERANCE = 0.05  # every periodic message within 5 % of its DBC rate


@functools.cache
def route() -> EgoRoute:
    """The bundled corridor's ego route (built once and cached by bench.env.urban)."""
    return ego_route()


def check_signals(spec: str) -> None:
    """``--signals`` as the ENV will read it (a missing event log fails here, before the run)."""
    parse_signals(spec, DATA_DIR)


def link_config(values: Mapping[str, str], faults: FaultPlan | None) -> LinkConfig:
    """The cloud link of a run: ``--link`` with the fault plan's link faults on top."""
    config = parse_link(values.get("link", ""), int(values.get("seed", SEED)))
    link_faults = faults.link_faults if faults is not None else ()
    if link_faults and values.get("cloud", "on") != "on":
        raise CloudServiceError(
            f"{faults.source if faults else ''}: link faults need the cloud link (--cloud on)"
        )
    windows = [
        (f.kind.removeprefix("link_"), f.start, f.end,
         float(f.params.get("seconds", f.params.get("probability", 0.0))))
        for f in link_faults
    ]  # fmt: skip
    return config.with_faults(windows)


@contextlib.contextmanager
def cloud(context: ServiceContext) -> Iterator[Mapping[str, tuple[str, ...]]]:
    """With ``--cloud on``: the planner and the link before it for this run, and the EPC's
    arguments to reach them (bench.cloud_link.services); the map it carries is written
    for the run's signals and traffic."""
    values = context.values
    link = link_config(values, context.faults)
    if values.get("cloud", "on") != "on":
        yield {}
        return
    with cloud_services(context.run_dir, link=link, virtual=context.virtual) as endpoints:
        published = values.get("published", "same")
        cloud_map = write_cloud_map(
            endpoints.folder / "map.json",
            route(),
            values.get("signals", "plan") if published == "same" else published,
            MAX_RUN_TIME,
            float(values.get("traffic", "1")),
        )
        yield {
            "EPC": ("--cloud-url", endpoints.url, "--cloud-map", str(cloud_map),
                    "--cloud-key", str(endpoints.key_file)),
        }  # fmt: skip


def recordings(run_dir: Path) -> dict[str, list[tuple[float, Any]]]:
    """The cloud link's exchanges (``cloud/exchanges.jsonl``) by the run time they were sent:
    an MCAP trace gets them as ``/cloud/exchanges``."""
    path = run_dir / "cloud" / EXCHANGES
    if not path.is_file():
        return {}
    entries = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {"/cloud/exchanges": [(float(e["sent"]), e) for e in entries]}


def check_published(spec: str) -> None:
    """``--published``: same, or a signal source as ``--signals`` takes."""
    if spec != "same":
        check_signals(spec)


def route_end_reached(rx: Receiver) -> bool:
    """The bench's finish condition: the ground truth puts the ego past the route end."""
    truth = rx.latest("ENV_GroundTruth")
    return truth is not None and truth.signals["EgoStation"] >= route().length


def metrics(context: RunContext) -> dict[str, Any]:
    found = urban_metrics(context.run_trace, route_length=route().length)
    found["controller"] = context.options.get("controller", "eco")
    found["seed"] = int(context.options.get("seed", SEED))
    if context.virtual:
        found.update(solve_time_from_stats(context.nodes))
    return found


def report(context: RunContext, found: dict[str, Any], path: Path) -> None:
    start, end = context.window
    series = urban_series(context.run_trace)
    timelines = plan_signal_timelines(
        route().stop_lines, context.options.get("signals", "plan"), start, end
    )
    travel = found.get("travel_time_s", math.nan)
    urban_report(
        series,
        timelines,
        start,
        path,
        f"canloop urban: {found.get('controller', 'eco')} controller, seed "
        f"{found.get('seed', SEED)}, signals {context.options.get('signals', 'plan')}; "
        f"{travel:.1f} s, {found.get('energy_wh_per_km', math.nan):.1f} Wh/km, "
        f"{found.get('stops', 0)} stops; cloud plan {context.options.get('cloud', 'on')}"
        + (
            f" ({found.get('cloud_plan_share', 0.0):.0%} of the route)"
            if context.options.get("cloud", "on") == "on"
            else ""
        ),
    )


def criteria(m: dict[str, Any]) -> dict[str, tuple[bool, float, str]]:
    """Pass criteria of issue 4, from the trace metrics (bench.analysis.urban_metrics)."""
    length = route().length
    verdicts = {
        "route completed": (
            bool(m["route_completed"]),
            m["final_station"],
            f">= {length:.0f} m",
        ),
        "no red-light violation": (
            not m["red_light_violation"],
            float(m["red_light_violation"]),
            "0",
        ),
        "no collision": (not m["collision"], float(m["collision"]), "0"),
        "gap above d_min - 0.5 m behind moving traffic": (
            m["moving_gap_margin"] >= -D_MIN_MARGIN,
            m["moving_gap_margin"],
            f">= -{D_MIN_MARGIN} m",
        ),
        "message rates within 5 %": (
            m["worst_rate_error"] <= RATE_TOLERANCE,
            m["worst_rate_error"],
            f"<= {RATE_TOLERANCE}",
        ),
    }
    if m.get("controller", "eco") == "eco":
        # The eco-ACC's claim; the IDM baseline brakes by design (it is reported, not judged).
        verdicts["friction brake energy share (no emergency)"] = (
            m["routine_brake_energy_share"] < BRAKE_ENERGY_SHARE,
            m["routine_brake_energy_share"],
            f"< {BRAKE_ENERGY_SHARE}",
        )
    return verdicts


URBAN = Scenario(
    name="urban",
    description="eco-ACC along an 8-signal urban corridor in SUMO traffic (no V2V), to the "
    "end of the route",
    run_time=MAX_RUN_TIME,
    processes=(
        ProcessSpec(
            "PLANT",
            "plant",
            ("--initial-speed", "0", "--initial-station", str(EGO_START_STATION)),
        ),
        ProcessSpec("MAB", "ecu_firmware.mab", ("--controller", "eco")),
        # v_des = the speed limit; no --worst-case-decel: the MAB handles the worst-case
        # radar lead itself (docs/eco_acc_mpc.md).
        ProcessSpec(
            "EPC", "ecu_firmware.epc", ("--speed-limit", str(SPEED_LIMIT), "--cloud", "on")
        ),
        ProcessSpec("ENV", "bench.env.urban", ("--seed", str(SEED), "--signals", "plan")),
    ),
    criteria=criteria,
    metrics=metrics,
    report=report,
    finish_when=route_end_reached,
    options=(
        ScenarioOption("seed", "ENV", "--seed", str(SEED), "traffic and sensor seed", check=int),
        ScenarioOption(
            "controller",
            "MAB",
            "--controller",
            "eco",
            "eco: the eco-ACC MPC; baseline: the IDM ACC it is compared with",
            choices=CONTROLLERS,
        ),
        ScenarioOption(
            "signals",
            "ENV",
            "--signals",
            "plan",
            "plan (timing_plan.csv) | events:FILE (ATSPM hi-res log) | events:sample",
            check=check_signals,
        ),
        ScenarioOption(
            "traffic",
            "ENV",
            "--traffic-scale",
            "1",
            "SUMO traffic volume multiplier (0: an empty corridor, the DP lower bound's world)",
            check=float,
        ),
        ScenarioOption(
            "cloud",
            "EPC",
            "--cloud",
            "on",
            "on (default, as the paper's bench): the EPC tracks the cloud planner's long-term "
            "plan over the emulated link; off: the on-board eco cruise alone",
            choices=("on", "off"),
        ),
        ScenarioOption(
            "published",
            SERVICES,
            "",
            "same",
            "the signal timing on the EPC's map: same (the ENV's --signals) | plan | "
            "events:FILE (a published plan that the controller does not keep: the live SPaT "
            "corrects the map)",
            check=check_published,
        ),
        ScenarioOption(
            "link",
            SERVICES,
            "",
            "latency=0.05",
            "the cloud link: latency=S,jitter=S,loss=P,outage=START+DURATION (run time)",
            check=parse_link,
        ),
    ),
    services=cloud,
    recordings=recordings,
)

__all__ = ["URBAN", "URBAN_MESSAGES", "route", "route_end_reached"]
