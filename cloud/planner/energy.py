"""The planner's own energy model: battery energy of one station step, from the vehicle
parameters a request carries (never the plant's).

A point-mass longitudinal model, as planners use: the traction force of a step from ``v0`` to
``v1`` over ``ds`` metres at a constant acceleration, with road load (rolling resistance and
aerodynamic drag) at the step's mean speed squared, and grade. Positive wheel work is drawn
from the battery through the drive efficiency; negative wheel work is regenerated through
the regeneration efficiency up to the regeneration force limit, and the rest goes to the
friction brakes (lost). Auxiliary power draws ``aux_power`` for the step's duration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

GRAVITY = 9.81  # m/s²
AIR_DENSITY = 1.2  # kg/m³


@dataclass(frozen=True)
class Vehicle:
    """What the planner is told of the car (an ID.3-class EV by default: public figures)."""

    mass: float = 1900.0  # kg, with driver
    drag_area: float = 0.64  # m², c_d x A (0.267 x 2.36 m² published for the ID.3)
    rolling: float = 0.010  # rolling resistance coefficient
    drive_efficiency: float = 0.85  # battery to wheel
    regen_efficiency: float = 0.70  # wheel to battery
    max_regen_force: float = 4000.0  # N at the wheels; beyond it the friction brakes work
    aux_power: float = 300.0  # W
    max_accel: float = 2.0  # m/s², comfort
    max_decel: float = 3.0  # m/s², comfort

    def check(self) -> None:
        """Raise ValueError naming the first implausible field."""
        for name in ("mass", "drag_area", "drive_efficiency", "regen_efficiency",
                     "max_accel", "max_decel"):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"vehicle.{name} must be > 0, not {getattr(self, name)!r}")
        for name in ("rolling", "max_regen_force", "aux_power"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"vehicle.{name} must be >= 0, not {getattr(self, name)!r}")
        if self.drive_efficiency > 1 or self.regen_efficiency > 1:
            raise ValueError("vehicle efficiencies must be at most 1")


def step_energy(
    vehicle: Vehicle,
    v0: NDArray[np.float64] | float,
    v1: NDArray[np.float64] | float,
    ds: float,
    grade: float,
) -> NDArray[np.float64]:
    """Battery energy (J, negative when regenerated) of going ``ds`` m from ``v0`` to ``v1``
    m/s on ``grade`` (rise over run); inf where the step is impossible (both speeds 0:
    the car cannot move ``ds``) or beyond the acceleration limits."""
    v0 = np.asarray(v0, dtype=float)
    v1 = np.asarray(v1, dtype=float)
    accel = (v1 * v1 - v0 * v0) / (2.0 * ds)
    mean_sq = (v0 * v0 + v0 * v1 + v1 * v1) / 3.0  # mean of v² over a constant-accel step
    force = (
        vehicle.mass * accel
        + vehicle.mass
        * GRAVITY
        * (vehicle.rolling * np.cos(np.arctan(grade)) + np.sin(np.arctan(grade)))
        + 0.5 * AIR_DENSITY * vehicle.drag_area * mean_sq
    )
    regen_force = np.maximum(force, -vehicle.max_regen_force)
    wheel = np.where(
        force >= 0.0, force / vehicle.drive_efficiency, regen_force * vehicle.regen_efficiency
    )
    duration = step_time(v0, v1, ds)
    energy = wheel * ds + vehicle.aux_power * duration
    feasible = (accel <= vehicle.max_accel + 1e-9) & (accel >= -vehicle.max_decel - 1e-9)
    return np.where(feasible & np.isfinite(duration), energy, np.inf)


def step_time(
    v0: NDArray[np.float64] | float, v1: NDArray[np.float64] | float, ds: float
) -> NDArray[np.float64]:
    """Seconds to go ``ds`` m at a constant acceleration from ``v0`` to ``v1`` (inf: both 0)."""
    total = np.asarray(v0, dtype=float) + np.asarray(v1, dtype=float)
    with np.errstate(divide="ignore"):
        return np.where(total > 0.0, 2.0 * ds / np.where(total > 0.0, total, 1.0), np.inf)
