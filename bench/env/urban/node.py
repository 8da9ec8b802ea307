"""ENV node of the urban corridor (the paper's second HIL experiment): SUMO traffic and
signals around the ego mirrored from PLANT_Pose / PLANT_VehicleState.

Publishes radar (vehicles around the ego, in-path selection is the EPC's job), the lane
camera (a straight arterial: curvature 0), perfect SPaT of the next signal on the route as
a 3-event J2735 MovementEvent list, no V2V (every ENV_V2VForecast instance Valid 0), and
the ground truth. SUMO holds until BENCH_Control says run, then advances in lockstep with
the node's clock: everything depends only on ``now``, the seed and the inputs.

    python -m bench.env.urban --seed 1 --signals plan --bus canloop:demo
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from bench.env.driver import NO_DRIVER_INPUT
from bench.env.mirror import mirror_ego, run_start
from bench.env.sensors import EgoPose, LaneParams, RadarParams, lane_detection, radar_scan
from bench.env.urban.build import BuildError
from bench.env.urban.config import WARMUP, parse_signals
from bench.env.urban.corridor import DATA_DIR, CorridorError
from bench.env.urban.route import EGO_START_STATION
from bench.env.urban.signals import spat_outputs
from bench.env.urban.world import UrbanWorld, WorldConfig
from canloop.argtypes import non_negative_float, probability
from canloop.com.forecast import encode_forecast
from canloop.com.matrix import Matrix
from canloop.com.node import Outputs
from canloop.com.rx import Receiver
from canloop.runner import node_argument_parser, run_node_process

log = logging.getLogger(__name__)

NO_LEAD_GAP = 655.35  # m, ENV_GroundTruth.TrueGap maximum: no vehicle ahead
V2V_SPACING = 0.5  # s (sent with Valid 0: there is no V2V in the urban scenario)
CURVATURE = 0.0  # 1/m: the generated arterial is straight


class UrbanEnv:
    period = 0.05

    def __init__(
        self,
        matrix: Matrix,
        world: UrbanWorld,
        *,
        seed: int,
        radar: RadarParams | None = None,
        lane: LaneParams | None = None,
    ) -> None:
        self.world = world
        self.rng = np.random.default_rng(seed)
        self.radar = radar or RadarParams()
        self.lane = lane or LaneParams()
        self.radar_slots = len(matrix.get("ENV_RadarObject").mux_values)
        self.v2v_frames = len(matrix.get("ENV_V2VForecast").mux_values)
        self.spat_events = len(matrix.get("ENV_SPaT").mux_values)
        self.ego = EgoPose(EGO_START_STATION, 0.0, 0.0, 0.0)
        self.run_started: float | None = None

    def _update_inputs(self, now: float, rx: Receiver) -> None:
        mirror_ego(self.ego, rx)
        self.run_started = run_start(self.run_started, now, rx)

    def step(self, now: float, rx: Receiver) -> Outputs:
        self._update_inputs(now, rx)
        world, ego = self.world, self.ego
        run_time = 0.0 if self.run_started is None else now - self.run_started
        if self.run_started is not None:
            world.advance_to(run_time, ego)
        detections = radar_scan(ego, world.objects(), self.radar_slots, self.rng, self.radar)
        radar = {
            i: {
                "Range": d.range,
                "RangeRate": d.range_rate,
                "Azimuth": d.azimuth,
                "Valid": float(d.valid),
            }
            for i, d in enumerate(detections)
        }
        ahead = world.signal_ahead(run_time, ego.station, self.spat_events)
        lead = world.lead(ego.station)
        return {
            "ENV_RadarObject": radar,
            "ENV_LaneDetection": lane_detection(
                ego.lateral, ego.heading, CURVATURE, self.rng, self.lane
            ),
            "ENV_SPaT": spat_outputs(ahead.stop_line, ahead.events, ego.station, self.spat_events),
            **encode_forecast("ENV_V2VForecast", None, V2V_SPACING, self.v2v_frames),
            "ENV_GroundTruth": {
                "TrueGap": NO_LEAD_GAP if lead is None else min(NO_LEAD_GAP, max(0.0, lead.gap)),
                "EgoStation": max(0.0, ego.station),
                "RedLightViolation": float(world.red_light_violation is not None),
                "Collision": float(world.collision),
                "LeadPresent": float(lead is not None),
                "LeadSpeed": 0.0 if lead is None else lead.speed,
            },
            "ENV_DriverInput": NO_DRIVER_INPUT,  # v_des is the speed limit (route plan)
        }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--signals",
        default="plan",
        help="plan (fixed time, timing_plan.csv) | events:FILE (replay an ATSPM hi-res log) "
        "| events:sample (the bundled log)",
    )
    parser.add_argument(
        "--event-map",
        type=Path,
        default=None,
        help="controller phase → intersection mapping (default: the corridor's "
        "signal_event_map.csv)",
    )
    parser.add_argument(
        "--traffic-scale", type=non_negative_float, default=1.0, help="volume multiplier"
    )
    parser.add_argument("--corridor", type=Path, default=DATA_DIR, help="corridor sources")
    parser.add_argument("--radar-dropout", type=probability, default=RadarParams.dropout)
    parser.add_argument(
        "--warmup", type=non_negative_float, default=WARMUP, help="s of traffic before RUN"
    )


def world_config(args: argparse.Namespace) -> WorldConfig:
    return WorldConfig(
        seed=args.seed,
        signals=parse_signals(args.signals, args.corridor, args.event_map),
        traffic_scale=args.traffic_scale,
        corridor_dir=args.corridor,
        warmup=args.warmup,
    )


def main(argv: list[str] | None = None) -> int:
    parser = node_argument_parser("bench.env.urban", "ENV node of the urban corridor")
    add_arguments(parser)
    worlds: list[UrbanWorld] = []

    def factory(matrix: Matrix, args: argparse.Namespace) -> UrbanEnv:
        try:
            world = UrbanWorld(world_config(args))
        except (CorridorError, BuildError) as exc:
            print(f"ENV: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        worlds.append(world)
        radar = RadarParams(dropout=args.radar_dropout)
        return UrbanEnv(matrix, world, seed=args.seed, radar=radar)

    try:
        return run_node_process("ENV", factory, argv, parser)
    finally:
        for world in worlds:
            log.info(
                "world at sim time %.1f s: route complete %s, red-light violation %s, "
                "collision %s, SUMO teleports %d, ego lost %s",
                world.sim_time,
                world.route_complete,
                world.red_light_violation,
                world.collision,
                world.teleports,
                world.ego_lost,
            )
            world.close()
