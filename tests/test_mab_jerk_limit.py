"""The MAB's negative-jerk limit: the onset of braking, and when it yields."""

from __future__ import annotations

import math

import pytest

from ecu_firmware.mab.jerk_limit import (
    JerkLimit,
    authority_at,
    closing_distance,
    emergency,
    jerk_at,
    limit_onset,
)

LIMIT = JerkLimit()
MASS = 1900.0


def test_the_calibration_blends_between_low_and_high_speed() -> None:
    assert jerk_at(0.0, LIMIT) == jerk_at(5.0, LIMIT) == 4.0
    assert jerk_at(20.0, LIMIT) == jerk_at(40.0, LIMIT) == 2.0
    assert jerk_at(12.5, LIMIT) == pytest.approx(3.0)
    assert authority_at(12.5, LIMIT) == pytest.approx(4.25)
    # Inside ISO 15622's envelope everywhere (2.5 to 5 m/s³, 3.5 to 5 m/s² for the authority).
    for v in (0.0, 5.0, 10.0, 20.0, 30.0):
        iso = 5.0 + (2.5 - 5.0) * min(max((v - 5.0) / 15.0, 0.0), 1.0)
        assert jerk_at(v, LIMIT) <= 0.8 * iso + 1e-12


def test_closing_distance_against_the_closed_forms() -> None:
    # Already at the authority: w² / 2A.
    assert closing_distance(10.0, 3.5, 2.0, 3.5) == pytest.approx(100.0 / 7.0)
    # From 0 at jerk j, cancelled inside the ramp: t = sqrt(2w/j), distance w t - j t³ / 6.
    t = math.sqrt(2 * 1.0 / 2.0)
    assert closing_distance(1.0, 0.0, 2.0, 3.5) == pytest.approx(1.0 * t - 2.0 * t**3 / 6)
    # A slower build-up needs more room; an opening gap needs none.
    assert closing_distance(15.0, 0.0, 1.0, 3.5) > closing_distance(15.0, 0.0, 4.0, 3.5)
    assert closing_distance(-2.0, 0.0, 2.0, 3.5) == 0.0


def test_closing_distance_is_continuous_where_the_ramp_ends() -> None:
    # The ramp from 0 to 3.5 at 2 m/s³ takes 1.75 s and cancels 3.0625 m/s.
    w = 0.5 * 2.0 * 1.75**2
    below, above = (
        closing_distance(w - 1e-6, 0.0, 2.0, 3.5),
        closing_distance(w + 1e-6, 0.0, 2.0, 3.5),
    )
    assert below == pytest.approx(above, abs=1e-4)


def test_the_limit_yields_when_a_limited_onset_cannot_stop_in_time() -> None:
    # A stopped car 145 m ahead at 19 m/s: 1.25 m/s² would do, the limit holds.
    assert not emergency(speed=19.0, closing=19.0, decel=0.0, room=145.0, limit=LIMIT)
    # The same at 50 m: 3.6 m/s² of constant braking would not, it yields.
    assert emergency(speed=19.0, closing=19.0, decel=0.0, room=50.0, limit=LIMIT)
    # Braking already hard enough at its authority: the room it needs is w²/2A.
    room = 19.0**2 / (2 * authority_at(19.0, LIMIT))
    assert not emergency(speed=19.0, closing=19.0, decel=5.0, room=room + 0.01, limit=LIMIT)


def test_braking_builds_up_at_the_limit_and_anything_else_goes_through() -> None:
    step = MASS * jerk_at(20.0, LIMIT) * 0.1  # 380 N per 100 ms at 20 m/s
    assert limit_onset(-7200.0, 0.0, 0.1, speed=20.0, mass=MASS, limit=LIMIT) == pytest.approx(
        -step
    )
    assert limit_onset(-7200.0, -1000.0, 0.1, speed=20.0, mass=MASS, limit=LIMIT) == pytest.approx(
        -1000.0 - step
    )
    # From traction: down to coasting at once, braking beyond it limited.
    assert limit_onset(0.0, 2500.0, 0.1, speed=20.0, mass=MASS, limit=LIMIT) == 0.0
    assert limit_onset(-3000.0, 2500.0, 0.1, speed=20.0, mass=MASS, limit=LIMIT) == pytest.approx(
        -step
    )
    # Less braking, more traction, a small step: unchanged.
    for force in (-500.0, 800.0, -1000.0 - step / 2):
        assert limit_onset(force, -1000.0, 0.1, speed=20.0, mass=MASS, limit=LIMIT) == force
    off = JerkLimit(jerk_low_speed=0.0, jerk_high_speed=0.0)
    assert limit_onset(-7200.0, 0.0, 0.1, speed=20.0, mass=MASS, limit=off) == -7200.0
