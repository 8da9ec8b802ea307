"""Comfort limits on the ego's automatic longitudinal control, judged on sampled time series.

The figures (ISO 15622:2018 "Adaptive cruise control systems", §6.2.3 "Following
capability" in its table of contents, and ISO 22179:2009, its full-speed-range companion):

* Automatic deceleration, averaged over 2 s, at most 3.5 m/s² at v >= 20 m/s and at most
  5.0 m/s² at v <= 5 m/s, linear in between (:func:`deceleration_limit`).
* Negative jerk (the rate at which automatic deceleration builds up), averaged over 1 s, at
  most 2.5 m/s³ at v >= 20 m/s and at most 5.0 m/s³ at v <= 5 m/s, linear in between
  (:func:`jerk_limit`).

Where they come from. The standards' text is not public, so the figures are taken from
public secondary sources, and none of them was checked against the standard itself:

* The jerk figures, 5.0 m/s³ below 5 m/s to 2.5 m/s³ above 20 m/s, as "ISO 15622 / 22179's
  negative jerk": sunnypilot's Hyundai longitudinal tuning notes,
  https://github.com/sunnypilot/opendbc/blob/master/opendbc/sunnypilot/car/hyundai/longitudinal/README.md
  (a secondary source; it does not say how the limit runs between 5 and 20 m/s).
* 3.5 m/s² as ISO 15622:2018's deceleration bound: openpilot's longitudinal controller,
  ``ACCEL_MIN_ISO = -3.5  # As per ISO 15622:2018 for all speeds`` in
  https://github.com/commaai/openpilot/blob/master/selfdrive/controls/lib/longcontrol.py
  (2021-era versions; later ones moved the constant). It is silent on speed dependence.
* Unconfirmed against the standard's text: 5.0 m/s² at low speed, the linear blends between
  5 and 20 m/s, and the 2 s / 1 s averaging windows. They are the figures this project was
  given as ISO 15622 §6.2 / ISO 22179; no public page found quotes them.
* The table of contents of ISO 15622:2018 (https://isostandard.asia/isostandard/484241) only
  confirms where the following requirements are (§6.2.3), not the figures.

The other criteria here are this project's drivability measures, not the standards': the
steady time gap, traction-to-coast switches per minute (in steady following the eco-ACC's
traction request today drops to ~0 N about once a second, which a driver feels as a surge)
and the total variation of a signal per second.

Every function is pure numpy over samples ``t`` (s, strictly increasing, not necessarily
uniform); averages are time-weighted over the piecewise-linear signal between samples
(trapezoidal, so exact for such a signal on any sampling), derivatives by
:func:`numpy.gradient` on ``t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import overload

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Speed breakpoints of both limits (m/s) and their values there.
LOW_SPEED_MPS = 5.0
HIGH_SPEED_MPS = 20.0
DECEL_LIMIT_LOW_MPS2 = 5.0
DECEL_LIMIT_HIGH_MPS2 = 3.5
JERK_LIMIT_LOW_MPS3 = 5.0
JERK_LIMIT_HIGH_MPS3 = 2.5
# Averaging windows: the limits bound sustained demands, not single-sample spikes.
DECEL_WINDOW_S = 2.0
JERK_WINDOW_S = 1.0
# Below this speed a time gap means nothing (gap / v blows up at standstill).
TIME_GAP_MIN_SPEED_MPS = 1.0


@dataclass(frozen=True)
class LimitCheck:
    """The worst moment of a signal against a speed-dependent limit.

    ``worst_ratio``: max over samples of measured / limit (0 if the ego never decelerated,
    or never built deceleration up); ``worst_time``, ``worst_value`` (the windowed measure)
    and ``limit_at_worst`` are at that sample (nan, 0 and nan when the ratio is 0).
    """

    worst_ratio: float
    worst_time: float
    worst_value: float
    limit_at_worst: float
    passed: bool = field(init=False)  # within the limit everywhere (a ratio of 1 passes)

    def __post_init__(self) -> None:
        # Derived, not given: a check cannot claim to pass with a ratio above 1.
        object.__setattr__(self, "passed", self.worst_ratio <= 1.0)


@overload
def deceleration_limit(v: float) -> float: ...
@overload
def deceleration_limit(v: FloatArray) -> FloatArray: ...


def deceleration_limit(v: float | FloatArray) -> float | FloatArray:
    """Largest allowed 2 s average automatic deceleration (m/s², positive) at speed v (m/s)."""
    return _speed_blend(v, DECEL_LIMIT_LOW_MPS2, DECEL_LIMIT_HIGH_MPS2)


@overload
def jerk_limit(v: float) -> float: ...
@overload
def jerk_limit(v: FloatArray) -> FloatArray: ...


def jerk_limit(v: float | FloatArray) -> float | FloatArray:
    """Largest allowed 1 s average negative jerk (m/s³, positive) at speed v (m/s)."""
    return _speed_blend(v, JERK_LIMIT_LOW_MPS3, JERK_LIMIT_HIGH_MPS3)


def _speed_blend(v: float | FloatArray, low: float, high: float) -> float | FloatArray:
    """``low`` at v <= 5 m/s, ``high`` at v >= 20 m/s, linear in between (np.interp clamps)."""
    value = np.interp(v, (LOW_SPEED_MPS, HIGH_SPEED_MPS), (low, high))
    if np.ndim(value) == 0:
        return float(value)
    return np.asarray(value, dtype=np.float64)


def window_mean(t: npt.ArrayLike, x: npt.ArrayLike, window: float) -> FloatArray:
    """The trailing moving average of x over ``window`` seconds at each sample.

    At sample i it is the mean of the piecewise-linear signal over [t_i - window, t_i]: the
    integral by the trapezoidal rule (exact for that signal, on any sampling) over the
    window's length. Samples less than one window after the start average over what
    exists, [t_0, t_i]; the first sample's mean is its own value.
    """
    times, values = _series(t, x)
    if not window > 0.0:
        raise ValueError(f"window must be > 0 s, got {window}")
    # Integrate about the signal's mid-range: the window's integral is a difference of two
    # running integrals, and centring keeps them small, so little is lost to cancellation
    # (and a constant signal averages to itself exactly).
    centre = 0.5 * (float(values.min()) + float(values.max()))
    centred = values - centre
    steps = np.diff(times)
    running = np.concatenate(([0.0], np.cumsum(0.5 * steps * (centred[1:] + centred[:-1]))))
    start = np.maximum(times - window, times[0])
    # The running integral at each window's start: the sample interval it falls in, plus
    # the trapezoid from that interval's left end to the start.
    left = np.clip(np.searchsorted(times, start, side="right") - 1, 0, times.size - 1)
    right = np.minimum(left + 1, times.size - 1)
    span = times[right] - times[left]
    into = start - times[left]
    fraction = np.divide(into, span, out=np.zeros_like(into), where=span > 0.0)
    at_start = centred[left] + fraction * (centred[right] - centred[left])
    running_at_start = running[left] + 0.5 * into * (centred[left] + at_start)
    length = times - start
    integral = running - running_at_start
    mean = np.divide(integral, length, out=centred.copy(), where=length > 0.0)
    return np.asarray(mean + centre, dtype=np.float64)


def deceleration_check(t: npt.ArrayLike, v: npt.ArrayLike, a: npt.ArrayLike) -> LimitCheck:
    """The 2 s average deceleration (-a) against :func:`deceleration_limit` at each sample's
    speed (acceleration a in m/s², speed v in m/s)."""
    times, accel = _series(t, a)
    speed = _same_length(times, v, "v")
    measured = window_mean(times, -accel, DECEL_WINDOW_S)
    return _worst(times, measured, deceleration_limit(speed))


def jerk_check(t: npt.ArrayLike, v: npt.ArrayLike, a: npt.ArrayLike) -> LimitCheck:
    """The 1 s average negative jerk, -(da/dt), against :func:`jerk_limit` at each sample's
    speed. Positive jerk (easing off the brake, pulling away) is not limited here."""
    times, accel = _series(t, a)
    speed = _same_length(times, v, "v")
    jerk = np.gradient(accel, times) if times.size > 1 else np.zeros_like(accel)
    measured = window_mean(times, -jerk, JERK_WINDOW_S)
    return _worst(times, measured, jerk_limit(speed))


def _worst(times: FloatArray, measured: FloatArray, limit: FloatArray) -> LimitCheck:
    ratio = measured / limit
    worst = int(np.argmax(ratio))
    if not ratio[worst] > 0.0:  # never decelerating (or never building deceleration up)
        return LimitCheck(0.0, math.nan, 0.0, math.nan)
    return LimitCheck(
        float(ratio[worst]), float(times[worst]), float(measured[worst]), float(limit[worst])
    )


def steady_time_gap(
    t: npt.ArrayLike, gap: npt.ArrayLike, v: npt.ArrayLike, settle_from: float
) -> float:
    """The smallest time gap, gap / v (s), over the samples at t >= ``settle_from`` at which
    the ego moves faster than 1 m/s; nan if there are none."""
    times, gaps = _series(t, gap)
    speed = _same_length(times, v, "v")
    use = (times >= settle_from) & (speed > TIME_GAP_MIN_SPEED_MPS)
    if not use.any():
        return math.nan
    return float(np.min(gaps[use] / speed[use]))


# Traction-to-coast switches in steady following: at most this many a minute (this project's
# drivability bound, not a standard's): a steady cruise holds its traction force, and one
# surge every 30 s is already more than a driver accepts from an ACC that follows a steady
# lead. The catch-up's eco-ACC switched about once a second (~60 a minute).
MAX_TRACTION_SWITCHES_PER_MIN = 2.0
SWITCH_REARM_N = 100.0  # N above the threshold before the next drop counts (hysteresis)


def traction_switches_per_minute(
    t: npt.ArrayLike,
    traction: npt.ArrayLike,
    *,
    threshold: float = 50.0,
    since: float = 0.0,
    where: npt.ArrayLike | None = None,
    rearm: float = SWITCH_REARM_N,
) -> float:
    """How often the traction request drops from above ``threshold`` (N) to at or below it
    (a traction-to-coast switch), per minute of the window t >= ``since``; with ``where``
    (a boolean per sample, e.g. steady following) only drops between two such samples
    count, per minute of the time between such pairs.

    A drop counts once the request has been at least ``rearm`` above the threshold since the
    last one (hysteresis, as any switch counter on a noisy signal has): a request that
    dithers between 30 and 64 N crosses the 50 N line twice without a switch anyone feels.

    A drivability measure: each drop is a surge the occupants feel, and in steady following
    a smooth controller holds a steady traction force instead. nan if the window is shorter
    than two samples (or ``where`` holds for no pair).
    """
    times, force = _window(t, traction, since)
    if times.size < 2:
        return math.nan
    keep = np.ones(times.size, dtype=bool)
    if where is not None:
        mask = np.asarray(where, dtype=bool)
        if mask.shape != np.shape(t):
            raise ValueError(f"where has shape {mask.shape}, t has {np.shape(t)}")
        keep = mask[np.asarray(t, dtype=np.float64) >= since]
    pair = keep[:-1] & keep[1:]
    duration = float(np.sum(np.diff(times)[pair]))
    if duration <= 0.0:
        return math.nan
    crossings = np.flatnonzero((force[:-1] > threshold) & (force[1:] <= threshold))
    # A crossing is a switch when a sample at or above threshold + rearm came after the last
    # switch (counted or outside the mask); the others are dither.
    armed_at = np.flatnonzero(force >= threshold + rearm)
    drops, last = 0, -1
    for k in crossings:
        if np.searchsorted(armed_at, last + 1) < np.searchsorted(armed_at, k + 1):
            drops += int(pair[k])
            last = int(k)
    return 60.0 * drops / duration


def total_variation_per_second(t: npt.ArrayLike, x: npt.ArrayLike, since: float) -> float:
    """The sum of |Δx| between consecutive samples at t >= ``since``, over the window's
    duration: how busy a signal is, in its units per second (nan if under two samples)."""
    times, values = _window(t, x, since)
    if times.size < 2:
        return math.nan
    return float(np.sum(np.abs(np.diff(values)))) / float(times[-1] - times[0])


def _window(t: npt.ArrayLike, x: npt.ArrayLike, since: float) -> tuple[FloatArray, FloatArray]:
    times, values = _series(t, x)
    keep = times >= since
    return times[keep], values[keep]


def _series(t: npt.ArrayLike, x: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``t`` and ``x`` as float arrays: one-dimensional, non-empty, finite, of one length,
    with ``t`` strictly increasing."""
    times = np.asarray(t, dtype=np.float64)
    if times.ndim != 1 or times.size == 0:
        raise ValueError(f"t must be a non-empty 1-D series, got shape {times.shape}")
    if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0.0):
        raise ValueError("t must be finite and strictly increasing")
    return times, _same_length(times, x, "x")


def _same_length(times: FloatArray, x: npt.ArrayLike, name: str) -> FloatArray:
    values = np.asarray(x, dtype=np.float64)
    if values.shape != times.shape:
        raise ValueError(f"{name} has shape {values.shape}, t has {times.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name} must be finite")
    return values
