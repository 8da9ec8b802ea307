"""SUMO vehicles as the ego's sensors and the ground truth see them: pure geometry.

SUMO gives a vehicle's front-bumper position, its angle (degrees, 0 = north, clockwise) and
length. Along the eastbound route the face the ego sees is the one nearest the ego:
the rear of a vehicle driving east, the front of an oncoming one, the nearer end of a
crossing one. Lateral positions are relative to the ego lane's centre (left positive), the
frame of ``bench.env.sensors``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from bench.env.sensors import WorldObject
from bench.env.urban.route import EgoRoute

EASTBOUND_MIN = math.cos(math.radians(30.0))  # heading within 30° of east: same direction


@dataclass(frozen=True)
class Vehicle:
    id: str
    x: float  # m, front bumper
    y: float
    angle: float  # degrees, SUMO convention
    length: float  # m
    speed: float  # m/s
    # Derived once: the ENV asks each vehicle for them several times a step (radar, lead,
    # lane), for some twenty vehicles every 50 ms.
    east: float = field(init=False, repr=False, compare=False)  # cos of the heading to +x
    _rear: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a = math.radians(self.angle)
        sin_a = math.sin(a)
        object.__setattr__(self, "east", sin_a)
        rear = (self.x - self.length * sin_a, self.y - self.length * math.cos(a))
        object.__setattr__(self, "_rear", rear)

    def rear(self) -> tuple[float, float]:
        return self._rear


def world_object(v: Vehicle, route: EgoRoute) -> WorldObject:
    """The vehicle's face nearest an eastbound ego, as a radar target."""
    rx, ry = v.rear()
    x, y = (rx, ry) if rx <= v.x else (v.x, v.y)
    return WorldObject(route.station_of(x), y - route.lane_y, v.speed * v.east)


@dataclass(frozen=True)
class Lead:
    id: str
    gap: float  # m, lead's rear minus the ego's front (<= 0: collision)
    speed: float  # m/s along the route


def in_ego_lane(v: Vehicle, route: EgoRoute) -> bool:
    rear_y = v.rear()[1]
    return v.east >= EASTBOUND_MIN and abs(rear_y - route.lane_y) < route.lane_width / 2.0


def lead_vehicle(vehicles: Iterable[Vehicle], route: EgoRoute, ego_front: float) -> Lead | None:
    """The nearest eastbound vehicle in the ego lane whose front is ahead of the ego front."""
    best: Lead | None = None
    for v in vehicles:
        if not in_ego_lane(v, route):
            continue
        front = route.station_of(v.x)
        if front <= ego_front:
            continue
        gap = route.station_of(v.rear()[0]) - ego_front
        if best is None or gap < best.gap:
            best = Lead(v.id, gap, v.speed * v.east)
    return best
