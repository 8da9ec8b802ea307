"""Record every frame the bench sees through python-can's writers (format by suffix).

Flushes at least once a second so that a killed run leaves a trace readable up to its
last second.

On the embedded bus the bench records through its own listening connection
(:class:`ListeningRecorder`, a bus tap like candump): the bench node then receives only
what it acts on, hub-filtered, and in virtual time the recording never holds the clock
back. On other buses (SocketCAN, a vendor interface that may allow one handle per channel)
it taps the bench node's own bus (:class:`BackgroundRecorder`); on SocketCAN that socket
gets a deep receive queue (:func:`deepen_receive_queue`), as ``candump -r`` gives one: the
kernel drops what a full queue cannot hold, and a busy machine may not run the bench for a
moment. (A second socket with its own thread was tried there: in a one-CPU guest kernel the
two threads' hand-overs of the GIL cost more than the bench's whole loop.)
"""

from __future__ import annotations

import logging
import queue
import socket
import sys
import threading
import time
from pathlib import Path

import can

from bench.trace.writers import open_writer
from canloop.embedded.interface import EmbeddedBus

log = logging.getLogger(__name__)

FLUSH_INTERVAL = 1.0
# A SocketCAN tap's receive queue: at full load (~8 000 frames/s at 1 Mbit/s) about a
# second of frames, counting the kernel's ~1 kB per queued CAN frame (skb truesize).
RECEIVE_QUEUE_BYTES = 8 * 1024 * 1024
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux: past rmem_max, as root


def deepen_receive_queue(bus: can.BusABC, size: int = RECEIVE_QUEUE_BYTES) -> int | None:
    """Give a SocketCAN bus's socket a receive queue of ``size`` bytes; return what the
    kernel granted (it reports twice the request), or None for a bus without a socket.

    As root ``SO_RCVBUFFORCE`` passes ``net.core.rmem_max``; otherwise ``SO_RCVBUF`` is
    capped there (212 992 bytes by default), which is what the user then gets."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    for option in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
            break
        except OSError:  # EPERM without CAP_NET_ADMIN: the capped request below
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


class TraceRecorder:
    def __init__(self, path: Path) -> None:
        if path.exists():
            raise FileExistsError(f"{path} exists; a recording never overwrites a trace")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.writer = open_writer(path)
        self.frames = 0
        self._last_flush = time.monotonic()

    def __call__(self, msg: can.Message) -> None:
        self.writer.on_message_received(msg)
        self.frames += 1
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_INTERVAL:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        file = getattr(self.writer, "file", None)
        if file is not None:
            file.flush()

    def close(self) -> None:
        self.writer.stop()


class BackgroundRecorder(TraceRecorder):
    """A recorder that writes on its own thread: the bench's loop only queues each frame.

    In virtual time the writing then happens while the bench waits for its next release —
    off the critical path that holds every node back. ``close`` writes what is queued.
    """

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._queue: queue.SimpleQueue[can.Message | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write_queued, name="recorder", daemon=True)
        self._thread.start()

    def __call__(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def _write_queued(self) -> None:
        while (msg := self._queue.get()) is not None:
            super().__call__(msg)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()
        super().close()


# How long the recorder thread may hold the GIL while the bench's node waits for it: the
# bench is on the lockstep's critical path in virtual time (CPython's default is 5 ms).
BENCH_SWITCH_INTERVAL = 0.0005  # s
DRAIN_SILENCE = 0.2  # s without a frame after close(): everything the hub had is written


class ListeningRecorder(TraceRecorder):
    """Records from its own bus connection (a listener), on its own thread.

    ``close`` (after every node has stopped) writes what still arrives until the bus has
    been silent for ``DRAIN_SILENCE``, then closes the bus and the file.
    """

    def __init__(self, path: Path, bus: can.BusABC) -> None:
        super().__init__(path)
        self.bus = bus
        self._stopping = threading.Event()
        sys.setswitchinterval(min(sys.getswitchinterval(), BENCH_SWITCH_INTERVAL))
        self._thread = threading.Thread(target=self._record, name="recorder", daemon=True)
        self._thread.start()

    def _record(self) -> None:
        try:
            while True:
                msg = self.bus.recv(DRAIN_SILENCE)
                if msg is not None:
                    super().__call__(msg)
                elif self._stopping.is_set():
                    return
                else:
                    self.flush()
        except can.CanError as exc:  # the hub went away: keep what was written
            log.warning("recorder: %s; the trace ends at its last frame", exc)

    def close(self) -> None:
        self._stopping.set()
        self._thread.join()
        self.bus.shutdown()
        super().close()


class InlineRecorder(TraceRecorder):
    """Records a co-scheduled bus's frames as its in-process hub delivers them (see
    :meth:`canloop.embedded.interface.EmbeddedBus.deliver_to`): no thread, no queue."""

    def __init__(self, path: Path, bus: EmbeddedBus) -> None:
        super().__init__(path)
        self.bus = bus
        bus.deliver_to(self)

    def close(self) -> None:
        self.bus.shutdown()
        super().close()
