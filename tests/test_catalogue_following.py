"""Car-following measures: when the lead manoeuvres, and the speed swing ratio."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.catalogue.following import first_manoeuvre, manoeuvring, speed_swing_ratio

T = np.arange(0.0, 60.0, 0.01)


def lead_oscillation(start: float = 20.0) -> np.ndarray:
    """22 m/s, down to 16 at 1 m/s² from ``start``, back up 12 s later."""
    down = np.clip(T - start, 0.0, 6.0)
    up = np.clip(T - start - 12.0, 0.0, 6.0)
    return 22.0 - down + up


def test_a_lead_changing_speed_manoeuvres_and_a_quantised_steady_one_does_not() -> None:
    lead = lead_oscillation()
    flagged = manoeuvring(T, lead)
    assert not flagged[T < 19.4].any() and flagged[(T > 20.6) & (T < 25.4)].all()
    assert not flagged[(T > 26.6) & (T < 31.4)].any()  # at 16 m/s between the ramps
    # A steady speed read through a 0.01 m/s quantisation with a sample's noise: steady.
    rng = np.random.default_rng(1)
    noisy = np.round(15.0 + rng.normal(0.0, 0.01, T.size), 2)
    assert not manoeuvring(T, noisy).any()
    assert manoeuvring(T, noisy + 0.5 * T).all()  # 0.5 m/s² everywhere


def test_the_first_manoeuvre_is_when_the_speed_leaves_its_start() -> None:
    assert first_manoeuvre(T, lead_oscillation(20.0)) == pytest.approx(20.1, abs=0.02)
    assert math.isnan(first_manoeuvre(T, np.full(T.size, 22.0)))
    assert math.isnan(first_manoeuvre([], []))


def test_the_swing_ratio_counts_from_the_lead_s_first_manoeuvre() -> None:
    lead = lead_oscillation()
    settling = np.where(T < 15.0, 22.0 + 0.9 * np.exp(-T / 4.0), 22.0)  # a start's transient
    follower = np.interp(T - 0.8, T, lead)  # the lead's speed 0.8 s later: no amplification
    assert speed_swing_ratio(T, np.where(T < 15.0, settling, follower), lead) == pytest.approx(
        1.0, abs=1e-9
    )
    dips = follower - 0.3 * np.exp(-(((T - 28.0) / 1.5) ** 2))  # undershoots 16 by 0.3 m/s
    assert speed_swing_ratio(T, dips, lead) == pytest.approx(6.3 / 6.0, abs=0.01)
    assert math.isnan(speed_swing_ratio(T, follower, np.full(T.size, 22.0)))


def test_signals_of_other_lengths_are_refused() -> None:
    with pytest.raises(ValueError, match="equal"):
        speed_swing_ratio(T, T[:-1], T)
