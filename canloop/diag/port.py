"""An ECU's diagnostic port: ISO-TP (ISO 15765-2) under its UDS server, driven by its node.

The transport is can-isotp's ``TransportLayerLogic`` run on the node's own loop
(canloop.diag.isotp_link), so the ECU stays one thread that owns its bus, as on the embedded
bus and on SocketCAN alike. A tester on the other side uses can-isotp's
``NotifierBasedCanStack``, one Notifier per bus (canloop.diag.client), or the bench's
readout (canloop.diag.readout).

Two receive addresses: the ECU's physical request ID and the functional 0x7DF (single
frames only, as ISO 15765-2 allows for functional addressing). Every reply goes out on the
ECU's physical response ID, padded to 8 bytes with 0xCC.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import can

from canloop.diag.isotp_link import BUSY_POLL_S, ISOTP_PARAMS, PADDING, IsoTpLink
from canloop.diag.supervision import Supervision
from canloop.diag.uds_server import UdsServer

__all__ = ["BUSY_POLL_S", "ISOTP_PARAMS", "PADDING", "DiagPort", "PortStats"]

log = logging.getLogger(__name__)


@dataclass
class PortStats:
    requests: int = 0
    functional_requests: int = 0
    replies: int = 0
    transport_errors: int = 0


class DiagPort:
    def __init__(
        self,
        server: UdsServer,
        send: Callable[[can.Message], None],
        supervision: Supervision | None = None,
    ) -> None:
        description = server.description
        self.server = server
        self.supervision = supervision  # fed on the node's loop, every SUPERVISION_PERIOD_S
        self.stats = PortStats()
        self._functional_id = description.functional_id
        self._now = 0.0
        self._active = False  # a frame arrived or a transfer runs: the links need a pass
        self.links = {
            functional: IsoTpLink(
                txid=description.response_id,
                rxid=rx_id,
                send_frame=send,
                on_error=self._error,
            )
            for functional, rx_id in (
                (False, description.request_id),
                (True, description.functional_id),
            )
        }
        self.ids = frozenset({description.request_id, description.functional_id})

    @property
    def now(self) -> float:
        """The node's time at the last :meth:`process` (the time live DIDs report)."""
        return self._now

    def on_frame(self, msg: can.Message) -> None:
        self._active = True
        self.links[msg.arbitration_id == self._functional_id].feed(msg)

    def process(self, now: float) -> None:
        """Reassemble what arrived, answer complete requests, send what is due. Idle (no
        tester), it costs one comparison: the node calls it on every pass of its loop."""
        self._now = now
        if self.supervision is not None and self.supervision.due(now):
            self.supervision.cycle(now)
        if not self._active and now < self.server.next_poll():
            return
        physical = self.links[False]
        for functional, link in self.links.items():
            for request in link.process():
                self.stats.requests += 1
                self.stats.functional_requests += functional
                for reply in self.server.handle(request, now, functional=functional):
                    physical.send(reply)
                    self.stats.replies += 1
        for reply in self.server.poll(now):
            physical.send(reply)
            self.stats.replies += 1
        physical.process()
        self._active = any(link.busy for link in self.links.values())

    def next_deadline(self, now: float) -> float:
        """When the node's loop must call :meth:`process` again at the latest."""
        return now + BUSY_POLL_S if self._active else self.server.next_poll()

    def _error(self, error: Exception) -> None:
        self.stats.transport_errors += 1
        log.warning("%s diagnostics: %s", self.server.description.ecu, error)
