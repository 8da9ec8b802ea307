"""The driver's set speed in the EPC's route plan (ecu_firmware/epc/driver.py): it caps the
configured desired speed while the ACC is on and ENV_DriverInput is fresh and intact;
missing, stale, corrupted or off, the route plan is the configured one, as before."""

from __future__ import annotations

import can
import pytest

from canloop.com.matrix import Matrix
from canloop.com.rx import Receiver
from canloop.com.tx import TxState
from ecu_firmware.epc.app import EpcApp, EpcConfig, EpcInputs, compute
from ecu_firmware.epc.driver import DriverInput, capped_desired_speed, decode_driver_input


@pytest.mark.parametrize(
    ("driver", "expected"),
    [
        (None, 25.0),
        (DriverInput(20.0, True), 20.0),
        (DriverInput(30.0, True), 25.0),  # the route plan (speed limit) still caps it
        (DriverInput(20.0, False), 25.0),
        (DriverInput(0.0, True), 0.0),
    ],
)
def test_the_set_speed_caps_the_route_plan_only_while_the_acc_is_on(
    driver: DriverInput | None, expected: float
) -> None:
    assert capped_desired_speed(25.0, driver) == expected


def test_compute_sends_the_capped_desired_speed() -> None:
    config = EpcConfig(desired_speed=25.0, speed_limit=27.8)
    inputs = EpcInputs([], None, 0.0, 20.0, None, DriverInput(18.0, True))
    assert compute(None, inputs, 0.0, config)[1].desired_speed == 18.0
    without_ego = EpcInputs([], None, 0.0, None, None, DriverInput(18.0, True))
    assert compute(None, without_ego, 0.0, config)[1].desired_speed == 18.0
    assert compute(None, EpcInputs([], None, 0.0, 20.0), 0.0, config)[1].desired_speed == 25.0


def _driver_frame(tx: TxState, set_speed: float, enabled: bool) -> can.Message:
    tx.update("ENV_DriverInput", {"SetSpeed": set_speed, "AccEnabled": float(enabled)})
    (frame,) = tx.frames("ENV_DriverInput")
    return frame


def test_decoding_needs_a_fresh_intact_frame(matrix: Matrix) -> None:
    rx = Receiver(matrix, matrix.received_by("EPC"))
    tx = TxState([matrix.get("ENV_DriverInput")])
    assert decode_driver_input(rx, 0.0) is None  # never received
    rx.feed(_driver_frame(tx, 22.5, True), 0.0)
    assert decode_driver_input(rx, 0.05) == DriverInput(22.5, True)
    assert decode_driver_input(rx, 0.35) is None  # 3 cycles of 100 ms: timed out
    corrupted = _driver_frame(tx, 10.0, True)
    corrupted.data[0] ^= 0x01  # the CRC no longer matches: COM rejects it
    assert rx.feed(corrupted, 0.4) is None and rx.failures["ENV_DriverInput", "crc"] == 1
    assert decode_driver_input(rx, 0.4) is None


def test_the_epc_node_follows_the_driver_and_falls_back_on_a_timeout(matrix: Matrix) -> None:
    app = EpcApp(matrix, EpcConfig(desired_speed=25.0, speed_limit=27.8))
    rx = Receiver(matrix, matrix.received_by("EPC"))
    tx = TxState(matrix.sent_by(["PLANT", "ENV"]))
    tx.update("PLANT_VehicleState", {"VehicleSpeed": 20.0})

    def step(now: float, driver: tuple[float, bool] | None) -> float:
        for frame in tx.frames("PLANT_VehicleState"):
            rx.feed(frame, now)
        if driver is not None:
            rx.feed(_driver_frame(tx, *driver), now)
        return float(app.step(now, rx)["EPC_RoutePlan"]["DesiredSpeed"])  # type: ignore[arg-type]

    assert step(0.0, (0.0, False)) == 25.0  # what the catch-up's and urban ENVs send
    assert step(0.1, (15.0, True)) == 15.0
    assert step(0.2, (15.0, False)) == 25.0
    assert step(0.3, (15.0, True)) == 15.0
    assert step(0.5, None) == 15.0  # within its 300 ms timeout
    assert step(0.7, None) == 25.0  # timed out: the configured route plan again
