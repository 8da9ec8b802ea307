"""The urban corridor in SUMO (through libsumo), stepped in lockstep with the bench.

Start: build (cached), start SUMO on the built files with the seed, run ``warmup`` seconds
of traffic so the corridor is populated, then insert the ego at its start station; sim
time ``warmup`` is run time 0. :meth:`UrbanWorld.advance_to` then steps SUMO in whole
``SUMO_STEP`` steps up to ``warmup + run_time``.

The ego lives in SUMO but SUMO does not drive it: before every step it is placed where the
bus says it is (``moveToXY`` on its route, its speed set, speed checks and lane changes
off), so SUMO's vehicles see it and react. One-step delay: SUMO's drivers decide a step
from the positions at its start, so they react to the mirrored ego one step (0.05 s) late, like a
reaction time, and the pose the bus reported last is held for the steps between two
updates. Teleports are off (``--time-to-teleport -1``); collisions (contact, not a gap
below minGap) only warn, so SUMO never moves the ego itself; both are counted. At the end
of the route the ego leaves SUMO and :attr:`UrbanWorld.route_complete` is set.

libsumo runs one simulation per process: one world at a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import libsumo
import sumolib
from libsumo import constants as tc

from bench.env.sensors import EgoPose, WorldObject
from bench.env.urban import build
from bench.env.urban.config import (
    DEMAND_DURATION,
    SUMO_STEP,
    WARMUP,
    SignalSource,
    signal_timelines,
)
from bench.env.urban.corridor import CorridorError, load_corridor
from bench.env.urban.route import EGO_START_STATION, EgoRoute, read_ego_route
from bench.env.urban.signals import (
    EGO_GROUP,
    GROUPS,
    MovementEvent,
    SignalState,
    StopLine,
    crossed_on_red,
    movement_events,
    next_stop_line,
    sumo_state,
)
from bench.env.urban.traffic import Lead, Vehicle, in_ego_lane, lead_vehicle, world_object

EGO_ID = "ego"
EGO_LENGTH = 4.6  # m
STEP_TOLERANCE = 1e-6  # s: SUMO stays at the last whole step not after the target time
RADAR_RANGE = 150.0  # m
SENSOR_RANGE = 160.0  # m around the ego queried from SUMO (radar range plus margin)
ROUTE_END_MARGIN = 0.5  # m before the route end at which the route is complete
SUMO_STATE = {"G": SignalState.GREEN, "g": SignalState.GREEN, "y": SignalState.YELLOW}
_CONTEXT_VARS = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_LENGTH, tc.VAR_SPEED)


@dataclass(frozen=True)
class WorldConfig:
    seed: int = 1
    signals: SignalSource = field(default_factory=SignalSource)
    traffic_scale: float = 1.0
    corridor_dir: Path | None = None
    warmup: float = WARMUP


@dataclass(frozen=True)
class SignalAhead:
    stop_line: StopLine | None
    distance: float  # m from the ego front to the stop line (inf: none)
    events: list[MovementEvent]


class WorldInUseError(RuntimeError):
    pass


class UrbanWorld:
    _open = False  # libsumo: one simulation per process

    def __init__(self, config: WorldConfig) -> None:
        if UrbanWorld._open:
            raise WorldInUseError("a libsumo world is already running in this process")
        if config.warmup < SUMO_STEP:
            raise CorridorError(f"--warmup {config.warmup}: must be at least {SUMO_STEP} s")
        self.config = config
        self.corridor = load_corridor(config.corridor_dir)
        self.network = build.build_network(self.corridor)
        self.routes = build.build_routes(
            self.corridor,
            self.network,
            seed=config.seed,
            scale=config.traffic_scale,
            end=config.warmup + DEMAND_DURATION,
        )
        self.route: EgoRoute = read_ego_route(self.corridor, self.network.net)
        self.timelines = signal_timelines(
            self.corridor, config.signals, config.warmup + DEMAND_DURATION
        )
        self._replay = config.signals.events is not None
        net = sumolib.net.readNet(str(self.network.net)) if self._replay else None
        self._links = (
            {line.tls: build.tls_links(net, line.tls) for line in self.route.stop_lines}
            if net is not None
            else {}
        )
        self._intersection_of = {line.tls: line.intersection for line in self.route.stop_lines}
        self._shown: dict[str, str] = {}
        self.ego_station = EGO_START_STATION
        self.route_complete = False
        self._steps = 0  # simulation steps taken: what the vehicle cache is valid for
        self._vehicles: list[Vehicle] = []
        self._vehicles_step = -1
        self.red_light_violation: StopLine | None = None  # latched: the first one
        self.collision = False  # latched
        self.teleports = 0
        self.ego_lost = False  # the ego left SUMO before the route end (should not happen)
        self._start_sumo()
        UrbanWorld._open = True
        try:
            self._run_until(config.warmup - SUMO_STEP)
            self._insert_ego()
        except BaseException:
            self.close()
            raise

    # -- SUMO ------------------------------------------------------------------------------
    def _start_sumo(self) -> None:
        libsumo.start(
            [
                "sumo",
                "--net-file", str(self.network.net),
                "--additional-files", str(self.network.tls),
                "--route-files", str(self.routes.path),
                "--step-length", f"{SUMO_STEP}",
                "--seed", str(self.config.seed),
                "--time-to-teleport", "-1",
                "--collision.action", "warn",
                "--collision.mingap-factor", "0",  # a collision is contact, not < minGap
                "--no-step-log",
                "--no-warnings",
            ]
        )  # fmt: skip

    @property
    def sim_time(self) -> float:
        return float(libsumo.simulation.getTime())

    def _show_replayed_signals(self, t: float) -> None:
        for tls, links in self._links.items():
            lines = self.timelines[self._intersection_of[tls]]
            groups = {g: lines[g].state_at(t) for g in GROUPS}
            state = sumo_state(groups, links)
            if self._shown.get(tls) != state:
                libsumo.trafficlight.setRedYellowGreenState(tls, state)
                self._shown[tls] = state

    def _step(self) -> None:
        if self._replay:  # the state of the coming step, as SUMO's own programs do
            self._show_replayed_signals(self.sim_time)
        libsumo.simulationStep()
        self._steps += 1
        self.teleports += libsumo.simulation.getStartingTeleportNumber()
        if EGO_ID in libsumo.simulation.getCollidingVehiclesIDList():
            self.collision = True

    def _run_until(self, t: float) -> None:
        while self.sim_time + SUMO_STEP <= t + STEP_TOLERANCE:
            self._step()

    def _insert_ego(self) -> None:
        route = self.route
        libsumo.route.add("ego_route", list(route.edges))
        libsumo.vehicletype.copy(build.VEHICLE_TYPE["id"], "ego")
        libsumo.vehicletype.setLength("ego", EGO_LENGTH)
        libsumo.vehicletype.setColor("ego", (255, 0, 0, 255))
        # Keep the start clear: anything queued over the ego's start spot gives way.
        lane = f"{route.edges[0]}_{route.lane_index}"
        for vid in libsumo.lane.getLastStepVehicleIDs(lane):
            if libsumo.vehicle.getLanePosition(vid) < EGO_START_STATION + EGO_LENGTH + 10.0:
                libsumo.vehicle.remove(vid)
        libsumo.vehicle.add(
            EGO_ID,
            "ego_route",
            typeID="ego",
            depart="now",
            departLane=str(route.lane_index),
            departPos=f"{EGO_START_STATION:.2f}",  # the first lane starts at station 0
            departSpeed="0",
        )
        libsumo.vehicle.setSpeedMode(EGO_ID, 0)
        libsumo.vehicle.setLaneChangeMode(EGO_ID, 0)
        self._step()
        if EGO_ID not in libsumo.vehicle.getIDList():
            raise RuntimeError("SUMO did not insert the ego at the route start")
        libsumo.vehicle.subscribeContext(
            EGO_ID, tc.CMD_GET_VEHICLE_VARIABLE, SENSOR_RANGE, list(_CONTEXT_VARS)
        )

    def _place_ego(self, ego: EgoPose) -> None:
        # SUMO needs the whole car on the route: a pose nearer the start than a car length
        # (a plant started at station 0) puts it one car length in.
        station = min(max(ego.station, EGO_LENGTH), self.route.length)
        libsumo.vehicle.moveToXY(
            EGO_ID,
            "",
            -1,
            self.route.x_of(station),
            self.route.lane_y + ego.lateral,
            90.0 - math.degrees(ego.heading),
            keepRoute=1,
        )
        libsumo.vehicle.setSpeed(EGO_ID, max(0.0, ego.speed))

    def _signal_now(self, line: StopLine) -> SignalState:
        """The ego's signal at ``line`` during the coming step (the timeline is the truth
        SUMO shows and SPaT sends)."""
        return self.timelines[line.intersection][EGO_GROUP].state_at(self.sim_time)

    def shown_state(self, line: StopLine) -> SignalState:
        """What SUMO shows the ego at ``line`` (after a step to t: the state of the step
        that ended at t)."""
        state = libsumo.trafficlight.getRedYellowGreenState(line.tls)[line.link_index]
        return SUMO_STATE.get(state, SignalState.RED)

    # -- stepping --------------------------------------------------------------------------
    def advance_to(self, run_time: float, ego: EgoPose) -> None:
        """Step SUMO to the last whole step not after ``warmup + run_time``, the ego mirrored
        at ``ego`` (held for every step of this call)."""
        target = self.config.warmup + run_time
        while self.sim_time + SUMO_STEP <= target + STEP_TOLERANCE:
            if self.route_complete:
                self._step()
                continue
            previous, station = self.ego_station, ego.station
            # The ego moves from previous to station during the coming step.
            crossed = crossed_on_red(self.route.stop_lines, previous, station, self._signal_now)
            if crossed is not None and self.red_light_violation is None:
                self.red_light_violation = crossed
            self.ego_station = station
            if station >= self.route.length - ROUTE_END_MARGIN:
                self.route_complete = True
                if EGO_ID in libsumo.vehicle.getIDList():
                    libsumo.vehicle.unsubscribeContext(
                        EGO_ID, tc.CMD_GET_VEHICLE_VARIABLE, SENSOR_RANGE
                    )
                    libsumo.vehicle.remove(EGO_ID)
                self._step()
                continue
            self._place_ego(ego)
            self._step()
            if EGO_ID not in libsumo.vehicle.getIDList():
                self.ego_lost = True
                self.route_complete = True

    # -- queries ---------------------------------------------------------------------------
    def vehicles(self) -> list[Vehicle]:
        """SUMO's vehicles within ``SENSOR_RANGE`` of the ego (none once it has left).

        Read from SUMO once per simulation step (its subscription results change only
        then): the radar, the lead and the lane queries of one ENV step share them."""
        if self.route_complete:
            return []
        if self._vehicles_step == self._steps:
            return list(self._vehicles)
        found = []
        for vid, var in libsumo.vehicle.getContextSubscriptionResults(EGO_ID).items():
            if vid == EGO_ID:
                continue
            x, y = var[tc.VAR_POSITION]
            found.append(
                Vehicle(vid, x, y, var[tc.VAR_ANGLE], var[tc.VAR_LENGTH], var[tc.VAR_SPEED])
            )
        self._vehicles, self._vehicles_step = found, self._steps
        return list(found)

    def objects(self) -> list[WorldObject]:
        """Radar targets: every vehicle around the ego, its face nearest the ego."""
        return [world_object(v, self.route) for v in self.vehicles()]

    def in_lane_ahead(self, max_range: float = RADAR_RANGE) -> list[WorldObject]:
        """Vehicles ahead in the ego lane within ``max_range`` of the ego front, nearest first."""
        ahead = [
            world_object(v, self.route)
            for v in self.vehicles()
            if in_ego_lane(v, self.route) and self.route.station_of(v.x) > self.ego_station
        ]
        ahead = [o for o in ahead if o.station - self.ego_station <= max_range]
        return sorted(ahead, key=lambda o: o.station)

    def lead(self, ego_station: float | None = None) -> Lead | None:
        """The vehicle ahead in the ego lane; updates the latched collision flag."""
        station = self.ego_station if ego_station is None else ego_station
        lead = lead_vehicle(self.vehicles(), self.route, station)
        if lead is not None and lead.gap <= 0.0:
            self.collision = True
        return lead

    def signal_ahead(
        self, run_time: float, ego_station: float | None = None, count: int = 3
    ) -> SignalAhead:
        """Perfect SPaT of the next signal on the route at ``run_time``: ``count`` events."""
        station = self.ego_station if ego_station is None else ego_station
        line = next_stop_line(self.route.stop_lines, station)
        t = self.config.warmup + run_time
        if line is None:
            return SignalAhead(None, math.inf, [])
        events = movement_events(self.timelines[line.intersection][EGO_GROUP], t, count)
        return SignalAhead(line, line.station - station, events)

    def vehicle_count(self) -> int:
        return int(libsumo.vehicle.getIDCount())

    def close(self) -> None:
        if UrbanWorld._open:
            libsumo.close()
            UrbanWorld._open = False
