"""Co-scheduled virtual time: the hub's lockstep and every node in one process.

In process mode (the default, and the HIL path) each node is a process and the virtual-time
hub (:mod:`canloop.embedded.virtual_hub`) is another: a release is a socket write, a process
wake-up and a reply, for every node and every deadline. Here the same hub logic runs in the
bench's process (:class:`InProcessHub`, the same class with its sockets taken out) and every
node runs as a *greenlet* (the greenlet library: stackful coroutines that switch in about a
microsecond, as gevent uses them). A node's code does not change: its
:class:`~canloop.embedded.interface.EmbeddedBus` finds the scheduler of its channel here
(:func:`scheduler_for`) and talks to the hub by function call instead of by socket; where
the socket would block, the greenlet switches to the scheduler instead, which runs the next
node that has something to read.

The trace is byte-identical to process mode's by construction: the records are the wire's,
the hub is the same code, and the delivery order never depended on which process ran first
(see :mod:`~canloop.embedded.virtual_hub`: frames go out sorted by time, identifier, sender
and send order). Only one thing can run at a time, so nothing is parallel: the gain is that
a release costs a function call and a greenlet switch instead of two system calls and two
context switches (``python -m bench.perf --suite virtual`` measures both modes side by side).

A bus opened from another thread (the trace recorder's listener) works as well: what the hub
sends it waits under a condition variable. Such a thread never takes part in the lockstep.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import greenlet

from canloop.embedded import wire
from canloop.embedded.broadcast_hub import Client
from canloop.embedded.virtual_hub import VirtualHub

log = logging.getLogger("canloop.hub")

_SCHEDULERS: dict[str, CoScheduler] = {}


def scheduler_for(name: str) -> CoScheduler | None:
    """The co-scheduler that owns embedded bus ``name`` in this process, if any."""
    return _SCHEDULERS.get(name)


class VirtualTimeDeadlockError(RuntimeError):
    """Every greenlet waits and nothing can wake any of them: virtual time cannot move."""


class LocalEnd:
    """One bus's connection to the in-process hub: the hub's records for it, until read."""

    def __init__(self, scheduler: CoScheduler, client: Client) -> None:
        self.scheduler = scheduler
        self.client = client
        self.inbox = bytearray()
        self.ready = threading.Condition(threading.Lock())
        self.waiter: greenlet.greenlet | None = None  # the greenlet blocked reading it
        self.closed = False
        #: Set (:meth:`EmbeddedBus.deliver_to`): records go to it as the hub sends them.
        self.sink: Callable[[bytes | bytearray], None] | None = None

    def push(self, payload: bytes | bytearray) -> None:
        """The hub sends ``payload`` (whole records)."""
        if self.sink is not None:
            self.sink(payload)
            return
        with self.ready:
            self.inbox += payload
            self.ready.notify()
        if self.waiter is not None:
            self.scheduler.wake(self)

    def take(self) -> bytes:
        """Everything sent so far (empty when nothing is)."""
        with self.ready:
            data = bytes(self.inbox)
            self.inbox.clear()
        return data

    def send(self, data: bytes) -> None:
        """Records from the bus: the hub handles them now."""
        self.scheduler.receive(self, data)

    def wait(self, timeout: float | None) -> bool:
        """Wait for records; False when ``timeout`` passed first (or is 0)."""
        if timeout is not None and timeout <= 0:
            return False
        if threading.get_ident() == self.scheduler.thread_id:
            self.scheduler.block(self)
            return True
        with self.ready:
            return self.ready.wait_for(lambda: bool(self.inbox) or self.closed, timeout)

    def close(self) -> None:
        self.scheduler.disconnect(self)


class InProcessHub(VirtualHub):
    """:class:`VirtualHub` without sockets: clients are :class:`LocalEnd` s in this process."""

    def __init__(self, name: str, bitrate: int = 0) -> None:
        super().__init__(name, None)
        self.bitrate = bitrate
        self.ends: dict[Client, LocalEnd] = {}

    def _enqueue(self, client: Client, payload: bytes, frames: int) -> None:
        end = self.ends.get(client)
        if end is None or end.closed:
            return
        client.frames_out += frames
        client.records_out += len(payload) // wire.RECORD_SIZE
        end.push(payload)

    def _drop_client(self, client: Client, reason: str) -> None:
        if client not in self.clients:
            return
        self.clients.remove(client)
        self._update_receivers()
        end = self.ends.pop(client, None)
        if end is not None:
            end.closed = True
            with end.ready:
                end.ready.notify_all()
        log.info(
            "hub %s: %s left (%s): %d frames in, %d out",
            self.name,
            client.label(),
            reason,
            client.frames_in,
            client.frames_out,
        )
        self._left(client)


class CoScheduler:
    """The in-process hub of one embedded bus and the greenlets of the nodes on it.

    The thread that creates it (the bench's) is the *driver*: its own bus waits, like every
    node's, switch to the scheduler's loop, which runs whichever greenlet has records to
    read, in the order they got them. When nothing can run while the driver waits, virtual
    time is stuck for good (in one process nobody else could still be computing):
    :class:`VirtualTimeDeadlockError` is raised in the driver at once, naming why.
    """

    def __init__(self, name: str, bitrate: int = 0) -> None:
        self.name = name
        self.hub = InProcessHub(name, bitrate)
        self.thread_id = threading.get_ident()
        self.driver = greenlet.getcurrent()
        self.lock = threading.RLock()  # the hub is entered by one thread at a time
        self._ready: deque[LocalEnd] = deque()
        self._to_start: deque[greenlet.greenlet] = deque()
        self._loop = greenlet.greenlet(self._run_loop, parent=self.driver)
        self._draining_until: float | None = None

    # -- connections (called by EmbeddedBus) ----------------------------------------------
    def connect(self, hello: wire.Hello) -> tuple[LocalEnd, int, int, float]:
        """Join the hub as Hub._read's handshake does: (end, hub pid, client id, time)."""
        hub = self.hub
        if hello.clock != hub.clock or hello.bitrate != hub.bitrate:
            raise ValueError(
                f"co-scheduled bus {self.name!r} runs in virtual time at bitrate "
                f"{hub.bitrate}; this bus asked for {hello.clock.name.lower()} time at "
                f"{hello.bitrate}"
            )
        with self.lock:
            client = Client(None, hub._next_id)  # type: ignore[arg-type]
            hub._next_id += 1
            client.name, client.pid = hello.client_name, hello.pid
            client.receive_own, client.hello, client.ready = hello.receive_own_messages, hello, True
            end = LocalEnd(self, client)
            hub.ends[client] = end
            hub.clients.append(client)
            hub._update_receivers()
            log.info("hub %s: %s joined", self.name, client.label())
            hub._joined(client)
            client.records_out += 1  # the WELCOME a socket client reads in its handshake
            return end, os.getpid(), client.client_id, hub.now()

    def receive(self, end: LocalEnd, data: bytes) -> None:
        with self.lock:
            if end.closed:
                return
            size = wire.RECORD_SIZE
            if len(data) % size:
                raise ValueError(f"{len(data)} bytes is not a whole number of records")
            self.hub._records(end.client, bytearray(data))
            self.hub._after_events()

    def disconnect(self, end: LocalEnd) -> None:
        with self.lock:
            if end.waiter is not None:
                self._ready = deque(e for e in self._ready if e is not end)
                end.waiter = None
            self.hub._drop_client(end.client, "closed")
            self.hub._after_events()

    # -- greenlets --------------------------------------------------------------------
    def spawn(self, run: Callable[[], object]) -> greenlet.greenlet:
        """A greenlet for ``run``, started at the loop's next turn."""
        glet = greenlet.greenlet(run, parent=self._loop)
        self._to_start.append(glet)
        return glet

    def checkpoint(self, end: LocalEnd) -> None:
        """Where a greenlet reads its bus: past the driver's grace, hand back even if it has
        something to read (a node alone on the lockstep is never blocked, so it would run
        on for ever); it goes on later from here."""
        if (
            self._draining_until is not None
            and time.monotonic() > self._draining_until
            and greenlet.getcurrent() is not self.driver
            and threading.get_ident() == self.thread_id
        ):
            end.waiter = greenlet.getcurrent()
            self.wake(end)
            self._loop.switch()

    def wake(self, end: LocalEnd) -> None:
        if end.waiter is not None and end not in self._ready:
            self._ready.append(end)

    def block(self, end: LocalEnd) -> None:
        """The current greenlet waits for ``end``'s records: run others meanwhile."""
        with end.ready:
            if end.inbox or end.closed:
                return
        end.waiter = greenlet.getcurrent()
        self._loop.switch()

    def run_others(self, grace: float) -> None:
        """From the driver: run the other greenlets until none can run or ``grace`` seconds
        of wall time have passed (a node that never stops by itself)."""
        self._draining_until = time.monotonic() + grace
        try:
            self._loop.switch()
        finally:
            self._draining_until = None

    def kill(self, glet: greenlet.greenlet) -> None:
        """From the driver: end ``glet`` now (GreenletExit at its wait; its ``finally``
        blocks run, so its buses leave the hub), and come straight back."""
        self._to_start = deque(g for g in self._to_start if g is not glet)
        self._draining_until = 0.0  # already over: the loop hands back as soon as it runs
        try:
            glet.throw(greenlet.GreenletExit())
        finally:
            self._draining_until = None

    def _run_loop(self) -> None:
        while True:
            draining = self._draining_until
            if draining is not None and time.monotonic() > draining:
                self.driver.switch()
                continue
            if self._to_start:
                self._to_start.popleft().switch()
                continue
            if self._ready:
                end = self._ready.popleft()
                waiter, end.waiter = end.waiter, None
                if waiter is not None and not waiter.dead:
                    waiter.switch()
                continue
            if draining is not None:
                self.driver.switch()
                continue
            driver_end = next((e for e in self.hub.ends.values() if e.waiter is self.driver), None)
            if driver_end is None:  # the driver waits on no bus of ours: hand back
                self.driver.switch()
                continue
            driver_end.waiter = None
            self.driver.throw(VirtualTimeDeadlockError(self._stuck_because()))

    def _stuck_because(self) -> str:
        hub = self.hub
        if hub.joined_participants < hub.expected:
            why = f"waiting for participants: {hub.joined_participants} of {hub.expected} joined"
        else:
            waits = [
                f"{c.name} until {'ever' if math.isinf(d) else f'{d:.6f} s'}"
                for c, d in hub.waiting.items()
            ]
            why = "every participant waits: " + (", ".join(waits) or "none left")
        return f"co-scheduled bus {self.name!r}: virtual time stuck at {hub.time:.6f} s ({why})"


@contextmanager
def co_scheduled(name: str, bitrate: int = 0) -> Iterator[CoScheduler]:
    """Make embedded bus ``name`` in-process for the ``with`` block (see the module doc)."""
    if name in _SCHEDULERS:
        raise ValueError(f"embedded bus {name!r} is already co-scheduled in this process")
    scheduler = CoScheduler(name, bitrate)
    _SCHEDULERS[name] = scheduler
    try:
        yield scheduler
    finally:
        del _SCHEDULERS[name]
