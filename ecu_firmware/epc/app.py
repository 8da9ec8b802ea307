"""The EPC node: decode radar, V2V, SPaT and vehicle state → fuse → encode lead, forecast,
traffic light and route plan.

Route plan: ``--speed-limit`` is sent as SpeedLimit and, unless ``--desired-speed`` is
given, as the eco-ACC's DesiredSpeed too (the urban case: v_des = the legal limit).
The driver's set speed (ENV_DriverInput, :mod:`ecu_firmware.epc.driver`) caps that
desired speed while the driver has the ACC on; missing, stale or off, it changes nothing.
Cloud plan (``--cloud on``): the long-term plan from the cloud planner, tracked and sent as
EPC_CloudPlan (:mod:`ecu_firmware.epc.cloud_session`); off, EPC_CloudPlan says Valid 0.
Traffic light: see :mod:`ecu_firmware.epc.spat` (``Valid 0`` when ENV_SPaT is missing,
stale, inconsistent or dark); the route plan's GreenWaveMin / GreenWaveMax come from the
same SPaT (:func:`ecu_firmware.epc.spat.green_wave`; 0 = no bound).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from canloop.com.forecast import decode_forecast, encode_forecast
from canloop.com.matrix import Matrix
from canloop.com.node import Outputs
from canloop.com.rx import Receiver
from ecu_firmware.epc.cloud_client import CloudClient
from ecu_firmware.epc.cloud_plan import CloudConfig, CloudMap, CloudMapError
from ecu_firmware.epc.cloud_session import CLOUD_OFF, CloudOutput, CloudSession
from ecu_firmware.epc.degraded import (
    SignalMemory,
    hold_lost_signal,
    lead_or_unknown,
    plausible_speed,
    plausible_v2v,
    radar_plausible,
    radar_usable,
)
from ecu_firmware.epc.driver import DriverInput, capped_desired_speed, decode_driver_input
from ecu_firmware.epc.fusion import (
    NO_LEAD,
    FusionParams,
    LeadEstimate,
    RadarObject,
    Track,
    forecast_speeds,
    fuse,
)
from ecu_firmware.epc.spat import (
    NO_GREEN_WAVE,
    NO_LIGHT,
    GreenWave,
    MovementEvent,
    SignalState,
    SpatParams,
    TrafficLight,
    green_wave,
    traffic_light,
)

RUN_STATE = 1  # BENCH_Control.ScenarioState "run"
FORECAST_SPACING = 0.5  # s between EPC_LeadForecast points
FORECAST_POINTS = 24  # 8 instances x 3 points: 0 .. 11.5 s, beyond the MPC's 10 s


@dataclass(frozen=True)
class EpcConfig:
    desired_speed: float = 25.0  # m/s, the route plan's v_des (scenario-configured for now)
    speed_limit: float = 27.8  # m/s
    worst_case_decel: float | None = None  # m/s²; None = constant-speed prediction
    fusion: FusionParams = field(default_factory=FusionParams)
    spat: SpatParams = field(default_factory=SpatParams)


@dataclass(frozen=True)
class EpcInputs:
    radar: list[RadarObject]  # fresh instances only
    v2v_points: np.ndarray | None  # lead speed at k * v2v_spacing, when complete and fresh
    v2v_spacing: float
    ego_speed: float | None
    spat: list[MovementEvent] | None = None  # every event fresh, else None
    driver: DriverInput | None = None  # ENV_DriverInput when fresh, else None


@dataclass(frozen=True)
class EpcOutputs:
    lead: LeadEstimate
    forecast: np.ndarray | None  # lead speed at k * FORECAST_SPACING
    desired_speed: float
    speed_limit: float
    light: TrafficLight = NO_LIGHT
    green_wave: GreenWave = NO_GREEN_WAVE


def decode_spat(rx: Receiver, now: float, instances: int) -> list[MovementEvent] | None:
    """Every ENV_SPaT event with its age, or None if any instance is missing or stale."""
    events = []
    for index in range(instances):
        snap = rx.latest("ENV_SPaT", index)
        if snap is None or not rx.valid("ENV_SPaT", now, index):
            return None
        s = snap.signals
        events.append(
            MovementEvent(
                SignalState(int(s["SignalState"])),
                int(s["IntersectionId"]),
                s["DistanceToStopLine"],
                s["MinEndTime"],
                s["MaxEndTime"],
                s["LikelyTime"],
                age=max(0.0, now - snap.rx_time),
            )
        )
    return events


def decode_inputs(
    rx: Receiver, now: float, radar_objects: int, v2v_frames: int, spat_events: int
) -> EpcInputs:
    radar = []
    for index in range(radar_objects):
        snap = rx.latest("ENV_RadarObject", index)
        if snap is not None and rx.valid("ENV_RadarObject", now, index):
            s = snap.signals
            radar.append(RadarObject(s["Range"], s["RangeRate"], s["Azimuth"], bool(s["Valid"])))
    v2v = decode_forecast(rx, "ENV_V2VForecast", v2v_frames, now)
    state = rx.latest("PLANT_VehicleState")
    ego = state.signals["VehicleSpeed"] if state and rx.valid("PLANT_VehicleState", now) else None
    spat = decode_spat(rx, now, spat_events)
    driver = decode_driver_input(rx, now)
    return EpcInputs(radar, v2v[0] if v2v else None, v2v[1] if v2v else 0.0, ego, spat, driver)


def compute(
    track: Track | None, inputs: EpcInputs, now: float, config: EpcConfig
) -> tuple[Track | None, EpcOutputs]:
    """Pure: fusion, prediction and the traffic light from decoded inputs."""
    times = FORECAST_SPACING * np.arange(FORECAST_POINTS)
    desired = capped_desired_speed(config.desired_speed, inputs.driver)
    light = traffic_light(
        inputs.spat, speed=inputs.ego_speed, desired_speed=desired, params=config.spat
    )
    wave = green_wave(
        inputs.spat, speed=inputs.ego_speed, desired_speed=desired, params=config.spat
    )
    if inputs.ego_speed is None:  # without our own speed, range rate means nothing
        lead = NO_LEAD
        return None, EpcOutputs(lead, None, desired, config.speed_limit, light, wave)
    v2v_resampled = None
    v2v_now = None
    if inputs.v2v_points is not None:
        source_times = inputs.v2v_spacing * np.arange(len(inputs.v2v_points))
        v2v_resampled = np.interp(times, source_times, inputs.v2v_points)
        v2v_now = float(inputs.v2v_points[0])
    track, lead = fuse(track, inputs.radar, v2v_now, inputs.ego_speed, now, params=config.fusion)
    forecast = forecast_speeds(lead, v2v_resampled, times, config.worst_case_decel)
    return track, EpcOutputs(lead, forecast, desired, config.speed_limit, light, wave)


def decode_run_time(rx: Receiver, now: float) -> float | None:
    """Seconds since the bench's RUN (BENCH_Control.SimTime, aged), or None before RUN."""
    control = rx.latest("BENCH_Control")
    if control is None or control.signals["ScenarioState"] != RUN_STATE:
        return None
    return float(control.signals["SimTime"]) + max(0.0, now - control.rx_time)


def decode_station(rx: Receiver, now: float) -> float | None:
    """The car's station on the route (PLANT_Pose, standing for a map-matched GNSS fix)."""
    pose = rx.latest("PLANT_Pose")
    if pose is None or not rx.valid("PLANT_Pose", now):
        return None
    return float(pose.signals["Station"])


def encode_cloud(out: CloudOutput) -> Outputs:
    return {
        "EPC_CloudPlan": {
            "PlanSpeed": min(max(out.speed, 0.0), 655.35),
            "Behind": min(max(out.behind, -204.8), 204.7),
            "PlanAge": min(max(out.age, 0.0), 102.3),
            "Valid": float(out.valid),
            "State": float(out.state),
            "PlanId": float(out.plan_id),
        }
    }


def encode(out: EpcOutputs, forecast_frames: int) -> Outputs:
    return {
        "EPC_Lead": {
            "Distance": out.lead.distance,
            "Speed": out.lead.speed,
            "Valid": float(out.lead.valid),
            "Source": float(out.lead.source),
        },
        **encode_forecast("EPC_LeadForecast", out.forecast, FORECAST_SPACING, forecast_frames),
        "EPC_RoutePlan": {
            "DesiredSpeed": out.desired_speed,
            "SpeedLimit": out.speed_limit,
            "GreenWaveMin": out.green_wave.min_speed,
            "GreenWaveMax": out.green_wave.max_speed,
        },
        "EPC_TrafficLight": {
            "Distance": min(out.light.distance, NO_LIGHT.distance),
            "RedStart": out.light.red_start,
            "RedEnd": out.light.red_end,
            "Valid": float(out.light.valid),
            "IntersectionId": float(out.light.intersection_id),
        },
    }


def warm_up_fusion(params: FusionParams) -> None:
    """Run the Kalman filter once before the node's loop, on a made-up target: numpy's first
    LAPACK call (``inv``, ``solve``) initialises the BLAS library, 93 ms of CPU measured in a
    real-time catch-up, which was a deadline miss of the first step with a radar target
    (50 ms period). The result is thrown away: the track starts empty."""
    target = [RadarObject(50.0, 0.0, 0.0, True)]
    track, _ = fuse(None, target, 20.0, 20.0, 0.0, params=params)
    fuse(track, target, 20.0, 20.0, 0.05, params=params)


class EpcApp:
    period = 0.05

    def __init__(
        self, matrix: Matrix, config: EpcConfig, cloud: CloudSession | None = None
    ) -> None:
        self.config = config
        self.cloud = cloud
        self.radar_objects = len(matrix.get("ENV_RadarObject").mux_values)
        self.v2v_frames = len(matrix.get("ENV_V2VForecast").mux_values)
        self.forecast_frames = len(matrix.get("EPC_LeadForecast").mux_values)
        self.spat_events = len(matrix.get("ENV_SPaT").mux_values)
        self.track: Track | None = None
        self.signal_memory: SignalMemory | None = None
        warm_up_fusion(config.fusion)
        # Calibratable over UDS (WriteDataByIdentifier, dbc/diag/epc.toml): read each step.
        self.calibration = {"gate_sigma": config.fusion.gate_sigma}
        self._radar_plausible: bool | None = None  # last step's; None: radar not all fresh

    def diagnostic_checks(self, now: float) -> dict[str, bool]:
        """The EPC's own monitor for its fault memory (dbc/diag/epc.toml): True = failed.
        Untested while not every radar instance is fresh (its timeout DTC tells that); the
        cloud plan's only with --cloud on."""
        checks = {} if self.cloud is None else self.cloud.diagnostic_checks()
        if self._radar_plausible is not None:
            checks["plausibility:radar"] = not self._radar_plausible
        return checks

    def reset(self) -> None:
        """ECUReset: tracks and signal memory start again."""
        self.track = None
        self.signal_memory = None
        self._radar_plausible = None

    def step(self, now: float, rx: Receiver) -> Outputs:
        gate = self.calibration["gate_sigma"]
        if gate != self.config.fusion.gate_sigma:
            self.config = replace(self.config, fusion=replace(self.config.fusion, gate_sigma=gate))
        inputs = decode_inputs(rx, now, self.radar_objects, self.v2v_frames, self.spat_events)
        # Failed inputs say "unknown", never "nothing there" (ecu_firmware/epc/degraded.py).
        complete = len(inputs.radar) == self.radar_objects
        self._radar_plausible = radar_plausible(inputs.radar) if complete else None
        ego = plausible_speed(inputs.ego_speed)
        inputs = replace(inputs, ego_speed=ego, v2v_points=plausible_v2v(inputs.v2v_points))
        self.track, out = compute(self.track, inputs, now, self.config)
        lead = lead_or_unknown(
            out.lead,
            ego_ok=ego is not None,
            radar_ok=radar_usable(inputs.radar, self.radar_objects),
        )
        self.signal_memory, light = hold_lost_signal(
            self.signal_memory, out.light, spat_fresh=inputs.spat is not None, speed=ego, now=now
        )
        cloud = CLOUD_OFF
        if self.cloud is not None:
            cloud = self.cloud.step(
                decode_run_time(rx, now), decode_station(rx, now), ego, inputs.spat
            )
        return {
            **encode(replace(out, lead=lead, light=light), self.forecast_frames),
            **encode_cloud(cloud),
        }

    def stats(self) -> dict[str, object]:
        return {} if self.cloud is None else {"cloud": self.cloud.stats()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--desired-speed",
        type=float,
        default=None,
        help="eco-ACC v_des in m/s (default: the speed limit)",
    )
    parser.add_argument(
        "--speed-limit", type=float, default=EpcConfig.speed_limit, help="m/s (route plan)"
    )
    parser.add_argument(
        "--worst-case-decel",
        type=float,
        default=None,
        help="predict the lead braking at this rate (m/s²) when no V2V",
    )
    cloud = parser.add_argument_group("cloud plan (ecu_firmware/epc/cloud_plan.py)")
    cloud.add_argument("--cloud", choices=("on", "off"), default="off",
                       help="track the cloud planner's long-term plan (default off)")  # fmt: skip
    cloud.add_argument("--cloud-url", default=None, help="the planner (or the link before it)")
    cloud.add_argument("--cloud-map", type=Path, default=None,
                       help="the route and its signal plans (JSON)")  # fmt: skip
    cloud.add_argument("--cloud-key", type=Path, default=None,
                       help="file with the hex key the planner signs its plans with")  # fmt: skip
    cloud.add_argument("--cloud-time-weight", type=float, default=None,
                       help="J per second of travel time asked of the planner")  # fmt: skip


def cloud_session(args: argparse.Namespace) -> CloudSession | None:
    """The cloud plan from the options, or None with --cloud off; SystemExit naming what
    is missing or unreadable."""
    if args.cloud == "off":
        return None
    for option in ("cloud_url", "cloud_map", "cloud_key"):
        if getattr(args, option) is None:
            raise SystemExit(f"EPC: --cloud on needs --{option.replace('_', '-')}")
    try:
        cloud_map = CloudMap.load(args.cloud_map)
        key = bytes.fromhex(args.cloud_key.read_text().strip())
    except CloudMapError as exc:
        raise SystemExit(f"EPC: {exc}") from None
    except (OSError, ValueError) as exc:
        raise SystemExit(f"EPC: --cloud-key {args.cloud_key}: {exc}") from None
    client = CloudClient(args.cloud_url, virtual=getattr(args, "virtual_time", False))
    return CloudSession(cloud_map, key, client, CloudConfig(time_weight=args.cloud_time_weight))


def from_arguments(matrix: Matrix, args: argparse.Namespace) -> EpcApp:
    for option in ("desired_speed", "speed_limit", "worst_case_decel"):
        value = getattr(args, option)
        if value is not None and not value >= 0.0:
            raise SystemExit(f"EPC: --{option.replace('_', '-')} must be >= 0, got {value}")
    desired = args.speed_limit if args.desired_speed is None else args.desired_speed
    config = EpcConfig(desired, args.speed_limit, args.worst_case_decel)
    return EpcApp(matrix, config, cloud_session(args))
