"""The broadcast hub behind one embedded bus name, in real time and without bus timing.

One thread, one epoll loop. The hub reads whole 80-byte records from each client,
stamps them with its clock (epoch seconds, python-can's convention, advancing with the
monotonic clock: :func:`wall_stamp`), and forwards every
chunk to every other client — and back to its sender only when that bus asked for
``receive_own_messages``. Like a real CAN bus, all receivers of one frame see the same
timestamp and the same order.

A receiver that stops reading does not stall the others: its frames queue in the hub up to
``max_queue_bytes`` and beyond that are dropped for that receiver alone, counted and logged
(the embedded equivalent of a socket receive-buffer overflow on vcan).

:mod:`.timed_hub` (the bus timing model) and :mod:`.virtual_hub` (lockstep virtual time)
subclass :class:`Hub`; :mod:`.hub` is the process that picks one of the three.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import secrets
import select
import socket
import stat
import struct
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from canloop.embedded import paths, wire

log = logging.getLogger("canloop.hub")

_STAMP = struct.Struct("<d")
_RECV_SIZE = 1 << 18
DEFAULT_MAX_QUEUE_BYTES = 64 << 20  # ~840 k frames: seconds of flood, minutes of full CAN load
STOP_CHECK_INTERVAL = 0.5  # s: the longest the hub waits before looking at its stop flag
MODE_RETRY_DELAY = 0.3  # s between joins refused for a clock mismatch (old hub on idle exit)

# Frames are stamped in epoch seconds (python-can's convention) but counted on the monotonic
# clock from the hub's start: a step of the wall clock (NTP, a virtual machine's host sync —
# seen here: +149 s in the middle of a run) would otherwise put a gap, or a jump backwards,
# into every trace and every period measured from it.
_EPOCH_MINUS_MONOTONIC = time.time() - time.monotonic()


def wall_stamp() -> float:
    """Seconds since the epoch as of the hub's start, advancing with the monotonic clock."""
    return _EPOCH_MINUS_MONOTONIC + time.monotonic()


class HubAlreadyRunningError(RuntimeError):
    pass


class SocketPathInUseError(RuntimeError):
    pass


@dataclass(eq=False)
class Client:
    sock: socket.socket
    client_id: int
    name: str = "?"
    pid: int = 0
    receive_own: bool = False
    ready: bool = False
    inbuf: bytearray = field(default_factory=bytearray)
    outq: deque[memoryview] = field(default_factory=deque)
    queued_bytes: int = 0
    frames_in: int = 0
    frames_out: int = 0
    frames_dropped: int = 0
    records_out: int = 0  # every record queued for it, control records included
    last_drop_log: float = 0.0
    hello: wire.Hello | None = None
    # Its acceptance filter (wire.FILTER): keys of the frames it wants, None = all.
    accept: frozenset[int] | None = None
    filter_records: wire.FilterAssembler = field(default_factory=wire.FilterAssembler)
    # A write to it failed (it closed its end): nothing more is sent to it, but it stays
    # until its EOF, so the frames it sent just before closing are still read and forwarded.
    deaf: bool = False

    def accepts(self, key: int | None) -> bool:
        """Whether a frame with acceptance key ``key`` (None: an error frame) is for it."""
        return self.accept is None or key is None or key in self.accept

    def label(self) -> str:
        return f"#{self.client_id} {self.name} (pid {self.pid})"


@contextlib.contextmanager
def bus_lock(name: str) -> Iterator[None]:
    """Exclusive lock serialising hub start and hub exit for one bus name."""
    with paths.lock_path(name).open("a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _probe(path: Path) -> bool:
    """True when something accepts connections on ``path``."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True


def bind_listener(name: str) -> socket.socket:
    """Listen on the bus's socket; a stale socket file from a killed run is replaced.

    Call with :func:`bus_lock` held.
    """
    path = paths.socket_path(name)
    if path.is_symlink() or path.exists():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            # Only a socket can be a stale hub's: anything else is someone's file.
            raise SocketPathInUseError(
                f"{path} exists and is not a socket; refusing to replace it "
                "(move it away, or pick another bus name)"
            )
        if _probe(path):
            raise HubAlreadyRunningError(
                f"a hub for embedded bus {name!r} is already running at {path}"
            )
        path.unlink()
    # Bound and listening under a private name first, then renamed into place: a client
    # that sees the path can connect. (Bound at the path itself, there is a moment when the
    # file exists but connect() is refused; a test that waited for the file lost that race.)
    staging = path.with_name(f".h{secrets.token_hex(3)}")  # short: AF_UNIX paths <108 bytes
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old_umask = os.umask(0o177)  # the socket file is created owner-only
    try:
        listener.bind(str(staging))
    finally:
        os.umask(old_umask)
    staging.chmod(0o600)
    listener.listen(128)
    listener.setblocking(False)
    staging.rename(path)
    return listener


class Hub:
    def __init__(
        self,
        name: str,
        listener: socket.socket | None,
        *,
        idle_exit: float | None = None,
        max_queue_bytes: int = DEFAULT_MAX_QUEUE_BYTES,
    ) -> None:
        self.name = name
        self.listener = listener
        self.idle_exit = idle_exit
        self.max_queue_bytes = max_queue_bytes
        self.clients: list[Client] = []
        self._receivers: tuple[Client, ...] = ()  # clients past the handshake
        # epoll directly rather than selectors: its per-wakeup overhead is a visible part of
        # the round-trip latency budget.
        self.epoll = select.epoll()
        if listener is not None:  # None: clients in this process (canloop.embedded.in_process)
            self.epoll.register(listener.fileno(), select.EPOLLIN)
        self._by_fd: dict[int, Client] = {}
        self._chunk = bytearray(_RECV_SIZE)
        self._chunk_view = memoryview(self._chunk)
        self._next_id = 1
        self._stop = False
        self._idle_since: float | None = time.monotonic()
        self.frames_forwarded = 0

    # -- lifecycle ---------------------------------------------------------------------
    def request_stop(self, *_args: object) -> None:
        self._stop = True

    def serve(self) -> None:
        try:
            while not self._stop:
                timeout = self._select_timeout()
                for fd, events in self._poll(timeout):
                    client = self._by_fd.get(fd)
                    if client is None:
                        self._accept_pending()
                        continue
                    if events & select.EPOLLOUT:
                        self._flush(client)
                    if events & (select.EPOLLIN | select.EPOLLHUP | select.EPOLLERR) and (
                        client.sock.fileno() >= 0
                    ):
                        self._read(client)
                self._after_events()
                if self._idle_expired() and self._exit_if_still_idle():
                    return
        finally:
            self._shutdown()

    def _poll(self, timeout: float) -> list[tuple[int, int]]:
        return self.epoll.poll(timeout)

    def _select_timeout(self) -> float:
        # Bounded: a SIGTERM only sets a flag (Python retries the interrupted epoll wait),
        # so with clients connected an unbounded wait would never see it.
        if self.idle_exit is None or self._idle_since is None:
            return STOP_CHECK_INTERVAL
        left = self._idle_since + self.idle_exit - time.monotonic()
        return min(STOP_CHECK_INTERVAL, max(0.0, left))

    def _idle_expired(self) -> bool:
        return (
            self.idle_exit is not None
            and self._idle_since is not None
            and time.monotonic() - self._idle_since >= self.idle_exit
        )

    def _exit_if_still_idle(self) -> bool:
        """Exit only if no connection is waiting, under the lock that spawners take."""
        with bus_lock(self.name):
            self._accept_pending()
            if self.clients:
                return False
            with contextlib.suppress(FileNotFoundError):
                paths.socket_path(self.name).unlink()
            if self.listener is not None:
                self.listener.close()
            return True

    def _shutdown(self) -> None:
        for client in list(self.clients):
            with contextlib.suppress(OSError):
                client.sock.setblocking(True)
                client.sock.settimeout(1.0)
                while client.outq:
                    client.sock.sendall(client.outq.popleft())
            self._drop_client(client, "hub stopping")
        if self.listener is not None and self.listener.fileno() >= 0:
            with contextlib.suppress(FileNotFoundError):
                paths.socket_path(self.name).unlink()
            self.listener.close()
        log.info("hub %s: stopped after forwarding %d frames", self.name, self.frames_forwarded)

    # -- connections -------------------------------------------------------------------
    def _accept_pending(self) -> None:
        if self.listener is None:
            return
        while True:
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # listener closed under us
                if exc.errno in (errno.EBADF, errno.EINVAL):
                    return
                raise
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            client = Client(sock, self._next_id)
            self._next_id += 1
            self.clients.append(client)
            self._idle_since = None
            self._by_fd[sock.fileno()] = client
            self.epoll.register(sock.fileno(), select.EPOLLIN)

    def _drop_client(self, client: Client, reason: str) -> None:
        if client not in self.clients:
            return
        self.clients.remove(client)
        self._update_receivers()
        fd = client.sock.fileno()
        self._by_fd.pop(fd, None)
        with contextlib.suppress(OSError, ValueError):
            self.epoll.unregister(fd)
        client.sock.close()
        log.info(
            "hub %s: %s left (%s): %d frames in, %d out, %d dropped",
            self.name,
            client.label(),
            reason,
            client.frames_in,
            client.frames_out,
            client.frames_dropped,
        )
        if not self.clients:
            self._idle_since = time.monotonic()
        self._left(client)

    def _update_receivers(self) -> None:
        # A fresh tuple: loops already iterating over the old one are not disturbed.
        self._receivers = tuple(c for c in self.clients if c.ready and not c.deaf)

    def _write_failed(self, client: Client, exc: OSError) -> None:
        """A send to ``client`` failed: its peer has closed (EPIPE) or broke. Stop writing to
        it, but do not drop it yet. A node's last frames (its STOPPING heartbeat) can still
        sit unread in its socket when another client's frame is forwarded to it first; a
        drop here would throw them away (seen in CI under load). Its EOF drops it."""
        if client.deaf:
            return
        client.deaf = True
        client.frames_dropped += client.queued_bytes // wire.RECORD_SIZE
        client.outq.clear()
        client.queued_bytes = 0
        self._update_receivers()
        with contextlib.suppress(OSError, ValueError):
            self.epoll.modify(client.sock.fileno(), select.EPOLLIN)
        log.info(
            "hub %s: %s stopped reading (%s); reading what it sent", self.name, client.label(), exc
        )

    def _left(self, client: Client) -> None:
        """A client disconnected (virtual time: it no longer holds the clock back)."""

    def _after_events(self) -> None:
        """Called after every batch of socket events (virtual time advances here)."""

    # -- data path ---------------------------------------------------------------------
    def _read(self, client: Client) -> None:
        try:
            # Into one preallocated buffer: recv(256 KiB) would mmap/munmap every call.
            n = client.sock.recv_into(self._chunk, _RECV_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop_client(client, f"read error: {exc}")
            return
        if not n:
            self._drop_client(client, "closed")
            return
        size = wire.RECORD_SIZE
        inbuf = client.inbuf
        if (
            self.fast_path
            and n == size
            and client.ready
            and not inbuf
            and self._chunk[0] == wire.KIND_FRAME
        ):
            self._forward_one(client)  # the common case at normal bus load
            return
        inbuf += self._chunk_view[:n]
        if not client.ready:
            if len(inbuf) < size:
                return
            try:
                hello = wire.Hello.decode(bytes(inbuf[:size]))
            except ValueError as exc:
                self._drop_client(client, f"bad handshake: {exc}")
                return
            del inbuf[:size]
            client.name, client.pid, client.receive_own = (
                hello.client_name,
                hello.pid,
                hello.receive_own_messages,
            )
            client.hello = hello
            client.ready = True
            self._update_receivers()
            welcome = wire.Welcome(
                os.getpid(), client.client_id, self.clock, self.now(), self.bitrate
            )
            self._enqueue(client, welcome.encode(), frames=0)
            log.info("hub %s: %s joined", self.name, client.label())
            if hello.clock != self.clock or hello.bitrate != self.bitrate:
                return  # the client sees the mode in WELCOME, says why and closes
            self._joined(client)
        whole = len(inbuf) - len(inbuf) % size
        if not whole:
            return
        chunk = inbuf[:whole]
        del inbuf[:whole]
        self._records(client, chunk)

    # -- hooks of the virtual-time hub (see canloop.embedded.virtual_hub) ----------------
    clock = wire.ClockMode.REAL
    fast_path = True
    bitrate = 0  # 0: frames take no time (see TimedHub / VirtualHub for the timing model)

    def now(self) -> float:
        """The time stamped on frames: epoch seconds (python-can's convention), see
        :func:`wall_stamp`."""
        return wall_stamp()

    def _joined(self, client: Client) -> None:
        """A client finished its handshake."""

    def _records(self, client: Client, chunk: bytearray) -> None:
        """Whole records from ``client``: stamp and forward its frames, apply its filter."""
        size = wire.RECORD_SIZE
        start = 0
        for offset in range(0, len(chunk), size):
            kind = chunk[offset]
            if kind == wire.KIND_FRAME:
                continue
            if kind != wire.Kind.FILTER:
                self._drop_client(client, f"protocol error: record kind {kind}")
                return
            if offset > start:
                self._forward_frames(client, chunk[start:offset])
            self._set_filter(client, chunk, offset)
            start = offset + size
        if start < len(chunk):
            self._forward_frames(client, chunk[start:] if start else chunk)

    def _set_filter(self, client: Client, chunk: bytes | bytearray, offset: int) -> None:
        complete, keys = client.filter_records.add(chunk, offset)
        if complete:
            client.accept = keys
            what = "every frame" if keys is None else f"{len(keys)} identifiers"
            log.info("hub %s: %s accepts %s", self.name, client.label(), what)

    def _forward_frames(self, client: Client, chunk: bytearray) -> None:
        size = wire.RECORD_SIZE
        whole = len(chunk)
        now = _STAMP.pack(wall_stamp())
        for offset in range(0, whole, size):
            chunk[offset + 8 : offset + 16] = now
        frames = whole // size
        client.frames_in += frames
        self.frames_forwarded += frames
        payload = bytes(chunk)
        keys: list[int | None] | None = None
        for other in self._receivers:
            if other is client:
                continue
            if other.accept is None:
                self._enqueue(other, payload, frames)
                continue
            if keys is None:
                keys = [frame_key(chunk, offset) for offset in range(0, whole, size)]
            kept = [k for k, key in enumerate(keys) if other.accepts(key)]
            if len(kept) == frames:
                self._enqueue(other, payload, frames)
            elif kept:
                parts = b"".join(payload[k * size : (k + 1) * size] for k in kept)
                self._enqueue(other, parts, len(kept))
        if client.receive_own:  # its own frames come back unfiltered
            for offset in range(0, whole, size):
                chunk[offset + 1] |= wire.FLAG_ECHO
            self._enqueue(client, bytes(chunk), frames)

    def _forward_one(self, client: Client) -> None:
        """Fast path for a read that holds exactly one frame: least latency per hop."""
        chunk = self._chunk
        _STAMP.pack_into(chunk, wire.TIMESTAMP_OFFSET, wall_stamp())
        stamped = bytes(self._chunk_view[: wire.RECORD_SIZE])
        client.frames_in += 1
        self.frames_forwarded += 1
        key = frame_key(stamped)
        for other in self._receivers:
            if other is client or not other.accepts(key):
                continue
            if other.outq:
                self._enqueue(other, stamped, 1)
                continue
            try:  # inline of _enqueue's direct send: the receiver is keeping up
                sent = other.sock.send(stamped)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self._write_failed(other, exc)
                continue
            other.frames_out += 1
            other.records_out += 1
            if sent != wire.RECORD_SIZE:
                other.outq.append(memoryview(stamped)[sent:])
                other.queued_bytes += wire.RECORD_SIZE - sent
                self.epoll.modify(other.sock.fileno(), select.EPOLLIN | select.EPOLLOUT)
        if client.receive_own:
            chunk[1] |= wire.FLAG_ECHO
            self._enqueue(client, bytes(self._chunk_view[: wire.RECORD_SIZE]), 1)

    def _enqueue(self, client: Client, payload: bytes, frames: int) -> None:
        if client.deaf:
            return  # a loop over the receivers from before its write failed
        if client.queued_bytes + len(payload) > self.max_queue_bytes:
            client.frames_dropped += frames
            now = time.monotonic()
            if now - client.last_drop_log > 1.0:
                client.last_drop_log = now
                log.warning(
                    "hub %s: %s is not reading; %d frames dropped for it so far",
                    self.name,
                    client.label(),
                    client.frames_dropped,
                )
            return
        client.frames_out += frames
        client.records_out += len(payload) // wire.RECORD_SIZE
        if not client.outq:
            try:
                sent = client.sock.send(payload)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self._write_failed(client, exc)
                return
            if sent == len(payload):
                return
            self.epoll.modify(client.sock.fileno(), select.EPOLLIN | select.EPOLLOUT)
            view = memoryview(payload)[sent:]
        else:
            view = memoryview(payload)
        client.outq.append(view)
        client.queued_bytes += len(view)

    def _flush(self, client: Client) -> None:
        while client.outq:
            head = client.outq[0]
            try:
                sent = client.sock.send(head)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._write_failed(client, exc)
                return
            client.queued_bytes -= sent
            if sent < len(head):
                client.outq[0] = head[sent:]
                return
            client.outq.popleft()
        self.epoll.modify(client.sock.fileno(), select.EPOLLIN)


def frame_key(record: bytes | bytearray, offset: int = 0) -> int | None:
    """A frame record's acceptance key; None for an error frame (every node gets those)."""
    if record[offset + 1] & wire.FLAG_ERROR:
        return None
    return wire.record_filter_key(record, offset)
