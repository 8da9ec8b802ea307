"""The EPC when its inputs fail: "unknown", never "nothing there" (ecu_firmware/epc/degraded.py)."""

from __future__ import annotations

import numpy as np

from canloop.com.matrix import Matrix
from canloop.com.rx import Receiver
from canloop.com.tx import TxState
from ecu_firmware.epc.app import EpcApp, EpcConfig
from ecu_firmware.epc.degraded import (
    LEAD_UNKNOWN,
    PASSED_MARGIN,
    hold_lost_signal,
    lead_or_unknown,
    plausible_speed,
    plausible_v2v,
    radar_plausible,
    radar_usable,
)
from ecu_firmware.epc.fusion import LeadEstimate, LeadSource, RadarObject
from ecu_firmware.epc.spat import NO_LIGHT, RED_UNKNOWN_END, TrafficLight

LEAD = LeadEstimate(True, 30.0, 20.0, LeadSource.RADAR)
GREEN_GO = TrafficLight(True, 80.0, 655.35, 655.35, 4)


def test_implausible_ego_speed_and_v2v_are_dropped() -> None:
    assert plausible_speed(15.0) == 15.0
    assert plausible_speed(-3.0) is None and plausible_speed(None) is None
    assert plausible_v2v(np.full(24, 400.0)) is None
    assert plausible_v2v(np.full(24, 20.0)) is not None


def test_lead_is_unknown_without_ego_speed_or_full_radar() -> None:
    objects = [RadarObject(30.0, 0.0, 0.0, True)] + [RadarObject(150.0, 0.0, 0.0, False)] * 5
    assert radar_usable(objects, 6)
    assert not radar_usable(objects[:5], 6)  # an instance timed out
    assert not radar_usable([RadarObject(30.0, 400.0, 0.0, True), *objects[1:]], 6)
    assert not radar_plausible([RadarObject(30.0, 400.0, 0.0, True)])
    assert radar_plausible([RadarObject(30.0, 400.0, 0.0, False)])  # no target: any value
    assert lead_or_unknown(LEAD, ego_ok=True, radar_ok=True) == LEAD
    unknown = lead_or_unknown(LEAD, ego_ok=False, radar_ok=True)
    assert unknown == LEAD_UNKNOWN and unknown.valid and unknown.source == LeadSource.NONE
    assert lead_or_unknown(LEAD, ego_ok=True, radar_ok=False) == LEAD_UNKNOWN


def steps(
    lights: list[TrafficLight | None], speed: float = 10.0, dt: float = 0.1
) -> list[TrafficLight]:
    """``None`` = SPaT stale (the SPaT rule then gives NO_LIGHT)."""
    memory, out = None, []
    for k, light in enumerate(lights):
        memory, sent = hold_lost_signal(
            memory, light or NO_LIGHT, spat_fresh=light is not None, speed=speed, now=k * dt
        )
        out.append(sent)
    return out


def test_lost_spat_with_a_signal_ahead_is_red_at_the_remembered_line() -> None:
    sent = steps([GREEN_GO, None, None, None])
    assert sent[0] == GREEN_GO
    for k, light in enumerate(sent[1:], start=1):
        assert light.valid and light.red_start == 0.0 and light.red_end == RED_UNKNOWN_END
        assert abs(light.distance - (80.0 - 10.0 * 0.1 * k)) < 1e-9  # dead reckoning


def test_a_stop_line_cannot_vanish_before_it_is_passed() -> None:
    assert steps([GREEN_GO, NO_LIGHT])[1].red_start == 0.0  # "no signal" 79 m before it
    farther = TrafficLight(True, 200.0, 655.35, 655.35, 4)
    assert steps([GREEN_GO, farther])[1].red_start == 0.0
    closer = TrafficLight(True, 40.0, 3.0, 20.0, 5)
    assert steps([GREEN_GO, closer])[1] == closer  # the cautious direction: believed


def test_the_worst_case_ends_when_spat_returns_or_the_line_is_passed() -> None:
    assert steps([GREEN_GO, None, GREEN_GO])[2] == GREEN_GO
    near = TrafficLight(True, PASSED_MARGIN - 1.0, 655.35, 655.35, 4)
    after = steps([near, NO_LIGHT, NO_LIGHT])
    assert after[1:] == [NO_LIGHT, NO_LIGHT]  # switched to "no signal" right at the line
    waiting = steps([TrafficLight(True, 3.0, 0.0, 30.0, 4), None, None], speed=0.0)
    assert all(light.red_start == 0.0 for light in waiting[1:])  # stopped at it: waits


def test_no_signal_on_the_road_stays_no_signal() -> None:
    assert steps([NO_LIGHT, None, NO_LIGHT]) == [NO_LIGHT] * 3


def test_the_epc_node_says_unknown_when_its_radar_is_gone(matrix: Matrix) -> None:
    app = EpcApp(matrix, EpcConfig())
    rx = Receiver(matrix, matrix.received_by("EPC"))
    tx = TxState(matrix.sent_by(["PLANT", "ENV"]))
    tx.update("PLANT_VehicleState", {"VehicleSpeed": 20.0})
    for index in range(6):
        target = {"Range": 30.0, "Valid": 1.0} if index == 0 else {"Range": 150.0, "Valid": 0.0}
        tx.update("ENV_RadarObject", {**target, "RangeRate": 0.0}, index)
    for name in ("PLANT_VehicleState", "ENV_RadarObject"):
        for frame in tx.frames(name):
            rx.feed(frame, 0.0)
    seen = app.step(0.0, rx)["EPC_Lead"]
    assert seen["Valid"] == 1.0 and seen["Source"] == float(LeadSource.RADAR)
    for frame in tx.frames("PLANT_VehicleState"):
        rx.feed(frame, 0.2)
    blind = app.step(0.2, rx)["EPC_Lead"]  # radar timed out (150 ms), ego speed fresh
    assert blind["Valid"] == 1.0 and blind["Source"] == float(LeadSource.NONE)
    assert blind["Distance"] == 0.0
    assert app.diagnostic_checks(0.2) == {}  # radar gone: its timeout DTC says so, not this


def test_the_epc_reports_an_implausible_radar_to_its_fault_memory(matrix: Matrix) -> None:
    """plausibility:radar (dbc/diag/epc.toml): failed while a valid radar object moves faster
    than a car can, passed while every instance is fresh and plausible."""
    app = EpcApp(matrix, EpcConfig())
    rx = Receiver(matrix, matrix.received_by("EPC"))
    tx = TxState(matrix.sent_by(["PLANT", "ENV"]))
    tx.update("PLANT_VehicleState", {"VehicleSpeed": 20.0})
    assert app.diagnostic_checks(0.0) == {}  # not stepped yet: untested
    for t, rate in ((0.0, 0.0), (0.05, -400.0), (0.1, -2.0)):
        for index in range(6):
            valid = index == 0
            signals = {"Range": 30.0 if valid else 150.0, "Valid": float(valid)}
            tx.update("ENV_RadarObject", {**signals, "RangeRate": rate if valid else 0.0}, index)
        for name in ("PLANT_VehicleState", "ENV_RadarObject"):
            for frame in tx.frames(name):
                rx.feed(frame, t)
        app.step(t, rx)
        assert app.diagnostic_checks(t) == {"plausibility:radar": rate == -400.0}, t
