"""The bench as tester: a udsoncan ``Client`` per ECU on any python-can bus.

The transport is can-isotp's ``NotifierBasedCanStack``, one per ECU, all sharing one
``can.Notifier`` per bus (a bus has one reader; the Notifier hands each frame to every
stack). The client's configuration comes from the ECU's diagnostic description
(canloop.diag.tester), so the tester and the ECU read the same tables.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import can
import isotp
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection

from canloop.diag.description import DiagDescription, load
from canloop.diag.isotp_link import ISOTP_PARAMS
from canloop.diag.tester import udsoncan_config


@contextmanager
def uds_client(
    bus: can.BusABC,
    ecu: str | DiagDescription,
    notifier: can.Notifier | None = None,
    *,
    functional: bool = False,
    **config: Any,
) -> Iterator[Client]:
    """A connected udsoncan Client for ``ecu`` on ``bus`` (physical addressing; with
    ``functional`` its requests go to the functional ID instead, single frames only).
    Pass ``notifier`` to share one between several clients on the same bus."""
    description = ecu if isinstance(ecu, DiagDescription) else load(ecu)
    own_notifier = notifier is None
    notifier = notifier or can.Notifier(bus, [], timeout=0.01)
    address = isotp.Address(
        isotp.AddressingMode.Normal_11bits,
        txid=description.functional_id if functional else description.request_id,
        rxid=description.response_id,
    )
    stack = isotp.NotifierBasedCanStack(
        bus, notifier, address=address, params={**ISOTP_PARAMS, "blocking_send": True}
    )
    connection = PythonIsoTpConnection(stack, name=description.ecu)
    try:
        with Client(connection, config=udsoncan_config(description, **config)) as client:
            yield client
    finally:
        if own_notifier:
            notifier.stop()
