"""A pure closed loop of the urban ECU functions, without a bus: a fixed-time signal and an
optional constant-speed lead (the world), the EPC's SPaT rule, the MAB's longitudinal
function (eco-ACC MPC or the IDM baseline) and the plant model.

The ECUs see what they would see on CAN, one controller period late (0.1 s: EPC output to
MAB input), and run at their periods (MAB 0.1 s; plant 10 ms). Firmware must not import the
plant; tests may.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ecu_firmware.eco_acc.mpc import EcoAccMpc, MpcInput, MpcResult
from ecu_firmware.epc.app import FORECAST_POINTS, FORECAST_SPACING
from ecu_firmware.epc.fusion import LeadEstimate, LeadSource, forecast_speeds
from ecu_firmware.epc.spat import (
    MovementEvent,
    SignalState,
    SpatParams,
    green_wave,
    traffic_light,
)
from ecu_firmware.mab.baseline import IdmParams, baseline_step
from ecu_firmware.mab.eco_speed import GreenWaveRange
from ecu_firmware.mab.longitudinal import (
    LongCommand,
    LongConfig,
    LongInputs,
    LongState,
    longitudinal_step,
)
from ecu_firmware.mab.traffic_light import LightMessage
from plant.model import PlantOutputs, VehiclePlant
from plant.params import VehicleParams
from plant.road import RoadProfile

PLANT_STEP = 0.01
PERIOD = 0.1


@dataclass(frozen=True)
class FixedTimeSignal:
    """A stop line at ``station`` whose cycle is ``phases`` (state, seconds), repeated,
    starting ``offset`` seconds into the first phase at t = 0."""

    station: float
    phases: tuple[tuple[SignalState, float], ...]
    offset: float = 0.0
    intersection_id: int = 1

    def _position(self, t: float) -> tuple[int, float]:
        cycle = sum(d for _, d in self.phases)
        tau = (t + self.offset) % cycle
        for i, (_, duration) in enumerate(self.phases):
            if tau < duration:
                return i, duration - tau  # phase index, seconds left in it
            tau -= duration
        return len(self.phases) - 1, 0.0

    def state(self, t: float) -> SignalState:
        return self.phases[self._position(t)[0]][0]

    def spat(self, t: float, ego_station: float) -> list[MovementEvent]:
        """ENV_SPaT: the current state and the two that follow (perfect timing)."""
        index, left = self._position(t)
        distance = min(max(self.station - ego_station, 0.0), 3276.6)
        events, end = [], left
        for k in range(3):
            state, duration = self.phases[(index + k) % len(self.phases)]
            if k:
                end += duration
            events.append(
                MovementEvent(state, self.intersection_id, distance, end, end, end, age=0.0)
            )
        return events


@dataclass(frozen=True)
class Lead:
    """A lead at constant ``speed``, ``gap`` metres ahead of the ego's front at t = 0."""

    gap: float
    speed: float


@dataclass(frozen=True)
class World:
    speed: float  # ego initial speed, m/s
    desired_speed: float
    duration: float
    signals: tuple[FixedTimeSignal, ...] = ()  # in route order
    lead: Lead | None = None
    radar_range: float = 150.0
    # EPC --worst-case-decel: the lead forecast brakes to a stop at this rate (None: the
    # constant-speed prediction, what the EPC sends without V2V by default)
    worst_case_forecast: float | None = None
    # White noise on the lead's distance (m) and speed (m/s) as the MAB receives them, seeded:
    # the EPC's fused lead is a filtered radar track, not the truth.
    lead_noise: tuple[float, float] = (0.0, 0.0)
    noise_seed: int = 0

    def next_signal(self, station: float) -> FixedTimeSignal | None:
        """The first signal whose stop line the ego's front has not passed."""
        return next((s for s in self.signals if s.station > station), None)


@dataclass
class Run:
    t: list[float] = field(default_factory=list)
    station: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    traction: list[float] = field(default_factory=list)
    brake: list[float] = field(default_factory=list)
    gap: list[float] = field(default_factory=list)  # true gap, nan without a lead
    battery: list[float] = field(default_factory=list)  # kJ drawn since the start
    signal: list[int] = field(default_factory=list)  # true state of the next signal, -1: none
    commands: list[LongCommand] = field(default_factory=list)
    solve_times: list[float] = field(default_factory=list)  # thread CPU time, s
    red_light_inputs: int = 0  # MPC calls with a stop line
    traction_energy_kj: float = 0.0
    friction_energy_kj: float = 0.0
    battery_energy_kj: float = 0.0

    def array(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=float)


class _TimedSolver:
    def __init__(self, mpc: EcoAccMpc, run: Run) -> None:
        self.mpc, self.run = mpc, run

    def __call__(self, inp: MpcInput) -> MpcResult:
        started = time.thread_time()
        result = self.mpc.solve(inp)
        self.run.solve_times.append(time.thread_time() - started)
        self.run.red_light_inputs += inp.red_light is not None
        return result


def simulate(
    world: World,
    *,
    controller: str = "eco",
    mpc: EcoAccMpc | None = None,
    config: LongConfig | None = None,
    vehicle: VehicleParams | None = None,
    stop_at: float | None = None,
) -> Run:
    """Runs the loop for ``world.duration`` seconds (see the module docstring), or until
    the car's front passes the station ``stop_at``. ``vehicle``: the plant's parameters."""
    config = config or LongConfig()
    run = Run()
    solver = None
    if controller == "eco":
        mpc = mpc or EcoAccMpc(config.model)
        mpc.reset()
        solver = _TimedSolver(mpc, run)
    plant = VehiclePlant(
        vehicle or VehicleParams(),
        RoadProfile.flat(),
        initial_speed=world.speed,
        start_in_cruise=True,
    )
    state = LongState()
    command = LongCommand(0.0, 0.0, False, 0, 0, 0.0)
    pending: LongInputs | None = None  # what the MAB receives next period
    steps_per_period = round(PERIOD / PLANT_STEP)
    noise = np.random.default_rng(world.noise_seed)
    for k in range(round(world.duration / PLANT_STEP)):
        t = k * PLANT_STEP
        out = plant.outputs
        gap = np.nan
        if world.lead is not None:
            gap = world.lead.gap + world.lead.speed * t - out.station
        if k % steps_per_period == 0:
            if pending is not None:
                if solver is not None:
                    state, command = longitudinal_step(state, pending, t, solver, config)
                else:
                    state, command = baseline_step(state, pending, t, config, IdmParams())
            pending = _ecu_inputs(world, t, out, gap, noise)
            run.t.append(t)
            run.station.append(out.station)
            run.speed.append(out.vehicle_speed)
            run.traction.append(command.traction)
            run.brake.append(command.brake)
            run.gap.append(gap)
            run.battery.append(out.battery_energy_kj)
            ahead = world.next_signal(out.station)
            run.signal.append(int(ahead.state(t)) if ahead else -1)
            run.commands.append(command)
            if stop_at is not None and out.station >= stop_at:
                break
        plant.step(command.traction, command.brake, 0.0)
    out = plant.outputs
    run.traction_energy_kj = out.traction_energy_kj
    run.friction_energy_kj = out.brake_energy_kj
    run.battery_energy_kj = out.battery_energy_kj
    return run


def _ecu_inputs(
    world: World, t: float, out: PlantOutputs, gap: float, noise: np.random.Generator
) -> LongInputs:
    """What the MAB decodes, as the EPC would send it (radar-only lead, perfect SPaT)."""
    station, speed = out.station, out.vehicle_speed
    light, wave = None, GreenWaveRange()
    ahead = world.next_signal(station)
    if ahead is not None:
        events = ahead.spat(t, station)
        tl = traffic_light(
            events, speed=speed, desired_speed=world.desired_speed, params=SpatParams()
        )
        light = LightMessage(tl.valid, tl.distance, tl.red_start, tl.red_end)
        gw = green_wave(events, speed=speed, desired_speed=world.desired_speed, params=SpatParams())
        wave = GreenWaveRange(gw.min_speed, gw.max_speed)
    seen = world.lead is not None and 0.0 < gap < world.radar_range
    lead_speed = world.lead.speed if world.lead is not None and seen else 0.0
    if seen and any(world.lead_noise):
        gap += float(noise.normal(0.0, world.lead_noise[0]))
        lead_speed += float(noise.normal(0.0, world.lead_noise[1]))
    forecast = None
    if seen and world.worst_case_forecast is not None:
        times = FORECAST_SPACING * np.arange(FORECAST_POINTS)
        lead = LeadEstimate(True, gap, lead_speed, LeadSource.RADAR)
        forecast = forecast_speeds(lead, None, times, world.worst_case_forecast)
    return LongInputs(
        speed=speed,
        wheel_force=out.wheel_force,
        lead_message_fresh=True,
        lead_present=seen,
        lead_distance=gap if seen else world.radar_range,
        lead_speed=lead_speed,
        forecast=forecast,  # None: the constant-speed prediction
        forecast_spacing=FORECAST_SPACING,
        desired_speed=world.desired_speed,
        light=light,
        lead_radar_only=seen,
        green_wave=wave,
    )


def crossings_on_red(run: Run, world: World) -> list[float]:
    """Times at which the ego's front passed a stop line while its signal was red (red at
    either end of the 0.1 s sample interval of the crossing counts)."""
    station, t = run.array("station"), run.array("t")
    times = []
    for signal in world.signals:
        crossed = (station[:-1] < signal.station) & (station[1:] >= signal.station)
        for i in np.flatnonzero(crossed):
            if SignalState.RED in (signal.state(t[i]), signal.state(t[i + 1])):
                times.append(float(t[i + 1]))
    return times


def corridor(seed: int) -> tuple[FixedTimeSignal, ...]:
    """Eight fixed-time signals 200-450 m apart, 90 s cycles, random greens and offsets."""
    rng = np.random.default_rng(seed)
    stations = 100.0 + np.cumsum(rng.uniform(200.0, 450.0, 8))
    greens = rng.uniform(30.0, 55.0, 8)
    g, y, r = SignalState.GREEN, SignalState.YELLOW, SignalState.RED
    return tuple(
        FixedTimeSignal(
            float(s),
            ((g, float(gt)), (y, 4.0), (r, 86.0 - float(gt))),
            float(rng.uniform(0, 90)),
            i,
        )
        for i, (s, gt) in enumerate(zip(stations, greens, strict=True), start=1)
    )


def corridor_world(seed: int, speed_limit: float = 13.9) -> tuple[World, float]:
    """The corridor of ``seed`` entered at the speed limit, and the end station (100 m past
    the last stop line)."""
    signals = corridor(seed)
    return World(speed_limit, speed_limit, 600.0, signals), signals[-1].station + 100.0


@dataclass(frozen=True)
class Metrics:
    """What the issue compares, eco-ACC against baseline, from start to ``distance``."""

    distance: float  # m
    travel_time: float  # s
    energy_per_km: float  # kJ/km, net battery energy (auxiliary load included)
    stops: int  # times the speed fell below 0.5 m/s
    friction_share: float  # friction brake energy / traction energy
    red_violations: int
    min_gap_margin: float  # m, min(true gap - d_min(v)); nan without a lead
    coast_share: float  # share of the moving time with no traction and no braking request


def metrics(run: Run, world: World, end: float) -> Metrics:
    """The run's figures up to the first sample at or past ``end``."""
    station = run.array("station")
    if station[-1] < end:
        raise ValueError(f"the run ended at {station[-1]:.0f} m, before {end:.0f} m")
    i = int(np.argmax(station >= end))
    v = run.array("speed")[: i + 1]
    gap = run.array("gap")[: i + 1]
    margin = gap - (5.0 + 1.2 * v)
    moving = v[:-1] > 0.5
    coasting = (run.array("traction")[:i] == 0.0) & (run.array("brake")[:i] == 0.0)
    return Metrics(
        distance=float(station[i]),
        travel_time=float(run.t[i]),
        energy_per_km=float(run.battery[i]) / float(station[i]) * 1e3,
        stops=int(np.sum((v[1:] < 0.5) & (v[:-1] >= 0.5))),
        friction_share=run.friction_energy_kj / max(run.traction_energy_kj, 1e-9),
        red_violations=len(crossings_on_red(run, world)),
        min_gap_margin=float(np.nanmin(margin)) if np.isfinite(margin).any() else np.nan,
        coast_share=float(np.mean(coasting[moving])) if moving.any() else 0.0,
    )
