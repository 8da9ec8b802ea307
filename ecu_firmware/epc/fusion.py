"""Lead-vehicle fusion: radar objects and the V2V forecast into one lead estimate.

Radar: the nearest *in-path* valid object (|range · sin(azimuth)| within the lane
half-width) is the lead candidate; ``Range = 150 m`` / ``Valid = 0`` means "no target" and
is never taken as a real one. A constant-velocity Kalman filter on x = [gap, lead speed]
(gap' = v_lead − v_ego, v_lead' = 0 + white acceleration noise) fuses radar range, radar
range rate (+ ego speed → lead speed) and the V2V lead speed (point 0 of its forecast).
Through a radar dropout the track is predicted; after ``track_hold`` without a radar hit it
is dropped.

What EPC_Lead carries (documented choice, as the paper's figure shows it): with a radar
track, the filtered gap and lead speed (Source radar, or fused when V2V is fresh too).
Without a radar track but with a fresh V2V message, the lead exists but is beyond radar
range: Distance = the radar range (150 m, a conservative lower bound of the true gap),
Speed = the V2V speed, Source v2v. With neither, Valid = 0 and Source none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum

import numpy as np

RADAR_RANGE = 150.0  # m; also the "no target" value


class LeadSource(IntEnum):
    """Values of EPC_Lead.Source (see the DBC value table)."""

    NONE = 0
    RADAR = 1
    V2V = 2
    FUSED = 3


@dataclass(frozen=True)
class RadarObject:
    range: float
    range_rate: float
    azimuth: float
    valid: bool


@dataclass(frozen=True)
class FusionParams:
    lane_half_width: float = 1.8  # m, in-path gate
    track_hold: float = 0.5  # s of radar dropout the track survives on prediction alone
    gate_sigma: float = 5.0  # Mahalanobis gate for associating a radar hit with the track
    accel_noise: float = 1.5  # m/s², lead acceleration white-noise intensity
    range_sigma: float = 0.3  # m
    range_rate_sigma: float = 0.2  # m/s
    v2v_speed_sigma: float = 0.1  # m/s


@dataclass(frozen=True)
class Track:
    mean: np.ndarray  # [gap m, lead speed m/s]
    cov: np.ndarray  # 2x2
    time: float  # of the last update
    last_radar: float  # time of the last radar hit


@dataclass(frozen=True)
class LeadEstimate:
    valid: bool
    distance: float
    speed: float
    source: LeadSource


NO_LEAD = LeadEstimate(False, RADAR_RANGE, 0.0, LeadSource.NONE)


def in_path_target(objects: list[RadarObject], params: FusionParams) -> RadarObject | None:
    """The nearest valid radar object inside the ego lane, or None."""
    best = None
    for obj in objects:
        if not obj.valid or obj.range >= RADAR_RANGE or obj.range <= 0.0:
            continue
        if abs(obj.range * math.sin(obj.azimuth)) > params.lane_half_width:
            continue
        if best is None or obj.range < best.range:
            best = obj
    return best


def _predict(track: Track, ego_speed: float, now: float, params: FusionParams) -> Track:
    dt = max(0.0, now - track.time)
    f = np.array([[1.0, dt], [0.0, 1.0]])
    mean = f @ track.mean + np.array([-ego_speed * dt, 0.0])
    q = params.accel_noise**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    return replace(track, mean=mean, cov=f @ track.cov @ f.T + q, time=now)


def _update(track: Track, z: np.ndarray, h: np.ndarray, r: np.ndarray) -> Track:
    innovation = z - h @ track.mean
    s = h @ track.cov @ h.T + r
    gain = track.cov @ h.T @ np.linalg.inv(s)
    mean = track.mean + gain @ innovation
    cov = (np.eye(2) - gain @ h) @ track.cov
    return replace(track, mean=mean, cov=0.5 * (cov + cov.T))


def fuse(
    track: Track | None,
    objects: list[RadarObject],
    v2v_speed: float | None,
    ego_speed: float,
    now: float,
    *,
    params: FusionParams,
) -> tuple[Track | None, LeadEstimate]:
    """One fusion step (pure): new track and the lead estimate to publish."""
    target = in_path_target(objects, params)
    radar_z = None
    if target is not None:
        radar_z = np.array([target.range, ego_speed + target.range_rate])
    radar_r = np.diag([params.range_sigma**2, params.range_rate_sigma**2])
    if track is not None:
        track = _predict(track, ego_speed, now, params)
        if radar_z is not None:
            s = track.cov + radar_r
            d = radar_z - track.mean
            if float(d @ np.linalg.solve(s, d)) > params.gate_sigma**2:
                # A hit far from the track is another object (cut-in, new lead): restart.
                track = None
    if radar_z is not None:
        if track is None:
            track = Track(radar_z, radar_r.copy(), now, now)
        else:
            track = replace(_update(track, radar_z, np.eye(2), radar_r), last_radar=now)
    if track is not None and now - track.last_radar > params.track_hold:
        track = None  # dropout too long: the radar has lost the lead
    if track is not None and v2v_speed is not None:
        h = np.array([[0.0, 1.0]])
        track = _update(track, np.array([v2v_speed]), h, np.array([[params.v2v_speed_sigma**2]]))
    if track is not None:
        gap = float(np.clip(track.mean[0], 0.0, 655.0))
        speed = float(max(0.0, track.mean[1]))
        source = LeadSource.FUSED if v2v_speed is not None else LeadSource.RADAR
        return track, LeadEstimate(True, gap, speed, source)
    if v2v_speed is not None:
        return None, LeadEstimate(True, RADAR_RANGE, max(0.0, v2v_speed), LeadSource.V2V)
    return None, NO_LEAD


def forecast_speeds(
    lead: LeadEstimate,
    v2v_forecast: np.ndarray | None,
    times: np.ndarray,
    worst_case_decel: float | None,
) -> np.ndarray | None:
    """Predicted lead speed at ``times`` (s from now), or None without a lead.

    A fresh V2V forecast is used as sent. Otherwise the prediction from the current
    estimate: constant speed, or — with ``worst_case_decel`` (m/s²) — the worst case the
    paper's urban experiment assumes: the front car brakes fully to a stop at once.
    """
    if not lead.valid:
        return None
    if v2v_forecast is not None:
        return np.asarray(v2v_forecast, dtype=float)
    if worst_case_decel is None:
        return np.full(len(times), lead.speed)
    return np.asarray(np.maximum(0.0, lead.speed - worst_case_decel * times), dtype=float)
