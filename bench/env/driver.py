"""The driver at the ACC's controls, as an ENV node plays it on ENV_DriverInput.

The catch-up and urban ENVs have no driver touching the ACC: they send ``NO_DRIVER_INPUT``
(the DBC's start values, AccEnabled 0), with which the EPC keeps its configured route plan
(ecu_firmware/epc/driver.py), so their runs are what they were before the message
existed. The catalogue's ENV plays a case's ``[[driver]]`` script (bench/catalogue/case.py).
"""

from __future__ import annotations

NO_DRIVER_INPUT = {"SetSpeed": 0.0, "AccEnabled": 0.0}


def driver_input(set_speed: float, acc_enabled: bool = True) -> dict[str, float]:
    """ENV_DriverInput's signals: the ACC on (or off) at ``set_speed`` m/s."""
    return {"SetSpeed": set_speed, "AccEnabled": float(acc_enabled)}
