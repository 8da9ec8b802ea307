"""The eco-ACC's speed reference: eco cruise, green-wave advisory and pulse-and-glide (eco
only).

The MPC tracks ``v_des`` over a 10 s horizon (~140 m at 50 km/h), too short to see that a
red 300 m ahead ends before the car could get there, and its cost - speed tracking plus
braking, as the paper's - cannot express that steady cruising at light load is the costly
part of urban driving for an electric motor (see docs/eco_acc_mpc.md, "Energy"). Three rules
in front of the MPC change the speed it is asked to track; the MPC itself still owns
every constraint (gap, stop line, coasting set), so none of them can make it unsafe.

**Eco cruise** (:func:`eco_cruise`). On a signalized arterial the reds, not the cruise
speed, set the travel time, while the energy grows with the cruise speed: road load
(aero ~ v²), the kinetic energy every slowdown for a red or a lead puts through the motor
twice (regenerated, then spent again: ~20 % lost on the round trip), and the kinetic
energy still carried at the end. Tracking the speed limit, the eco-ACC reached every
other signal of the urban corridor at 17.9 m/s just in time to regenerate down to
1-8 m/s for its red (forensics of seeds 1-3: 760-830 kJ regenerated at the wheels, 85 kJ
of it lost on the way in; 330 of 1190 kJ battery energy in motor and gear losses; 260-290
kJ of kinetic energy at the route end). So at urban references (v_des <= ``max_reference``)
the reference is ``cruise_factor`` x v_des, raised to the green wave's minimum plus
``pace_margin`` whenever the green ahead needs that pace (a green the car would make at
v_des is still made). A DP over station, speed and time with the plant's own model and the
signal plan (no traffic: a lower bound) finds the least-energy drive to be an almost
steady 10-11 m/s that meets every green: 77 Wh/km at 1.1x the baseline's travel time,
82 Wh/km at the baseline's own. Measured (urban seeds 1-3, SUMO traffic, virtual time,
against the IDM baseline's 142.5 Wh/km at 228.9 s): tracking v_des 132.5 Wh/km at +0.6 %
travel time; a plain cap at 15 / 14 / 13 / 12 m/s 115.8 / 108.9 / 106.2 / 101.6 Wh/km at
+2.5 / +3.6 / +5.6 / +13.1 % (at 12 m/s a missed green: hence the pace rule); 0.6 v_des
with a pace margin of 1.2 / 2.4 / 3.6 m/s 91.8 / 94.0 / 96.2 Wh/km at +6.9 / +5.8 / +4.3 %
(2.4: 2.5 % friction share in seed 3, a late stop at a yellow). With 3.6: -32.4 % energy,
no stops, every criterion met; on tests/urban_sim.py's random corridors -42.6 % at +16 %
(seed 1's lost cycle, +32 %, was there tracking v_des too).

**Green wave** (:func:`green_wave_reference`). The EPC sends, from the SPaT, the range of
average speeds at which the car reaches the next stop line inside the green it can still
make (EPC_RoutePlan.GreenWaveMin / GreenWaveMax, see ``ecu_firmware/epc/spat.py``). A
maximum below v_des means the car would arrive at a red: the reference becomes that
maximum, and as the car coasts faster than it at first, the next SPaT lowers it, so the
approach is a long coast ending near the green instead of a stop at the line. It is
floored at ``min_advisory_speed``: for a long red the car coasts down to that early and
still stops at the line (the MPC's stop-line rows), rather than crawl towards it
(crawling saves little once regeneration returns most of a stop's energy); without the
floor - an earlier version dropped the advisory below it instead - the car coasted down
to it, then accelerated back to v_des at full force and still stopped at the red. A
minimum is the pace needed to make the green ahead: pulse and glide keeps its glides
above it, and is off when that leaves no room. The baseline ignores both.

**Pulse and glide** (:func:`pulse_and_glide`). The motor model's efficiency at the ~5 N·m
of a 50 km/h cruise is ~75 %, at the ~60 N·m of a 1 m/s² acceleration ~93 %, and coasting
draws nothing; a car that alternates short accelerations with glides covers the same
distance for less battery energy than one that cruises. On a free road (no lead within
``free_headway`` seconds, no stop line in the MPC's horizon, the green wave's minimum at
least ``band_min`` below the pulse end) at urban references
(``min_speed`` .. ``max_reference``), the reference the MPC gets alternates between a
*glide* (``v_ref - band``: the MPC's braking penalty makes that coasting) and a *pulse*
(``v_ref - top_margin + pulse_push``: the MPC accelerates briskly) with hysteresis: glide
until the speed has fallen to ``v_ref - band``, pulse until it reaches ``v_ref - top_margin``.
``top_margin`` covers the overshoot of the actuator lag, so the car stays at or below
v_ref (the speed limit in the urban case). At the highway speeds of the catch-up scenario
(v_des 25 m/s) it is off: that is the paper's problem (1), and a glide there loses ~0.2
m/s² for several hundred metres in traffic.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


@dataclass(frozen=True)
class EcoSpeedConfig:
    green_wave: bool = True
    min_advisory_speed: float = 5.0  # m/s: slower than this, stopping is the plan
    pulse_and_glide: bool = True
    band: float = 1.2  # m/s below the reference where a glide ends
    top_margin: float = 0.4  # m/s below the reference where a pulse ends
    pulse_push: float = 1.5  # m/s the MPC is asked for above the pulse end (a brisk pulse)
    band_min: float = 0.3  # m/s: the smallest band worth gliding in
    min_speed: float = 6.0  # m/s: no pulse-and-glide while starting or in a queue
    max_reference: float = 20.0  # m/s (72 km/h): urban references only
    free_headway: float = 4.0  # s: a lead closer than this in time keeps it off
    cruise_factor: float = 0.6  # of v_des: the eco cruise at urban references (1: off)
    # m/s above the green wave's minimum the eco cruise rises to when the green ahead needs
    # more than the cruise: three glide bands, so that gliding does not bring the car to
    # the line at the end of the green (one band: the urban corridor's lightest drive, but
    # on tests/urban_sim.py's corridors late "stop" decisions at the yellow braked with
    # friction, 7-9 % of the traction energy, and lost whole cycles)
    pace_margin: float = 3.6
    cloud_plan: bool = True  # track EPC_CloudPlan's speed when it is valid


class GlideMode(IntEnum):
    OFF = 0  # the MPC tracks the reference itself
    GLIDE = 1
    PULSE = 2


@dataclass(frozen=True)
class GreenWaveRange:
    """Decoded EPC_RoutePlan.GreenWaveMin / GreenWaveMax, m/s (0: no bound)."""

    min_speed: float = 0.0
    max_speed: float = 0.0


def eco_cruise(wave: GreenWaveRange | None, desired_speed: float, config: EcoSpeedConfig) -> float:
    """The eco cruise reference (see the module docstring): ``cruise_factor`` x v_des at urban
    references, raised to the green wave's minimum plus ``pace_margin`` when the green ahead
    needs that pace (so a green the car would make at v_des is still made), never above
    v_des."""
    if config.cruise_factor >= 1.0 or desired_speed > config.max_reference:
        return desired_speed
    cruise = config.cruise_factor * desired_speed
    if wave is not None and wave.min_speed > 0.0:
        cruise = max(cruise, wave.min_speed + config.pace_margin)
    return min(cruise, desired_speed)


def green_wave_reference(
    wave: GreenWaveRange | None, desired_speed: float, config: EcoSpeedConfig
) -> float:
    """The reference speed with the green-wave advisory (see the module docstring)."""
    if not config.green_wave or wave is None or wave.max_speed <= 0.0:
        return desired_speed
    return min(desired_speed, max(wave.max_speed, config.min_advisory_speed))


def pulse_and_glide(
    mode: GlideMode,
    *,
    speed: float,
    reference: float,
    free: bool,
    pace: float,
    config: EcoSpeedConfig,
) -> tuple[GlideMode, float]:
    """(next mode, the v_des the MPC gets) for this period (see the module docstring);
    ``pace``: the green wave's minimum average speed (0: none)."""
    low = max(reference - config.band, pace)
    high = reference - config.top_margin
    active = (
        config.pulse_and_glide
        and free
        and config.min_speed <= speed
        and reference <= config.max_reference
        and low >= config.min_speed
        and high - low >= config.band_min
    )
    if not active:
        return GlideMode.OFF, reference
    if mode == GlideMode.OFF:
        mode = GlideMode.PULSE if speed < low else GlideMode.GLIDE
    elif mode == GlideMode.GLIDE and speed <= low:
        mode = GlideMode.PULSE
    elif mode == GlideMode.PULSE and speed >= high:
        mode = GlideMode.GLIDE
    if mode == GlideMode.GLIDE:
        return mode, low
    return mode, high + config.pulse_push


def coast_limited(desired: float, speed: float, config: EcoSpeedConfig) -> float:
    """A reference at most ``band`` below the speed: a reference that drops by more (a new
    advisory, a lower v_des) is approached by coasting, one glide band at a time, not by
    the regenerative braking the MPC's speed tracking would buy for a large error (it
    braked at up to 8 kN, beyond what the motor regenerates, when the advisory for a
    signal 400 m ahead fell from 13.9 to 5.2 m/s at once). Stops and gaps are the MPC's
    constraints, so they still brake as hard as they need."""
    if not (config.green_wave or config.pulse_and_glide):
        return desired
    return max(desired, speed - config.band)
