"""ENV node for the car-following catch-up scenario (the paper's first HIL experiment).

A straight road; a front vehicle at constant speed starting beyond radar range, sending its
speed forecast by V2V (a perfect constant-speed prediction, as in the paper); radar and lane
camera on the ego, mirrored from PLANT_Pose / PLANT_VehicleState; roadside posts as radar
clutter outside the lane (so in-path selection is exercised); ground truth for the bench.
The world starts moving when BENCH_Control says run.

    python -m bench.env.catchup --lead-speed 20 --initial-gap 220 --seed 1 --bus canloop:demo
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

import numpy as np

from bench.env.driver import NO_DRIVER_INPUT
from bench.env.mirror import mirror_ego, run_start
from bench.env.sensors import (
    EgoPose,
    LaneParams,
    RadarParams,
    WorldObject,
    lane_detection,
    radar_scan,
)
from canloop.argtypes import non_negative_float, positive_float, probability
from canloop.com.forecast import encode_forecast
from canloop.com.matrix import Matrix
from canloop.com.node import Outputs
from canloop.com.rx import Receiver
from canloop.runner import node_argument_parser, run_node_process

V2V_SPACING = 0.5  # s
V2V_POINTS = 24
POST_SPACING = 50.0  # m between roadside posts
POST_LATERAL = 5.0  # m left of the lane centre
NO_SIGNAL = {
    "IntersectionId": 0.0,
    "SignalState": 0.0,  # dark
    "DistanceToStopLine": 3276.7,
    "MinEndTime": 0.0,
    "MaxEndTime": 0.0,
    "LikelyTime": 0.0,
}


@dataclass(frozen=True)
class CatchupWorld:
    lead_speed: float = 20.0  # m/s, constant
    initial_gap: float = 220.0  # m between ego front and lead rear at start
    ego_initial_station: float = 0.0  # m, ego front bumper
    seed: int = 1
    radar: RadarParams = field(default_factory=RadarParams)
    lane: LaneParams = field(default_factory=LaneParams)


def lead_station(world: CatchupWorld, run_time: float) -> float:
    return world.ego_initial_station + world.initial_gap + world.lead_speed * max(0.0, run_time)


def roadside_posts(ego_front: float, max_range: float) -> list[WorldObject]:
    first = np.ceil(ego_front / POST_SPACING) * POST_SPACING
    stations = np.arange(first, ego_front + max_range + POST_SPACING, POST_SPACING)
    return [WorldObject(float(s), POST_LATERAL, 0.0) for s in stations]


class CatchupEnv:
    period = 0.05

    def __init__(self, matrix: Matrix, world: CatchupWorld) -> None:
        self.world = world
        self.rng = np.random.default_rng(world.seed)
        self.radar_slots = len(matrix.get("ENV_RadarObject").mux_values)
        self.v2v_frames = len(matrix.get("ENV_V2VForecast").mux_values)
        self.spat_events = len(matrix.get("ENV_SPaT").mux_values)
        self.ego = EgoPose(world.ego_initial_station, 0.0, 0.0, 0.0)
        self.run_started: float | None = None
        self.collision = False

    def _update_inputs(self, now: float, rx: Receiver) -> None:
        mirror_ego(self.ego, rx)
        self.run_started = run_start(self.run_started, now, rx)

    def step(self, now: float, rx: Receiver) -> Outputs:
        self._update_inputs(now, rx)
        run_time = 0.0 if self.run_started is None else now - self.run_started
        ego, world = self.ego, self.world
        lead_rear = lead_station(world, run_time)
        gap = lead_rear - ego.station
        self.collision = self.collision or gap <= 0.0
        objects = [
            WorldObject(lead_rear, 0.0, world.lead_speed),
            *roadside_posts(ego.station, world.radar.max_range),
        ]
        detections = radar_scan(ego, objects, self.radar_slots, self.rng, world.radar)
        radar = {
            i: {
                "Range": d.range,
                "RangeRate": d.range_rate,
                "Azimuth": d.azimuth,
                "Valid": float(d.valid),
            }
            for i, d in enumerate(detections)
        }
        forecast = np.full(V2V_POINTS, world.lead_speed)
        return {
            "ENV_RadarObject": radar,
            "ENV_LaneDetection": lane_detection(
                ego.lateral, ego.heading, 0.0, self.rng, world.lane
            ),
            **encode_forecast("ENV_V2VForecast", forecast, V2V_SPACING, self.v2v_frames),
            "ENV_GroundTruth": {
                "TrueGap": max(0.0, gap),
                "EgoStation": ego.station,
                "Collision": float(self.collision),
                "RedLightViolation": 0.0,
                "LeadPresent": 1.0,
                "LeadSpeed": world.lead_speed,
            },
            # No signal on this road: every event says "dark", no stop line.
            "ENV_SPaT": {i: NO_SIGNAL for i in range(self.spat_events)},
            "ENV_DriverInput": NO_DRIVER_INPUT,  # the route plan's v_des, as in the paper
        }


def main(argv: list[str] | None = None) -> int:
    parser = node_argument_parser("bench.env.catchup", "ENV node of the catch-up scenario")
    parser.add_argument("--lead-speed", type=non_negative_float, default=CatchupWorld.lead_speed)
    parser.add_argument("--initial-gap", type=positive_float, default=CatchupWorld.initial_gap)
    parser.add_argument("--seed", type=int, default=CatchupWorld.seed)
    parser.add_argument("--radar-dropout", type=probability, default=RadarParams.dropout)

    def factory(matrix: Matrix, args: argparse.Namespace) -> CatchupEnv:
        radar = RadarParams(dropout=args.radar_dropout)
        return CatchupEnv(
            matrix, CatchupWorld(args.lead_speed, args.initial_gap, 0.0, args.seed, radar)
        )

    return run_node_process("ENV", factory, argv, parser)


if __name__ == "__main__":
    sys.exit(main())
