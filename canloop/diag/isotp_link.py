"""One ISO-TP (ISO 15765-2) channel driven from a node's own loop, no thread.

can-isotp's ``TransportLayerLogic`` is the state machine under its threaded stacks; here the
node hands it the frames of its receive ID (:meth:`IsoTpLink.feed`) and calls
:meth:`IsoTpLink.process` on each pass of its loop, so the node stays one thread that owns
its bus. The ECU's diagnostic port (canloop.diag.port) runs two of them, the bench's
fault-memory readout (canloop.diag.readout) one per ECU.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

import can
import isotp

log = logging.getLogger(__name__)

PADDING = 0xCC
ISOTP_PARAMS = {
    "tx_padding": PADDING,
    "tx_data_min_length": 8,
    "stmin": 0,  # the other side may send consecutive frames back to back
    "blocksize": 0,  # and all of them after one flow control
    "blocking_send": False,
    "max_frame_size": 4095,
    "rx_flowcontrol_timeout": 1000,  # N_Bs, ms
    "rx_consecutive_frame_timeout": 1000,  # N_Cr, ms
}
# While a transfer runs the node's loop comes back this often (a consecutive frame's pace).
BUSY_POLL_S = 0.001


class IsoTpLink:
    """ISO-TP on ``rxid`` (in) and ``txid`` (out), 11-bit normal addressing, frames padded
    to 8 bytes; ``send_frame`` puts a CAN frame on the bus, ``on_error`` hears what the
    transport rejects (a lost consecutive frame, a timeout)."""

    def __init__(
        self,
        *,
        txid: int,
        rxid: int,
        send_frame: Callable[[can.Message], None],
        on_error: Callable[[Exception], None],
    ) -> None:
        self._inbox: deque[isotp.CanMessage] = deque()
        self._send_frame = send_frame
        self.logic = isotp.TransportLayerLogic(
            rxfn=self._take,
            txfn=self._transmit,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid),
            error_handler=on_error,
            params=dict(ISOTP_PARAMS),
        )

    def feed(self, msg: can.Message) -> None:
        self._inbox.append(
            isotp.CanMessage(
                arbitration_id=msg.arbitration_id,
                dlc=can.util.len2dlc(len(msg.data)),
                data=bytes(msg.data),
                extended_id=msg.is_extended_id,
                is_fd=msg.is_fd,
            )
        )

    def send(self, payload: bytes) -> None:
        """Queue one message (a UDS request or reply); it goes out from :meth:`process`."""
        self.logic.send(payload)

    def process(self) -> list[bytes]:
        """Run the transport once: reassemble what arrived, send what is due; the complete
        messages received."""
        self.logic.process()
        received = []
        while self.logic.available():
            payload = self.logic.recv()
            if payload is None:
                break
            received.append(bytes(payload))
        return received

    @property
    def busy(self) -> bool:
        """A transfer in either direction, or frames not yet processed."""
        return bool(self.logic.transmitting() or self.logic.is_rx_active() or self._inbox)

    def _take(self, timeout: float = 0.0) -> isotp.CanMessage | None:
        return self._inbox.popleft() if self._inbox else None

    def _transmit(self, msg: isotp.CanMessage) -> None:
        self._send_frame(
            can.Message(
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                data=msg.data,
                check=False,
            )
        )
