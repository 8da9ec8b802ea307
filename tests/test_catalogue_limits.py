"""The ISO 15622 / ISO 22179 comfort limits and drivability measures (bench.catalogue.limits)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.catalogue.limits import (
    DECEL_LIMIT_HIGH_MPS2,
    DECEL_LIMIT_LOW_MPS2,
    JERK_LIMIT_HIGH_MPS3,
    JERK_LIMIT_LOW_MPS3,
    FloatArray,
    deceleration_check,
    deceleration_limit,
    jerk_check,
    jerk_limit,
    steady_time_gap,
    total_variation_per_second,
    traction_switches_per_minute,
    window_mean,
)

DT = 0.01


def _braking(v0: float, decel: float, duration: float) -> tuple[FloatArray, ...]:
    """t, v, a of constant braking from v0 (physically consistent: v = v0 - decel t)."""
    t = np.arange(0.0, duration + DT / 2, DT)
    return t, v0 - decel * t, np.full_like(t, -decel)


@pytest.mark.parametrize(
    ("speed", "decel", "jerk"),
    [
        (5.0, DECEL_LIMIT_LOW_MPS2, JERK_LIMIT_LOW_MPS3),
        (12.5, 0.5 * (DECEL_LIMIT_LOW_MPS2 + DECEL_LIMIT_HIGH_MPS2), 3.75),
        (20.0, DECEL_LIMIT_HIGH_MPS2, JERK_LIMIT_HIGH_MPS3),
        (30.0, DECEL_LIMIT_HIGH_MPS2, JERK_LIMIT_HIGH_MPS3),
    ],
)
def test_limits_interpolate_between_5_and_20_mps(speed: float, decel: float, jerk: float) -> None:
    assert deceleration_limit(speed) == pytest.approx(decel)
    assert jerk_limit(speed) == pytest.approx(jerk)
    assert isinstance(deceleration_limit(speed), float)


def test_limits_are_vectorised_and_clamped() -> None:
    speeds = np.array([0.0, 5.0, 12.5, 20.0, 30.0])
    np.testing.assert_allclose(deceleration_limit(speeds), [5.0, 5.0, 4.25, 3.5, 3.5])
    np.testing.assert_allclose(jerk_limit(speeds), [5.0, 5.0, 3.75, 2.5, 2.5])


def test_window_mean_of_a_constant_is_the_constant() -> None:
    t = np.cumsum(np.random.default_rng(1).uniform(0.001, 0.1, 300))
    np.testing.assert_array_equal(window_mean(t, np.full_like(t, 2.75), 2.0), 2.75)


def test_window_mean_of_a_ramp_matches_the_closed_form() -> None:
    # x = k t from t = 0: the mean over [max(0, t - W), t] is k t / 2 while t < W, then
    # k (t - W / 2). Trapezoids are exact on a linear signal, so only round-off remains.
    k, window = 3.0, 2.0
    t = np.linspace(0.0, 10.0, 1001)
    expected = np.where(t < window, k * t / 2.0, k * (t - window / 2.0))
    np.testing.assert_allclose(window_mean(t, k * t, window), expected, rtol=0, atol=1e-12)


def test_window_mean_is_exact_on_non_uniform_sampling() -> None:
    # A piecewise-linear signal on an irregular grid: the mean of its interpolant, checked
    # against a brute-force integral on a fine uniform grid of the same interpolant.
    rng = np.random.default_rng(7)
    t = np.concatenate(([0.0], np.cumsum(rng.uniform(0.005, 0.4, 120))))
    x = rng.normal(0.0, 2.0, t.size)
    window = 1.5
    means = window_mean(t, x, window)
    for i in (0, 3, 10, 40, 77, t.size - 1):
        start = max(t[0], t[i] - window)
        if t[i] == start:
            assert means[i] == x[i]
            continue
        fine = np.linspace(start, t[i], 200_001)
        brute = np.trapezoid(np.interp(fine, t, x), fine) / (t[i] - start)
        assert means[i] == pytest.approx(brute, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(
    steps=st.lists(st.floats(1e-3, 5.0), min_size=1, max_size=60),
    unit=st.lists(st.floats(0.0, 1.0), min_size=61, max_size=61),
    lo=st.floats(-1e3, 1e3),
    width=st.floats(0.0, 1e3),
    window=st.floats(0.01, 30.0),
)
def test_window_mean_of_a_bounded_signal_stays_in_its_bounds(
    steps: list[float], unit: list[float], lo: float, width: float, window: float
) -> None:
    # A mean of the interpolant of values in [lo, hi] lies in [lo, hi]; only round-off of
    # the running integrals may reach past the bounds, by a few ulps of the values' scale.
    hi = lo + width
    t = np.concatenate(([0.0], np.cumsum(steps)))
    x = lo + width * np.asarray(unit[: t.size])
    means = window_mean(t, x, window)
    slack = 1e-9 * max(1.0, abs(lo), abs(hi))
    assert np.all(means >= lo - slack)
    assert np.all(means <= hi + slack)


def test_window_mean_rejects_bad_series() -> None:
    with pytest.raises(ValueError, match="strictly increasing"):
        window_mean([0.0, 1.0, 1.0], [1.0, 2.0, 3.0], 1.0)
    with pytest.raises(ValueError, match="shape"):
        window_mean([0.0, 1.0], [1.0], 1.0)
    with pytest.raises(ValueError, match="window"):
        window_mean([0.0, 1.0], [1.0, 2.0], 0.0)


def test_constant_braking_at_3_passes_and_at_4_fails() -> None:
    # From 25 m/s for 1 s: the speed stays above 20 m/s, where the limit is 3.5 m/s².
    gentle = deceleration_check(*_braking(25.0, 3.0, 1.0))
    assert gentle.passed
    assert gentle.worst_ratio == pytest.approx(3.0 / 3.5)

    hard = deceleration_check(*_braking(25.0, 4.0, 1.0))
    assert not hard.passed
    assert hard.worst_ratio == pytest.approx(4.0 / 3.5)
    assert hard.worst_value == pytest.approx(4.0)
    assert hard.limit_at_worst == pytest.approx(3.5)


def test_a_one_second_pulse_of_6_averages_to_3_over_two_seconds() -> None:
    # 6 m/s² for 1 s in 4 s at 25 m/s: far past 3.5 as a sample, 3.0 over the 2 s window.
    t = np.arange(0.0, 4.0 + DT / 2, DT)
    a = np.where((t >= 1.0 - 1e-9) & (t < 2.0 - 1e-9), -6.0, 0.0)
    v = 25.0 + np.concatenate(([0.0], np.cumsum(0.5 * DT * (a[1:] + a[:-1]))))
    check = deceleration_check(t, v, a)
    assert check.passed
    assert check.worst_value == pytest.approx(3.0, abs=1e-9)
    # Its worst is where a window holds the whole pulse: from about its end to 1 s after.
    assert 2.0 - 2 * DT <= check.worst_time <= 3.0


def test_no_deceleration_gives_a_zero_ratio() -> None:
    t = np.arange(0.0, 3.0, DT)
    check = deceleration_check(t, np.full_like(t, 15.0), np.full_like(t, 0.5))
    assert check.passed
    assert check.worst_ratio == 0.0
    assert math.isnan(check.worst_time)


def _jerk_ramp(v0: float, jerk: float, duration: float) -> tuple[FloatArray, ...]:
    """a = -jerk t from rest in a: deceleration building at a constant rate."""
    t = np.arange(0.0, duration + DT / 2, DT)
    return t, v0 - 0.5 * jerk * t**2, -jerk * t


def test_a_jerk_of_3_fails_above_20_mps_and_passes_at_4_mps() -> None:
    fast = jerk_check(*_jerk_ramp(25.0, 3.0, 1.5))  # the speed stays above 20 m/s
    assert not fast.passed
    assert fast.worst_value == pytest.approx(3.0)
    assert fast.worst_ratio == pytest.approx(3.0 / 2.5)

    slow = jerk_check(*_jerk_ramp(4.0, 3.0, 1.0))  # below 5 m/s: the limit is 5 m/s³
    assert slow.passed
    assert slow.worst_ratio == pytest.approx(3.0 / 5.0)


def test_easing_off_the_brake_is_not_negative_jerk() -> None:
    t = np.arange(0.0, 2.0 + DT / 2, DT)
    assert jerk_check(t, np.full_like(t, 25.0), -4.0 + 2.0 * t).worst_ratio == 0.0


def test_traction_switches_are_counted_on_a_square_wave() -> None:
    # 600 N for 0.5 s, 0 N for 0.5 s: one traction-to-coast switch a second, 60 a minute.
    t = np.arange(0.0, 30.0, DT)
    square = np.where((t % 1.0) < 0.5 - 1e-9, 600.0, 0.0)
    assert traction_switches_per_minute(t, square) == pytest.approx(60.0, rel=0.02)
    # Only the window since 10 s: 20 s of it, 20 switches.
    assert traction_switches_per_minute(t, square, since=10.0) == pytest.approx(60.0, rel=0.02)
    # A wave between 100 N and 400 N never drops to the 50 N threshold ...
    assert traction_switches_per_minute(t, 100.0 + 0.5 * square) == 0.0
    # ... but does to one of 200 N.
    assert traction_switches_per_minute(t, 100.0 + 0.5 * square, threshold=200.0) > 0.0


def test_steady_time_gap_skips_the_settling_and_standstill() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    v = np.where(t < 15.0, 20.0, 0.5)
    gap = np.where(t < 5.0, 10.0, 36.0)  # 0.5 s while settling, 1.8 s after
    assert steady_time_gap(t, gap, v, settle_from=5.0) == pytest.approx(1.8)
    assert steady_time_gap(t, gap, v, settle_from=0.0) == pytest.approx(0.5)
    assert math.isnan(steady_time_gap(t, gap, v, settle_from=16.0))


def test_total_variation_per_second() -> None:
    t = np.arange(0.0, 10.0 + 0.05, 0.1)
    triangle = np.abs((t % 2.0) - 1.0)  # 1 unit down and 1 up every 2 s
    assert total_variation_per_second(t, triangle, since=0.0) == pytest.approx(1.0)
    assert total_variation_per_second(t, np.full_like(t, 3.0), since=2.0) == 0.0


def test_traction_switches_count_only_where_the_mask_holds() -> None:
    """In steady following only: drops between two masked samples, per masked minute."""
    t = np.arange(0.0, 60.0, 0.02)
    square = np.where(np.floor(t) % 2 == 0, 400.0, 0.0)  # a drop every 2 s
    steady = t < 30.0
    assert traction_switches_per_minute(t, square, where=steady) == pytest.approx(30.0, rel=0.05)
    assert math.isnan(traction_switches_per_minute(t, square, where=np.zeros_like(t, bool)))
    with pytest.raises(ValueError, match="where has shape"):
        traction_switches_per_minute(t, square, where=steady[:-1])


def test_a_request_dithering_about_the_coasting_line_is_one_switch_not_many() -> None:
    """Hysteresis: after a drop, the next counts only once the request has been 100 N above
    the 50 N line again. 30 <-> 64 N every 0.5 s is dither; one real drop before it is one."""
    t = np.arange(0.0, 60.0, 0.02)
    dither = np.where(np.floor(t * 2) % 2 == 0, 64.0, 30.0)
    assert traction_switches_per_minute(t, dither) == 0.0
    once = np.where(t < 10.0, 300.0, dither)
    assert traction_switches_per_minute(t, once) == pytest.approx(1.0, rel=0.02)
    # Without hysteresis every dip of the 50 s of dither was one: about 50 a minute.
    assert traction_switches_per_minute(t, once, rearm=0.0) == pytest.approx(50.0, abs=1.5)
    # A drop outside the mask (at 10.5 s) still ends the arming: the dither after it is not one.
    assert traction_switches_per_minute(t, once, where=t >= 11.0) == 0.0
