"""The MAB's negative-jerk limit: how fast the eco-ACC may build up braking.

ISO 15622 / 22179 bound an ACC's negative jerk (its 1 s mean: 2.5 m/s³ at 20 m/s and
above, 5 m/s³ at 5 m/s and below). The MPC prices the force rate but cannot promise a bound:
when a stopped car comes into radar range at 20 m/s its plan stepped the brake request from
0 to -7.2 kN in one call, a 1 s mean negative jerk of 1.26 times the limit (catalogue case
``acc_approach_stopped``, issue 15). A production ACC shapes its request with a jerk
limiter inside the standard's envelope; so does this one. Its calibration is the ECU's own
(``JerkLimit``), 80 % of the standard's figures, so that the plant's force lag and a 100 ms
call never carry the 1 s mean over them. It limits the build-up of braking (the request
below zero), not a cut of traction to coasting (see :func:`limit_onset`).

The limit yields to collision avoidance: while braking that starts at the limit, ramps up at
it and holds the ACC's deceleration authority (3.5 m/s² at 20 m/s and above, 5 m/s² at
5 m/s and below, the ISO deceleration figures) could no longer cancel the closing speed
before ``d0`` of the gap, the command goes through unlimited. ISO 15622 bounds the ACC's
comfort braking, not what it does when that is not enough; such a case (the R157 lead
emergency, Euro NCAP CCR) is judged by its outcome.

Pure functions; the MAB applies :func:`limit_onset` to each MPC command
(:mod:`ecu_firmware.mab.longitudinal`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

LOW_SPEED = 5.0  # m/s: at and below, the low-speed figures
HIGH_SPEED = 20.0  # m/s: at and above, the high-speed figures


@dataclass(frozen=True)
class JerkLimit:
    """The ECU's calibration (0: no limit)."""

    jerk_low_speed: float = 4.0  # m/s³ at <= 5 m/s (80 % of ISO's 5)
    jerk_high_speed: float = 2.0  # m/s³ at >= 20 m/s (80 % of ISO's 2.5)
    decel_low_speed: float = 5.0  # m/s² of ACC authority at <= 5 m/s (ISO)
    decel_high_speed: float = 3.5  # m/s² at >= 20 m/s (ISO)

    @property
    def enabled(self) -> bool:
        return self.jerk_low_speed > 0.0 and self.jerk_high_speed > 0.0


def _blend(speed: float, low: float, high: float) -> float:
    share = min(max((speed - LOW_SPEED) / (HIGH_SPEED - LOW_SPEED), 0.0), 1.0)
    return low + (high - low) * share


def jerk_at(speed: float, limit: JerkLimit) -> float:
    return _blend(speed, limit.jerk_low_speed, limit.jerk_high_speed)


def authority_at(speed: float, limit: JerkLimit) -> float:
    return _blend(speed, limit.decel_low_speed, limit.decel_high_speed)


def closing_distance(closing: float, decel: float, jerk: float, authority: float) -> float:
    """Metres the gap shrinks while braking cancels a closing speed ``closing`` (m/s), the
    ego's deceleration starting at ``decel``, rising at ``jerk`` (m/s³) to ``authority`` and
    held there (m/s²), the lead (or stop line) holding its speed."""
    w, a = max(closing, 0.0), min(max(decel, 0.0), authority)
    if w == 0.0:
        return 0.0
    ramp = (authority - a) / jerk if jerk > 0.0 else 0.0
    gained = a * ramp + 0.5 * jerk * ramp * ramp  # closing speed the ramp takes away
    if gained >= w:
        # Cancelled during the ramp: solve a t + j t²/2 = w for t.
        t = (-a + math.sqrt(a * a + 2.0 * jerk * w)) / jerk if jerk > 0.0 else w / a
        return w * t - 0.5 * a * t * t - jerk * t**3 / 6.0
    covered = w * ramp - 0.5 * a * ramp * ramp - jerk * ramp**3 / 6.0
    rest = w - gained
    return covered + rest * rest / (2.0 * authority)


def emergency(*, speed: float, closing: float, decel: float, room: float, limit: JerkLimit) -> bool:
    """The limited onset could not cancel ``closing`` within ``room`` metres (the gap less
    d0): the limit yields."""
    needed = closing_distance(closing, decel, jerk_at(speed, limit), authority_at(speed, limit))
    return needed > room


def limit_onset(
    force: float, previous: float, elapsed: float, *, speed: float, mass: float, limit: JerkLimit
) -> float:
    """The total wheel force request (N, traction + brake) after the limit: braking builds
    up by at most ``mass * jerk * elapsed`` beyond ``previous`` (the last command), or
    beyond 0 when that was traction; it may rise, or fall to coasting, freely.

    Why a traction request may drop to 0 at once: that is coasting, whose deceleration is
    the road load's (under 0.3 m/s² below 30 m/s for this car), and limiting it made the
    eco-ACC hold traction it had decided to drop (urban seed 1: 96.1 Wh/km against 94.3
    without the limit, and 93.5 with it on braking only). The catalogue's ISO check judges
    the ego's whole negative jerk, traction cuts included."""
    if not limit.enabled or elapsed <= 0.0:
        return force
    return max(force, min(previous, 0.0) - mass * jerk_at(speed, limit) * elapsed)
