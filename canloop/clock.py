"""The one source of time for every node.

Nodes never call ``time.time()``: they ask their :class:`Clock`. Waiting for a frame goes
through the clock too, so that the virtual lockstep clock (:class:`VirtualClock`) takes
over both without touching node code.
"""

from __future__ import annotations

import time
from typing import Protocol

import can

from canloop.embedded.interface import EmbeddedBus
from canloop.embedded.wire import ClockMode


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock's time base (monotonic)."""
        ...

    def wait_for_frame(self, bus: can.BusABC, deadline: float) -> can.Message | None:
        """The next frame from ``bus``, or None once ``deadline`` (clock time) has passed."""
        ...

    def leave(self) -> None:
        """The node has finished: stop holding others back (virtual time)."""
        ...


class RealTimeClock:
    """Monotonic wall-clock time; the default, and the only choice with real hardware."""

    def now(self) -> float:
        return time.monotonic()

    def wait_for_frame(self, bus: can.BusABC, deadline: float) -> can.Message | None:
        return bus.recv(timeout=max(0.0, deadline - time.monotonic()))

    def leave(self) -> None:
        pass


class ManualClock:
    """A clock a test moves by hand (unit tests of pure node logic; no bus waiting)."""

    def __init__(self, start: float = 0.0) -> None:
        self.time = start

    def now(self) -> float:
        return self.time

    def advance(self, seconds: float) -> None:
        self.time += seconds

    def wait_for_frame(self, bus: can.BusABC, deadline: float) -> can.Message | None:
        msg = bus.recv(timeout=0.0)
        if msg is None:
            self.time = max(self.time, deadline)
        return msg

    def leave(self) -> None:
        pass


START_PATIENCE = 600.0  # s a patient node waits at t = 0 for the others to join


class VirtualClock:
    """Lockstep virtual time on the embedded bus: the hub is the time master.

    ``now`` only moves when the hub releases this node (at its next deadline) or delivers a
    frame to it; computing takes no virtual time. See :mod:`canloop.embedded.virtual_hub`.
    """

    def __init__(
        self,
        bus: EmbeddedBus,
        stall_timeout: float | None = 60.0,
        *,
        patient_at_start: bool = False,
    ) -> None:
        """``stall_timeout``: wall-clock seconds without progress before
        :class:`~canloop.embedded.interface.VirtualTimeStallError`. ``patient_at_start``: not
        while time still holds at 0 (a node, whose bench judges the start-up against its own
        ``--wait`` and stops everyone if it runs out; the bench itself is not patient): then
        :data:`START_PATIENCE`."""
        if bus.clock_mode != ClockMode.VIRTUAL:
            raise ValueError(f"{bus.channel_info} runs in real time (open it with clock=virtual)")
        self.bus = bus
        self.stall_timeout = stall_timeout
        self.patient_at_start = patient_at_start

    def now(self) -> float:
        return self.bus.virtual_time

    def wait_for_frame(self, bus: can.BusABC, deadline: float) -> can.Message | None:
        if bus is not self.bus:
            raise ValueError("a VirtualClock only waits on the bus that drives it")
        msg = bus.recv(timeout=0.0)  # frames already here come first
        if msg is not None:
            return msg
        # Time holds at 0 until every participant has joined: for a node, a slow start (four
        # urban ENVs warming SUMO up at once took over 60 s on a busy machine) is not a hang.
        # Still bounded: a node whose bench was killed before the start must not wait forever.
        waiting_for_start = self.patient_at_start and self.bus.virtual_time == 0.0
        patience = START_PATIENCE if waiting_for_start else self.stall_timeout
        return self.bus.wait_virtual(deadline, patience)

    def leave(self) -> None:
        self.bus.leave_virtual_time()
