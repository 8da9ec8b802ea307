"""The PLANT node: decode actuator requests → step the vehicle model → encode its outputs.

The vehicle moves only while BENCH_Control says run (before that it holds its initial
state, so waiting for slow nodes changes nothing). The model is stepped at a fixed 10 ms;
if the process fell behind, it catches up by several steps so plant time keeps pace with
the clock. Stale actuator requests mean no traction and no brake (the car coasts), and are
counted. The actuator commands are authenticated (SecOC, ``docs/secoc.md``): a forged,
replayed or stale command frame is rejected by the COM layer and counted
(``rejected_commands``, the heartbeat's RxFaults, a warning at most once a second); it
updates nothing, so the PLANT's reaction is the one to a missing command: after the input
timeout (3 cycles, 60 ms) it coasts with straight wheels until authentic commands return.

    python -m plant --initial-speed 15 --bus canloop:demo
    python -m plant --road 0:0:0,200:10:0,800:10:0.002 --bus canloop:demo
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass

from canloop.argtypes import finite_float, non_negative_float
from canloop.com.matrix import Matrix
from canloop.com.node import Outputs, ScenarioState
from canloop.com.rx import Receiver
from plant.model import PlantOutputs, VehiclePlant
from plant.params import VehicleParams
from plant.road import ROAD_SPEC_FORM, RoadProfile, parse_road_spec

log = logging.getLogger(__name__)

STEP = 0.01  # s, model step
MAX_CATCH_UP_STEPS = 10
REJECTION_LOG_INTERVAL = 1.0  # s between warnings about rejected commands


@dataclass(frozen=True)
class PlantConfig:
    initial_speed: float = 15.0  # m/s
    initial_station: float = 0.0  # m


@dataclass(frozen=True)
class Requests:
    traction: float
    brake: float
    steer: float


def decode_requests(rx: Receiver, now: float) -> tuple[Requests, bool]:
    """Actuator requests and whether they were fresh (stale → coast, straight wheels)."""
    long_cmd = rx.latest("MAB_LongCmd")
    steer_cmd = rx.latest("MAB_SteerCmd")
    long_ok = long_cmd is not None and rx.valid("MAB_LongCmd", now)
    steer_ok = steer_cmd is not None and rx.valid("MAB_SteerCmd", now)
    traction = long_cmd.signals["TractionForceReq"] if long_cmd and long_ok else 0.0
    brake = long_cmd.signals["BrakeForceReq"] if long_cmd and long_ok else 0.0
    steer = steer_cmd.signals["SteerAngleReq"] if steer_cmd and steer_ok else 0.0
    return Requests(traction, brake, steer), long_ok and steer_ok


def encode(out: PlantOutputs) -> Outputs:
    return {
        "PLANT_VehicleState": {
            "VehicleSpeed": out.vehicle_speed,
            "LongAccel": out.long_accel,
            "WheelForce": out.wheel_force,
        },
        "PLANT_Pose": {
            "Station": out.station,
            "LateralOffset": out.lateral_offset,
            "Heading": out.heading,
            "YawRate": out.yaw_rate,
        },
        "PLANT_Energy": {
            "TractionEnergy": out.traction_energy_kj,
            "BrakeEnergy": out.brake_energy_kj,
            "BatteryEnergy": out.battery_energy_kj,
        },
    }


class PlantApp:
    period = STEP

    def __init__(
        self,
        config: PlantConfig,
        params: VehicleParams | None = None,
        road: RoadProfile | None = None,
    ) -> None:
        # Start in steady cruise at the initial speed (forces settled, delay line filled),
        # not coasting for the first dead time.
        self.model = VehiclePlant(
            params or VehicleParams(),
            road or RoadProfile.flat(),
            config.initial_speed,
            config.initial_station,
            STEP,
            start_in_cruise=True,
        )
        self.outputs = self.model.outputs
        self.model_time: float | None = None  # clock time the model has reached
        self.stale_requests = 0
        self.rejected_commands = 0  # forged, replayed or stale (MAC / freshness) frames
        self._warned_at = -float("inf")
        self._coasting: bool | None = None  # this step's safe state; None: not yet in RUN

    def diagnostic_checks(self, now: float) -> dict[str, bool]:
        """The PLANT's own monitor for its fault memory (dbc/diag/plant.toml): True while it
        coasts in its safe state for want of a valid command; untested outside RUN."""
        return {} if self._coasting is None else {"fallback": self._coasting}

    def stats(self) -> dict[str, int]:
        return {"stale_requests": self.stale_requests, "rejected_commands": self.rejected_commands}

    def _count_rejections(self, now: float, rx: Receiver) -> None:
        rejected = rx.stats.bad_mac + rx.stats.replayed
        if rejected > self.rejected_commands and now - self._warned_at >= REJECTION_LOG_INTERVAL:
            log.warning(
                "PLANT: %d actuator command frames rejected so far (%d failed the MAC: forged "
                "or stale; %d replayed); they are treated as missing",
                rejected,
                rx.stats.bad_mac,
                rx.stats.replayed,
            )
            self._warned_at = now
        self.rejected_commands = rejected

    def step(self, now: float, rx: Receiver) -> Outputs:
        self._count_rejections(now, rx)
        control = rx.latest("BENCH_Control")
        running = control is not None and control.signals["ScenarioState"] == ScenarioState.RUN
        if running:
            requests, fresh = decode_requests(rx, now)
            if not fresh:
                self.stale_requests += 1
            self._coasting = not fresh
            if self.model_time is None:
                self.model_time = now - STEP
            steps = min(MAX_CATCH_UP_STEPS, max(1, round((now - self.model_time) / STEP)))
            for _ in range(steps):
                self.outputs = self.model.step(requests.traction, requests.brake, requests.steer)
            self.model_time = max(self.model_time + steps * STEP, now - STEP)
        return encode(self.outputs)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--initial-speed", type=non_negative_float, default=PlantConfig.initial_speed
    )
    parser.add_argument("--initial-station", type=finite_float, default=PlantConfig.initial_station)
    parser.add_argument(
        "--road",
        type=road_spec,
        default=None,  # PlantApp's flat road
        metavar="SPEC",
        help=f"grade and curvature over station, {ROAD_SPEC_FORM}; linear between points, "
        "constant beyond, e.g. 0:0:0,200:10:0,800:10:0.002 (default: flat and straight)",
    )


def road_spec(text: str) -> RoadProfile:
    """argparse type for --road: a bad spec is a usage error naming the point, not a crash."""
    try:
        return parse_road_spec(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def from_arguments(_matrix: Matrix, args: argparse.Namespace) -> PlantApp:
    return PlantApp(PlantConfig(args.initial_speed, args.initial_station), road=args.road)
