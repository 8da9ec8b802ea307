"""The ENV node that plays a catalogue case: the same ENV_* frames as the
catch-up's, from the case's actors and road.

Decode: the ego from PLANT_Pose / PLANT_VehicleState, RUN from BENCH_Control. Compute: the
case's world one period on (:class:`bench.catalogue.world.CaseWorld`) and what the sensors
see of it (:func:`sense`, pure). Encode: radar objects (every actor in range and field of
view, adjacent lanes included, plus roadside posts as clutter), the lane camera with the
road's curvature, V2V from the actor that has it, ground truth for the bench, and the
driver's ACC controls (ENV_DriverInput: the ego's set speed, or the case's ``[[driver]]``
script).

    python -m bench.catalogue.player --case bench/catalogue/cases/fsra_lead_brake.toml \\
        --param decel=2 --bus canloop:demo
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.catalogue.case import Case, CaseError, load_case
from bench.catalogue.world import ActorState, CaseWorld, free_space, in_ego_frame, road_curvature
from bench.env.catchup import NO_SIGNAL, V2V_POINTS, V2V_SPACING, roadside_posts
from bench.env.driver import driver_input
from bench.env.mirror import mirror_ego, run_start
from bench.env.sensors import EgoPose, LaneParams, RadarParams, lane_detection, radar_scan
from canloop.com.forecast import encode_forecast
from canloop.com.matrix import Matrix
from canloop.com.node import Outputs
from canloop.com.rx import Receiver
from canloop.runner import node_argument_parser, run_node_process

log = logging.getLogger("canloop.env.catalogue")
EGO_LENGTH = 4.3  # m, the plant's car (VW ID.3 class), front bumper at its station


@dataclass(frozen=True)
class Truth:
    """What the bench judges by: the nearest actor in the ego's path, and contact."""

    gap: float  # m, free space to it (0 when none is ahead: see present)
    present: bool
    speed: float
    collision: bool


def in_path(ego: EgoPose, state: ActorState, ego_width: float) -> bool:
    """The actor overlaps the ego's width (a car half in the lane counts)."""
    return abs(state.lateral - ego.lateral) < 0.5 * (ego_width + state.actor.width)


def ground_truth(ego: EgoPose, actors: list[ActorState], ego_width: float) -> Truth:
    ahead = [
        s
        for s in actors
        if in_path(ego, s, ego_width) and s.station + s.actor.length > ego.station - EGO_LENGTH
    ]
    if not ahead:
        return Truth(0.0, False, 0.0, False)
    nearest = min(ahead, key=lambda s: s.station)
    gap = free_space(ego, nearest)
    return Truth(max(0.0, gap), True, nearest.speed, gap <= 0.0)


def sense(
    case: Case, ego: EgoPose, actors: list[ActorState], slots: int, rng: np.random.Generator
) -> list[dict[str, float]]:
    """The radar's object list: actors (in the ego's frame, curves included) and posts."""
    curvature = road_curvature(case.road, ego.station)
    radar = RadarParams()
    objects = [in_ego_frame(ego, s.station, s.lateral, s.speed, curvature) for s in actors]
    post_lateral = case.road.lane_width * (case.road.lanes - case.ego.lane - 0.5) + 1.5
    for post in roadside_posts(ego.station, radar.max_range):
        objects.append(in_ego_frame(ego, post.station, post_lateral, 0.0, curvature))
    return [
        {"Range": d.range, "RangeRate": d.range_rate, "Azimuth": d.azimuth, "Valid": float(d.valid)}
        for d in radar_scan(ego, objects, slots, rng, radar)
    ]


class CatalogueEnv:
    period = 0.05

    def __init__(self, matrix: Matrix, case: Case, seed: int) -> None:
        self.case = case
        self.world = CaseWorld(case)
        self.rng = np.random.default_rng(seed)
        self.radar_slots = len(matrix.get("ENV_RadarObject").mux_values)
        self.v2v_frames = len(matrix.get("ENV_V2VForecast").mux_values)
        self.spat_events = len(matrix.get("ENV_SPaT").mux_values)
        self.ego = EgoPose(0.0, 0.0, 0.0, case.ego.speed)
        self.run_started: float | None = None
        self.last_time: float | None = None
        self.collided = False
        self.logged = 0
        self.driver = case.driver_at(None)

    def step(self, now: float, rx: Receiver) -> Outputs:
        mirror_ego(self.ego, rx)
        self.run_started = run_start(self.run_started, now, rx)
        if self.run_started is not None:
            run_time = now - self.run_started
            dt = 0.0 if self.last_time is None else run_time - self.last_time
            self.world.step(run_time, dt, self.ego)
            self.last_time = run_time
            self._log_actions()
        driver = self.case.driver_at(self.last_time)
        if driver != self.driver:
            state = "on" if driver[1] else "off"
            log.info("t=%.2f s: driver sets %g m/s, ACC %s", self.last_time, driver[0], state)
            self.driver = driver
        actors = self.world.actors
        truth = ground_truth(self.ego, actors, self.case.ego.width)
        self.collided = self.collided or truth.collision
        v2v = next((s for s in actors if s.actor.v2v), None)
        forecast = None if v2v is None else np.full(V2V_POINTS, v2v.speed)
        curvature = road_curvature(self.case.road, self.ego.station)
        sensors = sense(self.case, self.ego, actors, self.radar_slots, self.rng)
        return {
            "ENV_RadarObject": dict(enumerate(sensors)),
            "ENV_LaneDetection": lane_detection(
                self.ego.lateral, self.ego.heading, curvature, self.rng, LaneParams()
            ),
            **encode_forecast("ENV_V2VForecast", forecast, V2V_SPACING, self.v2v_frames),
            "ENV_GroundTruth": {
                "TrueGap": truth.gap if truth.present else 655.0,
                "EgoStation": max(0.0, self.ego.station),
                "Collision": float(self.collided),
                "RedLightViolation": 0.0,
                "LeadPresent": float(truth.present),
                "LeadSpeed": truth.speed,
            },
            "ENV_SPaT": {i: NO_SIGNAL for i in range(self.spat_events)},
            "ENV_DriverInput": driver_input(*driver),
        }

    def _log_actions(self) -> None:
        fired = sorted((t, s.actor.name, what) for s in self.world.actors for t, what in s.fired)
        for t, name, what in fired[self.logged :]:
            log.info("t=%.2f s: %s %s", t, name, what)
        self.logged = len(fired)


def parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r}: want NAME=VALUE")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a number") from None


def main(argv: list[str] | None = None) -> int:
    parser = node_argument_parser("bench.catalogue.player", "ENV node that plays a catalogue case")
    parser.add_argument("--case", type=Path, required=True, help="the case file (TOML)")
    parser.add_argument(
        "--param", type=parse_param, action="append", default=[], metavar="NAME=VALUE"
    )
    parser.add_argument("--seed", type=int, default=1, help="sensor noise seed")
    args = parser.parse_args(argv)
    try:
        case = load_case(args.case, dict(args.param))
    except CaseError as error:
        parser.error(str(error))

    def factory(matrix: Matrix, _args: argparse.Namespace) -> CatalogueEnv:
        return CatalogueEnv(matrix, case, args.seed)

    return run_node_process("ENV", factory, argv, parser)


if __name__ == "__main__":
    sys.exit(main())
