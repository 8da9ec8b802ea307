"""EPC: ENV_SPaT (J2735 MovementEvent list) → EPC_TrafficLight, pure, plus its CAN decode."""

from __future__ import annotations

import argparse
from typing import cast

import can
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from canloop.com.matrix import Matrix
from canloop.com.rx import Receiver
from canloop.com.tx import TxState
from ecu_firmware.epc import app as epc_app
from ecu_firmware.epc.spat import (
    NO_GREEN_WAVE,
    NO_GREEN_WAVE_LIMIT,
    NO_LIGHT,
    NO_LIGHT_DISTANCE,
    NO_RED,
    NO_SIGNAL_DISTANCE,
    RED_UNKNOWN_END,
    SPAT_TIME_UNKNOWN,
    GreenWave,
    MovementEvent,
    SignalState,
    SpatParams,
    TrafficLight,
    comfortable_stopping_distance,
    green_wave,
    traffic_light,
)
from ecu_firmware.mab import traffic_light as mab_light

P = SpatParams()
R, Y, G, D = SignalState.RED, SignalState.YELLOW, SignalState.GREEN, SignalState.DARK
UNKNOWN = SPAT_TIME_UNKNOWN


def event(
    state: SignalState,
    end: float,
    *,
    distance: float = 100.0,
    lo: float | None = None,
    hi: float | None = None,
    age: float = 0.0,
    intersection: int = 7,
) -> MovementEvent:
    """An event ending at ``end`` (likely), between ``lo`` and ``hi`` (default: exactly)."""
    return MovementEvent(
        state,
        intersection,
        distance,
        end if lo is None else lo,
        end if hi is None else hi,
        end,
        age=age,
    )


def light(events: list[MovementEvent], speed: float, desired: float | None = None) -> TrafficLight:
    return traffic_light(
        events, speed=speed, desired_speed=speed if desired is None else desired, params=P
    )


def cycle(first: SignalState, left: float, distance: float) -> list[MovementEvent]:
    """The current state with ``left`` seconds to go, then green 30 / yellow 4 / red 30."""
    order = {G: (G, Y, R), Y: (Y, R, G), R: (R, G, Y)}[first]
    duration = {G: 30.0, Y: 4.0, R: 30.0}
    events, end = [], left
    for k, state in enumerate(order):
        end += duration[state] if k else 0.0
        events.append(event(state, end, distance=distance))
    return events


# --- the rules --------------------------------------------------------------------------


def test_red_now_is_a_window_from_now_to_the_latest_end() -> None:
    out = light([event(R, 22.0, lo=20.0, hi=25.0), event(G, 50.0), event(Y, 54.0)], 10.0)
    assert out.valid and out.intersection_id == 7 and out.distance == 100.0
    assert (out.red_start, out.red_end) == (0.0, 25.0)


def test_yellow_now_counts_as_red_for_a_car_that_can_stop_comfortably() -> None:
    events = cycle(Y, 3.0, distance=100.0)  # 10 m/s: comfortable stop in ~22 m
    assert comfortable_stopping_distance(10.0, P) < 100.0
    out = light(events, 10.0)
    assert (out.red_start, out.red_end) == (0.0, 33.0)  # yellow and red merged


def test_yellow_now_too_close_to_stop_goes_if_it_clears_before_the_red() -> None:
    out = light(cycle(Y, 3.0, distance=20.0), 15.0)  # 45 m needed to stop, 1.3 s to the line
    assert out.valid and (out.red_start, out.red_end) == (NO_RED, NO_RED)


def test_yellow_now_too_close_but_too_slow_to_clear_is_told_to_stop() -> None:
    out = light(cycle(Y, 1.0, distance=40.0), 15.0)  # 2.7 s to the line, red in 1 s
    assert (out.red_start, out.red_end) == (0.0, 31.0)


def test_green_it_clears_before_the_yellow_is_a_go() -> None:
    out = light(cycle(G, 10.0, distance=100.0), 15.0)  # 6.7 s to the line
    assert (out.red_start, out.red_end) == (NO_RED, NO_RED)


def test_green_it_cannot_make_is_a_stop_window_from_the_yellow() -> None:
    # 200 m at 15 m/s: at the yellow onset (5 s) still 125 m out, room to stop: the eco-ACC
    # gets the window now and can coast towards it instead of meeting the yellow.
    out = light(cycle(G, 5.0, distance=200.0), 15.0)
    assert (out.red_start, out.red_end) == (5.0, 39.0)


def test_green_it_enters_in_the_yellow_too_close_to_stop_then_is_a_go() -> None:
    # Reaches the line 0.2 s after the yellow comes on, ~3 m from it at the onset: by the
    # yellow rule it will go then, so it goes now (no stop for a red it would never see).
    out = light(cycle(G, 6.0, distance=93.0), 15.0)
    assert (out.red_start, out.red_end) == (NO_RED, NO_RED)


def test_a_stopped_car_first_in_the_queue_goes_on_a_short_green() -> None:
    out = light(cycle(G, 4.0, distance=1.0), 0.0, desired=13.9)  # 1.4 s at 1 m/s²
    assert (out.red_start, out.red_end) == (NO_RED, NO_RED)


def test_unknown_red_end_is_beyond_any_horizon() -> None:
    out = light([event(R, UNKNOWN), event(G, UNKNOWN), event(Y, UNKNOWN)], 10.0)
    assert (out.red_start, out.red_end) == (0.0, RED_UNKNOWN_END)


def test_a_green_without_end_has_no_red() -> None:
    out = light([event(G, UNKNOWN), event(Y, UNKNOWN), event(R, UNKNOWN)], 0.0)
    assert out.valid and (out.red_start, out.red_end) == (NO_RED, NO_RED)


def test_after_the_last_known_state_a_red_may_come() -> None:
    events = [event(G, 8.0, distance=300.0), event(D, 0.0), event(D, 0.0)]
    out = light(events, 15.0)  # 20 s to the line: cannot clear in the known green
    assert (out.red_start, out.red_end) == (8.0, RED_UNKNOWN_END)


def test_a_yellow_at_the_end_of_the_list_is_followed_by_a_red_of_unknown_end() -> None:
    out = light([event(R, 5.0), event(G, 20.0), event(Y, 24.0)], 0.0)
    assert (out.red_start, out.red_end) == (0.0, 5.0)  # the first window only
    out = light([event(G, 3.0, distance=300.0), event(G, 6.0), event(Y, 10.0)], 15.0)
    assert (out.red_start, out.red_end) == (6.0, RED_UNKNOWN_END)


def test_likely_time_outside_min_max_falls_back_to_the_min() -> None:
    events = [event(G, 40.0, lo=6.0, hi=20.0, distance=300.0), event(Y, 24.0), event(R, 50.0)]
    assert light(events, 15.0).red_start == 6.0


def test_age_shortens_times_and_distance() -> None:
    events = [event(R, 20.0, age=0.3, distance=100.0), event(G, 50.0, age=0.3), event(Y, 54.0)]
    out = light(events, 10.0)
    assert out.red_end == pytest.approx(19.7)
    assert out.distance == pytest.approx(97.0)


@pytest.mark.parametrize(
    "events",
    [
        None,
        [],
        [event(D, 0.0), event(D, 0.0), event(D, 0.0)],
        [event(R, 5.0, distance=NO_SIGNAL_DISTANCE), event(G, 9.0), event(Y, 13.0)],
        [event(R, 5.0), event(G, 9.0, intersection=8), event(Y, 13.0)],  # mid switch-over
    ],
)
def test_missing_dark_or_inconsistent_spat_is_not_valid(events: list[MovementEvent]) -> None:
    assert light(events, 10.0) == NO_LIGHT


def test_without_ego_speed_nothing_is_decided() -> None:
    out = traffic_light(cycle(R, 5.0, 50.0), speed=None, desired_speed=10.0, params=P)
    assert out == NO_LIGHT


states = st.sampled_from(list(SignalState))
times = st.one_of(st.floats(0.0, 409.4), st.just(UNKNOWN))


@given(
    st.lists(st.tuples(states, times, times, times), min_size=3, max_size=3),
    st.floats(0.0, 3276.7),
    st.floats(0.0, 40.0),
    st.floats(0.0, 0.3),
)
# Found by this test in a make test: a red said to end (0 s) before the red ahead of it
# begins; the window then ended before it started.
@example([(SignalState.GREEN, 0.0, 409.5, 1.0), (SignalState.RED, 409.5, 409.5, 409.5),
          (SignalState.RED, 0.0, 0.0, 0.0)], 600.0, 0.7, 0.0023)  # fmt: skip
def test_output_always_fits_the_dbc_and_is_a_window(
    raw: list[tuple[SignalState, float, float, float]], distance: float, speed: float, age: float
) -> None:
    events = [MovementEvent(s, 3, distance, a, b, c, age=age) for s, a, b, c in raw]
    out = light(events, speed, desired=13.9)
    assert 0.0 <= out.distance <= NO_LIGHT_DISTANCE
    assert 0.0 <= out.red_start <= out.red_end <= NO_RED
    if out.valid:
        assert out.distance <= distance
        assert events[0].state != SignalState.DARK


# --- the contract and the CAN side -----------------------------------------------------------


def test_sentinels_are_the_dbc_limits(matrix: Matrix) -> None:
    spat = matrix.get("ENV_SPaT").ranges
    light_ranges = matrix.get("EPC_TrafficLight").ranges
    assert spat["DistanceToStopLine"][1] == pytest.approx(NO_SIGNAL_DISTANCE)
    for name in ("MinEndTime", "MaxEndTime", "LikelyTime"):
        assert spat[name][1] == pytest.approx(SPAT_TIME_UNKNOWN)
    assert light_ranges["RedStart"][1] == light_ranges["RedEnd"][1] == pytest.approx(NO_RED)
    assert light_ranges["Distance"][1] == pytest.approx(NO_LIGHT_DISTANCE)
    assert mab_light.NO_RED == NO_RED  # the MAB reads the same contract


def _frames(matrix: Matrix, events: list[MovementEvent]) -> list[can.Message]:
    tx = TxState([matrix.get("ENV_SPaT")])
    for index, e in enumerate(events):
        tx.update(
            "ENV_SPaT",
            {
                "SignalState": float(e.state),
                "IntersectionId": float(e.intersection_id),
                "DistanceToStopLine": e.distance,
                "MinEndTime": e.min_end,
                "MaxEndTime": e.max_end,
                "LikelyTime": e.likely_end,
            },
            index,
        )
    return tx.frames("ENV_SPaT")


def test_decode_then_compute_then_encode_through_the_dbc(matrix: Matrix) -> None:
    rx = Receiver(matrix, matrix.received_by("EPC"))
    for frame in _frames(matrix, cycle(R, 12.0, distance=80.0)):
        rx.feed(frame, now=10.0)
    events = epc_app.decode_spat(rx, 10.2, 3)
    assert events is not None and [e.state for e in events] == [R, G, Y]
    assert events[0].age == pytest.approx(0.2)
    inputs = epc_app.EpcInputs([], None, 0.0, 10.0, events)
    _, out = epc_app.compute(None, inputs, 10.2, epc_app.EpcConfig())
    assert out.light.valid and out.light.red_end == pytest.approx(11.8)
    signals = epc_app.encode(out, 8)["EPC_TrafficLight"]
    tx = TxState([matrix.get("EPC_TrafficLight")])
    tx.update("EPC_TrafficLight", signals)
    decoded = matrix.get("EPC_TrafficLight").decode(tx.frames("EPC_TrafficLight")[0].data)
    assert decoded["Valid"] == 1 and decoded["RedStart"] == 0.0
    assert decoded["RedEnd"] == pytest.approx(11.8, abs=0.01)
    assert decoded["Distance"] == pytest.approx(78.0, abs=0.1)  # 80 m less 0.2 s at 10 m/s
    assert decoded["IntersectionId"] == 7
    assert epc_app.decode_spat(rx, 10.0 + 0.31, 3) is None  # stale after 3 cycles


def test_a_missing_instance_means_no_spat(matrix: Matrix) -> None:
    rx = Receiver(matrix, matrix.received_by("EPC"))
    for frame in _frames(matrix, cycle(R, 12.0, distance=80.0))[:2]:
        rx.feed(frame, now=1.0)
    assert epc_app.decode_spat(rx, 1.0, 3) is None
    _, out = epc_app.compute(
        None, epc_app.EpcInputs([], None, 0.0, 10.0, None), 1.0, epc_app.EpcConfig()
    )
    assert out.light == NO_LIGHT


def test_desired_speed_defaults_to_the_speed_limit(matrix: Matrix) -> None:
    parser = argparse.ArgumentParser()
    epc_app.add_arguments(parser)
    urban = epc_app.from_arguments(matrix, parser.parse_args(["--speed-limit", "13.9"]))
    assert urban.config.desired_speed == urban.config.speed_limit == 13.9
    catchup = epc_app.from_arguments(matrix, parser.parse_args(["--desired-speed", "25"]))
    assert catchup.config.desired_speed == 25.0
    with pytest.raises(SystemExit, match="--speed-limit"):
        epc_app.from_arguments(matrix, parser.parse_args(["--speed-limit", "-1"]))


# --- green wave: EPC_RoutePlan.GreenWaveMin / GreenWaveMax --------------------------------


def wave(events: list[MovementEvent], speed: float, desired: float = 15.0) -> GreenWave:
    return green_wave(events, speed=speed, desired_speed=desired, params=P)


def test_a_red_ahead_gives_the_speed_that_arrives_after_it() -> None:
    # 300 m, red for 25 s, then 30 s of green: arrive 1 s (go margin) into the green.
    w = wave([event(R, 25.0, distance=300.0), event(G, 55.0), event(Y, 59.0)], 15.0)
    assert w.max_speed == pytest.approx(300.0 / 26.0)
    assert w.min_speed == pytest.approx(300.0 / 54.0)  # and 1 s before that green's yellow


def test_a_green_that_can_be_made_gives_the_pace_to_make_it_and_no_advisory() -> None:
    w = wave([event(G, 30.0, distance=300.0), event(Y, 34.0), event(R, 80.0)], 15.0)
    assert w.max_speed == NO_GREEN_WAVE_LIMIT
    assert w.min_speed == pytest.approx(300.0 / 29.0)


def test_only_the_yellow_reachable_keeps_the_pace_up_to_the_red() -> None:
    # at 15 m/s 300 m take 20 s: after the yellow onset (19.5 s - 1 s), before its red (23 s)
    w = wave([event(G, 19.5, distance=300.0), event(Y, 23.5), event(R, 70.0)], 15.0)
    assert w.max_speed == NO_GREEN_WAVE_LIMIT
    assert w.min_speed == pytest.approx(300.0 / 22.5)
    # the same during the yellow itself: no advisory to slow down in the dilemma zone
    w = wave([event(Y, 3.0, distance=30.0), event(R, 50.0), event(G, 90.0)], 15.0)
    assert w.min_speed == pytest.approx(30.0 / 2.0)
    assert w.max_speed == NO_GREEN_WAVE_LIMIT


def test_a_green_missed_at_v_des_points_to_the_next_one() -> None:
    w = wave([event(G, 5.0, distance=300.0), event(Y, 9.0), event(R, 40.0)], 15.0)
    assert w.max_speed == pytest.approx(300.0 / 41.0)
    assert w.min_speed == NO_GREEN_WAVE_LIMIT  # that green's end is not known yet


@pytest.mark.parametrize(
    "events",
    [
        None,
        [event(D, UNKNOWN), event(D, UNKNOWN), event(D, UNKNOWN)],
        [event(R, 10.0), event(G, 40.0, intersection=8), event(Y, 44.0)],
        [event(R, 10.0, distance=NO_SIGNAL_DISTANCE), event(G, 40.0), event(Y, 44.0)],
        [event(G, UNKNOWN), event(Y, UNKNOWN), event(R, UNKNOWN)],
    ],
)
def test_no_green_wave_without_usable_timing(events: list[MovementEvent] | None) -> None:
    assert green_wave(events, speed=15.0, desired_speed=15.0, params=P) == NO_GREEN_WAVE


def test_the_green_wave_is_sent_in_the_route_plan(matrix: Matrix) -> None:
    events = [event(R, 25.0, distance=300.0), event(G, 55.0), event(Y, 59.0)]
    inputs = epc_app.EpcInputs([], None, 0.0, 15.0, events)
    config = epc_app.EpcConfig(desired_speed=15.0, speed_limit=15.0)
    _track, out = epc_app.compute(None, inputs, 0.0, config)
    plan = cast("dict[str, float]", epc_app.encode(out, 8)["EPC_RoutePlan"])
    assert plan["GreenWaveMax"] == pytest.approx(300.0 / 26.0)
    assert plan["GreenWaveMin"] == pytest.approx(300.0 / 54.0)
    frame = matrix.get("EPC_RoutePlan").message.encode(plan)
    assert matrix.get("EPC_RoutePlan").decode(frame)["GreenWaveMax"] == pytest.approx(
        300.0 / 26.0, abs=0.01
    )
