"""Car following, judged on sampled time series: when the lead manoeuvres, and whether the
ego amplifies the lead's speed changes (string stability).

These are this project's measures, not a standard's: ISO 15622 has no string-stability
figure. The swing ratio follows the usual definition of string stability as the follower's
speed oscillation no larger than its predecessor's (e.g. Ploeg et al., "Lp String
Stability of Cascaded Systems", IEEE TCST 2014, with the infinity norm of the speed
deviation). It is measured from the lead's first manoeuvre on: before it the ego may still
be settling onto its gap from the case's start, which the lead did not cause.

Pure numpy over samples ``t`` (s, strictly increasing).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MANOEUVRE_ACCEL = 0.3  # m/s²: a lead changing speed faster than this manoeuvres
SLOPE_WINDOW_S = 1.0  # s: its speed's slope over this window (speed signals are quantised)
DEPARTURE_MPS = 0.1  # m/s from its first speed: the lead's first manoeuvre has begun


def _series(t: npt.ArrayLike, x: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    times, values = np.asarray(t, dtype=np.float64), np.asarray(x, dtype=np.float64)
    if times.shape != values.shape or times.ndim != 1:
        raise ValueError(f"t has shape {times.shape}, the signal {values.shape}: want 1-D, equal")
    return times, values


def manoeuvring(
    t: npt.ArrayLike, speed: npt.ArrayLike, accel: float = MANOEUVRE_ACCEL
) -> BoolArray:
    """Per sample: the speed changes faster than ``accel`` (m/s²), as its slope over
    ``SLOPE_WINDOW_S`` centred on the sample (clipped at the ends)."""
    times, v = _series(t, speed)
    if times.size < 2:
        return np.zeros(times.size, dtype=bool)
    half = SLOPE_WINDOW_S / 2.0
    before = np.clip(times - half, times[0], times[-1])
    after = np.clip(times + half, times[0], times[-1])
    span = np.maximum(after - before, 1e-9)
    slope = (np.interp(after, times, v) - np.interp(before, times, v)) / span
    return np.asarray(np.abs(slope) >= accel, dtype=bool)


def first_manoeuvre(t: npt.ArrayLike, speed: npt.ArrayLike) -> float:
    """The first time the speed is more than ``DEPARTURE_MPS`` from its first sample (nan:
    it never is)."""
    times, v = _series(t, speed)
    if times.size == 0:
        return math.nan
    departed = np.abs(v - v[0]) > DEPARTURE_MPS
    return float(times[np.argmax(departed)]) if departed.any() else math.nan


def speed_swing_ratio(t: npt.ArrayLike, ego: npt.ArrayLike, lead: npt.ArrayLike) -> float:
    """The ego's speed swing (max - min) over the lead's, both from the lead's first
    manoeuvre on (nan: the lead never swings by more than 0.1 m/s)."""
    times, lead_v = _series(t, lead)
    _, ego_v = _series(times, ego)
    since = first_manoeuvre(times, lead_v)
    if math.isnan(since):
        return math.nan
    window = times >= since
    lead_swing = float(np.ptp(lead_v[window]))
    if lead_swing <= DEPARTURE_MPS:
        return math.nan
    return float(np.ptp(ego_v[window])) / lead_swing
