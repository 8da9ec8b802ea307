"""The driver's ACC controls (ENV_DriverInput) in the route plan.

The EPC's route plan has a configured desired speed (the route's, by default the speed
limit). The driver's set speed caps it while the driver has the ACC on; without a valid
ENV_DriverInput (never received, timed out, or failing its E2E checks, which COM rejects)
or with AccEnabled 0 the route plan is the configured one, as before the message existed.
"""

from __future__ import annotations

from dataclasses import dataclass

from canloop.com.rx import Receiver

MESSAGE = "ENV_DriverInput"


@dataclass(frozen=True)
class DriverInput:
    set_speed: float  # m/s
    acc_enabled: bool


def decode_driver_input(rx: Receiver, now: float) -> DriverInput | None:
    """The driver's controls if ENV_DriverInput is fresh, else None."""
    snap = rx.latest(MESSAGE)
    if snap is None or not rx.valid(MESSAGE, now):
        return None
    return DriverInput(snap.signals["SetSpeed"], snap.signals["AccEnabled"] >= 0.5)


def capped_desired_speed(configured: float, driver: DriverInput | None) -> float:
    """The route plan's desired speed: min(configured, SetSpeed) while the driver has the
    ACC on, the configured one when the input is missing, invalid or the ACC is off."""
    if driver is None or not driver.acc_enabled:
        return configured
    return min(configured, driver.set_speed)
