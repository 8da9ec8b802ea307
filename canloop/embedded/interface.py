"""``EmbeddedBus``: the python-can interface ``canloop``.

    bus = can.Bus(interface="canloop", channel="demo")

Semantics follow Linux vcan: every frame goes to every other bus of the same channel name,
no self-reception unless ``receive_own_messages=True``, receive timestamps from one clock
(the hub's), classic CAN and CAN FD, 11- and 29-bit identifiers, python-can filters.
Filters that name exact identifiers run in the hub, like a CAN controller's acceptance
filter (frames a node does not want are never sent to it); masks are applied here.
The hub for a channel is started on demand by the first bus that opens it.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import socket
import subprocess
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can
from can import typechecking

from canloop.embedded import broadcast_hub, in_process, paths, wire
from canloop.embedded.cyclic import FirstFrameAtOnceCyclicTask

_RECV_SIZE = 1 << 18
HUB_START_TIMEOUT = 15.0
CONNECT_ATTEMPTS = 5


#: Buses opened in this process and not yet shut down (the test suite fails a test that
#: leaks one, as python-can's own suite does).
OPEN_BUSES: weakref.WeakSet[EmbeddedBus] = weakref.WeakSet()


class EmbeddedBus(can.BusABC):
    """A bus on the embedded software bus (interface name ``canloop``).

    :param channel: bus name, e.g. ``"demo"`` (several buses with one name see each other).
    :param receive_own_messages: also receive the frames this bus sends (``is_rx=False``).
    :param fd: accepted for API compatibility; CAN FD frames are always carried.
    :param client_name: shown in the hub's log (defaults to the program name).
    :param start_hub: start a hub if none is running (default True).
    :param clock: ``"real"`` (default) or ``"virtual"``: the hub is the time master and
        frames carry virtual timestamps (see :mod:`canloop.embedded.virtual_hub`). Every
        bus of one name must agree.
    :param participant: with virtual time, this bus's owner lets the hub drive its clock
        (:class:`canloop.clock.VirtualClock`); a bus that only listens stays out of it.
    :param expect_participants: hold virtual time at 0 until this many have joined.
    :param bitrate: the bus timing model (either clock): each frame occupies the bus for
        its exact length in bits (stuff bits included) at this rate, contending frames are
        arbitrated by identifier, and frames queue when the offered load exceeds 100 %.
        0 (default): frames take no time. Every bus of one name must agree.
    """

    def __init__(
        self,
        channel: Any = "default",
        can_filters: typechecking.CanFilters | None = None,
        *,
        receive_own_messages: bool = False,
        fd: bool = True,
        client_name: str | None = None,
        start_hub: bool = True,
        clock: str = "real",
        participant: bool = False,
        expect_participants: int = 0,
        bitrate: int = 0,
        **kwargs: Any,
    ) -> None:
        name = paths.check_name(str(channel))
        self.channel_info = f"canloop embedded bus {name!r}"
        self._name = name
        self._rxbuf = bytearray()
        self._rxpos = 0
        self._bytes_read = wire.RECORD_SIZE  # the WELCOME, read by the handshake
        self.stall_notice = ""
        self.stall_notices = 0  # STALL notices read (the hub's word on who holds time back)
        self._horizon = 0.0  # virtual time up to which the hub lets us run on (ADVANCE)
        self.releases = 0  # virtual time: times the hub released us
        self.advances = 0  # virtual time: deadlines we went on to inside a grant
        self._held: deque[can.Message] = deque()  # frames that came with a virtual release
        self._send_lock = threading.Lock()
        self._periodic_send_lock = threading.Lock()  # one send at a time for its cyclic tasks
        self._closed = False
        self._accept: frozenset[int] | None = None  # exact-identifier filter, hub-side too
        label = client_name or Path(sys.argv[0] or "python").name
        try:
            mode = wire.ClockMode[str(clock).upper()]
        except KeyError:
            raise can.CanInitializationError(
                f"clock={clock!r}: expected 'real' or 'virtual'"
            ) from None
        self.clock_mode = mode
        self._hello = wire.Hello(
            bool(receive_own_messages),
            os.getpid(),
            label,
            mode,
            bool(participant) and mode == wire.ClockMode.VIRTUAL,
            int(expect_participants),
            int(bitrate),
        )
        # A co-scheduled channel (canloop.embedded.in_process) has its hub in this process.
        scheduler = in_process.scheduler_for(name)
        self._local: in_process.LocalEnd | None = None
        if scheduler is not None:
            try:
                self._local, self.hub_pid, self.client_id, self.virtual_time = scheduler.connect(
                    self._hello
                )
            except ValueError as exc:
                raise can.CanInitializationError(str(exc)) from None
            self._sock = socket.socket(socket.AF_UNIX)  # never connected: only closed
        else:
            self._sock, self.hub_pid, self.client_id, self.virtual_time = _connect(
                name, self._hello, start_hub
            )
        self._records_read = 1  # the WELCOME
        # A virtual-time participant between two waits: sends are batched (see send()).
        self._lockstep = self._hello.participant
        self._outbuf = bytearray()
        self._sock_list = [self._sock]
        self._chunk = bytearray(_RECV_SIZE)
        self._chunk_view = memoryview(self._chunk)
        self._protocol = can.CanProtocol.CAN_FD
        super().__init__(channel=name, can_filters=can_filters, **kwargs)
        OPEN_BUSES.add(self)

    # -- python-can template methods -----------------------------------------------------
    def _send_periodic_internal(
        self,
        msgs: Sequence[can.Message] | can.Message,
        period: float,
        duration: float | None = None,
        autostart: bool = True,
        modifier_callback: Callable[[can.Message], None] | None = None,
    ) -> can.broadcastmanager.CyclicSendTaskABC:
        """python-can's thread-based cyclic task, but its first frame goes out at once
        (canloop/embedded/cyclic.py says why)."""
        return FirstFrameAtOnceCyclicTask(
            bus=self,
            lock=self._periodic_send_lock,
            messages=msgs,
            period=period,
            duration=duration,
            autostart=autostart,
            modifier_callback=modifier_callback,
        )

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info} is closed")
        if msg.dlc > 64 or (not msg.is_fd and msg.dlc > 8 and not msg.is_remote_frame):
            raise can.CanOperationError(f"frame 0x{msg.arbitration_id:X}: DLC {msg.dlc} too long")
        record = wire.encode_frame(msg)
        if self._lockstep:
            # The hub delivers nothing before we wait again, so frames can ride along with
            # the WAIT in one write: same stamps, same order, fewer system calls.
            with self._send_lock:
                self._outbuf += record
            return
        self._send_record(record, timeout)

    def _send_record(
        self, record: bytes, timeout: float | None = None, batched: bool = False
    ) -> None:
        """Send ``record``; ``batched``: after the frames batched for the next WAIT, taken
        under the same lock, so a batch goes out once even when a second thread (one that
        leaves virtual time while another waits) sends at the same moment."""
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info} is closed")
        try:
            # One lock so that records from several sending threads never interleave, and a
            # blocking socket so that a record is never half sent: a timeout is applied by
            # waiting for room *before* sending.
            with self._send_lock:
                if batched:
                    record = bytes(self._outbuf) + record
                    self._outbuf.clear()
                if self._local is not None:
                    self._local.send(record)
                    return
                if timeout is not None and not select.select([], [self._sock], [], timeout)[1]:
                    raise can.CanOperationError(
                        f"{self.channel_info}: send timed out after {timeout} s "
                        "(hub not keeping up)"
                    )
                self._sock.sendall(record)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: hub went away ({exc})") from exc

    def _apply_filters(self, filters: typechecking.CanFilters | None) -> None:
        """python-can's filters; exact identifiers go to the hub (see :func:`exact_keys`)."""
        keys = exact_keys(filters)
        if keys is None and self._accept is None:
            return  # the hub sends everything already (python-can's __init__ lands here)
        self._accept = keys
        record = wire.filter_records(keys)
        if self._lockstep:
            with self._send_lock:  # in order with the frames batched before the next WAIT
                self._outbuf += record
        else:
            self._send_record(record)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._held:
            return self._held.popleft(), True  # filtered when they were held
        size = wire.RECORD_SIZE
        if len(self._rxbuf) - self._rxpos < size:
            if self._lockstep and timeout == 0:
                # A running participant's frames all came with its release: nothing more
                # can be on the socket, so no need to ask the kernel.
                return None, False
            if not self._fill(timeout):
                return None, False
        while len(self._rxbuf) - self._rxpos >= size:  # past control records, filtered frames
            msg = self._take_record()
            if msg is not None:
                return msg, self._accept is not None
        return None, False

    def _take_record(self) -> can.Message | None:
        """The buffered record at the read position: a frame, or None for a control record
        or a frame the acceptance filter drops (one the hub sent before it had the filter)."""
        size = wire.RECORD_SIZE
        pos = self._rxpos
        self._rxpos = pos + size
        if self._rxbuf[pos] != wire.KIND_FRAME:
            self._control(bytes(self._rxbuf[pos : pos + size]))
            return None
        accept = self._accept
        if (
            accept is not None
            and not self._rxbuf[pos + 1] & wire.FLAG_ERROR
            and wire.record_filter_key(self._rxbuf, pos) not in accept
        ):
            return None
        msg = wire.decode_frame(memoryview(self._rxbuf)[pos : pos + size], self._name)
        if msg.timestamp > self.virtual_time and self.clock_mode:
            self.virtual_time = msg.timestamp
        return msg

    # -- virtual time --------------------------------------------------------------------
    def _control(self, record: bytes | memoryview) -> bool:
        """Handle a TIME / STALL record; True when it released a wait."""
        kind = record[0]
        if kind == wire.Kind.TIME:
            self.virtual_time = max(self.virtual_time, wire.HEADER.unpack_from(record)[5])
            self._horizon = wire.release_horizon(record)
            self.releases += 1
            return True
        if kind == wire.Kind.STALL:
            self.stall_notice = wire.control_text(record)
            self.stall_notices += 1
        return False

    def wait_virtual(
        self, deadline: float, stall_timeout: float | None = None
    ) -> can.Message | None:
        """Block until the hub releases us at ``deadline``; the first frame delivered
        meanwhile (the rest follow from ``recv``), or None.

        The hub hands a participant its frames together with its release, the way a
        periodic ECU task reads its CAN controller's receive buffer when it next runs; with
        no deadline (``inf``) every frame wakes it. Only for participants; the caller has
        consumed every frame already received.
        ``stall_timeout``: wall-clock seconds without progress before
        :class:`VirtualTimeStallError` names who holds the clock back.
        """
        if self.clock_mode != wire.ClockMode.VIRTUAL or not self._hello.participant:
            raise can.CanOperationError(f"{self.channel_info}: not a virtual-time participant")
        size = wire.RECORD_SIZE
        if (
            self.virtual_time < deadline <= self._horizon
            and not self._held
            and len(self._rxbuf) - self._rxpos < size
        ):
            self._advance(deadline)
            return None
        started = time.monotonic()
        self.stall_notice = ""
        held = self._held
        wait = wire.control_record(wire.Kind.WAIT, deadline, self._records_read)
        self._send_record(wait, batched=True)
        while True:
            if len(self._rxbuf) - self._rxpos < size:
                waited = time.monotonic() - started
                if stall_timeout is not None and waited > stall_timeout:
                    raise VirtualTimeStallError(
                        f"{self.channel_info}: virtual time has not advanced for "
                        f"{waited:.0f} s of wall time ({self.stall_notice or 'no notice'})"
                    )
                self._fill(1.0)
                continue
            pos = self._rxpos
            if self._rxbuf[pos] == wire.KIND_FRAME:
                msg = self._take_record()
                if msg is not None and (self._accept is not None or self._matches_filters(msg)):
                    if math.isinf(deadline):
                        return msg  # no deadline: the hub wakes us for each frame
                    held.append(msg)  # our mail, handed over with the release
                continue
            record = bytes(self._rxbuf[pos : pos + size])
            self._rxpos = pos + size
            if self._control(record):
                return held.popleft() if held else None
            # A STALL notice is information only: the hub sent it because it holds our
            # WAIT, and counts it in what we will have read by our next one. Sending the
            # WAIT again would race our release: a WAIT that reaches the hub after it
            # released us is stale, and one that ended our grant made the run depend on
            # the host's speed (issue 13: a lossy cloud run differed under load).

    def _advance(self, deadline: float) -> None:
        """Go on to ``deadline`` inside our release's horizon, without a round trip: every
        other participant waits until at least the horizon, so nothing can reach us before
        it. Our frames so far belong to the time we leave; the hub learns it from ADVANCE,
        batched with them. At the horizon itself others are released too, and only once the
        hub knows where we are: then the batch goes out now."""
        record = wire.control_record(wire.Kind.ADVANCE, deadline)
        if deadline >= self._horizon:
            self._send_record(record, batched=True)
        else:
            with self._send_lock:
                self._outbuf += record
        self.virtual_time = deadline
        self.advances += 1

    def leave_virtual_time(self) -> None:
        """Stop holding the clock back (a node that has finished; it may still listen)."""
        if self._lockstep and not self._closed:
            self._lockstep = False
            self._send_record(wire.control_record(wire.Kind.LEAVE), batched=True)

    def _fill(self, timeout: float | None) -> bool:
        """Read more records from the hub; False when ``timeout`` passed first."""
        size = wire.RECORD_SIZE
        if self._rxpos:
            del self._rxbuf[: self._rxpos]
            self._rxpos = 0
        if self._local is not None:
            return self._fill_local(self._local, timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(self._rxbuf) < size:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                # select() rather than poll(): microsecond timeouts keep periodic
                # transmission on time; poll() rounds up to whole milliseconds.
                if not select.select(self._sock_list, (), (), remaining)[0]:
                    return False
                # Into a preallocated buffer: recv(256 KiB) would mmap/munmap every call.
                n = self._sock.recv_into(self._chunk, _RECV_SIZE, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                continue
            except (OSError, ValueError) as exc:
                if self._closed:
                    raise can.CanOperationError(f"{self.channel_info} is closed") from exc
                raise can.CanOperationError(f"{self.channel_info}: hub went away ({exc})") from exc
            if not n:
                raise can.CanOperationError(f"{self.channel_info}: the hub closed the connection")
            self._rxbuf += self._chunk_view[:n]
            self._bytes_read += n
            self._records_read = self._bytes_read // size
        return True

    def _fill_local(self, end: in_process.LocalEnd, timeout: float | None) -> bool:
        """:meth:`_fill` on a co-scheduled channel: what the in-process hub has sent."""
        size = wire.RECORD_SIZE
        end.scheduler.checkpoint(end)
        while len(self._rxbuf) < size:
            data = end.take()
            if data:
                self._rxbuf += data
                self._bytes_read += len(data)
                self._records_read = self._bytes_read // size
                continue
            if end.closed:
                raise can.CanOperationError(f"{self.channel_info} is closed")
            try:
                if not end.wait(timeout):
                    return False
            except in_process.VirtualTimeDeadlockError as exc:
                raise VirtualTimeStallError(str(exc)) from None
        return True

    def shutdown(self) -> None:
        if self._closed:
            return
        self.stop_all_periodic_tasks()  # before the socket goes, not after (as BusABC does)
        if self._outbuf:
            with contextlib.suppress(can.CanError):
                self._send_record(b"", batched=True)
        self._closed = True
        OPEN_BUSES.discard(self)
        if self._local is not None:
            self._local.close()
        with contextlib.suppress(OSError):
            # Half-close first: the hub reads everything we sent before it sees EOF.
            self._sock.shutdown(socket.SHUT_WR)
        self._sock.close()
        super().shutdown()

    def deliver_to(self, callback: Callable[[can.Message], None]) -> None:
        """Co-scheduled channels only: every frame for this bus goes to ``callback`` as the
        hub sends it (on the hub's thread, in delivery order), instead of waiting to be read.
        A listener (the trace recorder) then needs no thread of its own, whose wake-ups
        would cost the lockstep's one thread its GIL for every frame."""
        if self._local is None:
            raise can.CanOperationError(f"{self.channel_info}: not co-scheduled")
        size = wire.RECORD_SIZE
        name = self._name

        def frames(payload: bytes | bytearray) -> None:
            view = memoryview(payload)
            for offset in range(0, len(payload), size):
                if payload[offset] == wire.KIND_FRAME:
                    callback(wire.decode_frame(view[offset : offset + size], name))

        self._local.sink = frames

    @property
    def records_read(self) -> int:
        """Records the hub has sent this bus (frames and control records): what the
        acceptance filter saves shows here."""
        return self._records_read

    @property
    def protocol(self) -> can.CanProtocol:
        return self._protocol

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        try:
            sockets = sorted(paths.runtime_dir().glob("*.sock"))
        except OSError:
            return []
        return [{"interface": "canloop", "channel": path.stem} for path in sockets]


def exact_keys(filters: typechecking.CanFilters | None) -> frozenset[int] | None:
    """The acceptance keys of ``filters`` when every filter names one exact identifier of a
    stated width (mask covering all 11 or 29 bits, ``extended`` given); else None (every
    frame comes, python-can applies the filters)."""
    if not filters:
        return None
    keys = set()
    for f in filters:
        extended = f.get("extended")
        if extended is None:
            return None
        full = 0x1FFFFFFF if extended else 0x7FF
        if f["can_mask"] & full != full:
            return None
        keys.add(wire.filter_key(f["can_id"] & full, bool(extended)))
    return frozenset(keys)


class VirtualTimeStallError(can.CanOperationError):
    """Virtual time stopped advancing (a participant hung or crashed)."""


def _connect(
    name: str, hello: wire.Hello, start_hub: bool
) -> tuple[socket.socket, int, int, float]:
    """Connect to the hub of ``name`` (starting it if needed) and do the handshake."""
    path = paths.socket_path(name)
    last_error: Exception | None = None
    for _attempt in range(CONNECT_ATTEMPTS):
        sock = _try_connect(path)
        if sock is None:
            if not start_hub:
                raise can.CanInitializationError(
                    f"no hub is running for embedded bus {name!r} (start one: canloop hub {name})"
                )
            sock = _start_hub_and_connect(name, hello)
        try:
            welcome = _handshake(sock, hello)
        except (OSError, ValueError) as exc:
            # The hub was exiting as we connected (idle exit race) — try again.
            sock.close()
            last_error = exc
            continue
        if welcome.clock != hello.clock or welcome.bitrate != hello.bitrate:
            sock.close()
            last_error = can.CanInitializationError(
                f"embedded bus {name!r} runs in {_mode(welcome.clock, welcome.bitrate)}, "
                f"this bus asked for {_mode(hello.clock, hello.bitrate)}"
            )
            # A hub of the other mode may be on its idle exit after an earlier run.
            time.sleep(broadcast_hub.MODE_RETRY_DELAY)
            continue
        return sock, welcome.hub_pid, welcome.client_id, welcome.time
    raise can.CanInitializationError(
        f"could not join embedded bus {name!r} after {CONNECT_ATTEMPTS} attempts: {last_error}"
    )


def _mode(clock: wire.ClockMode, bitrate: int) -> str:
    timing = f" with a {bitrate} bit/s timing model" if bitrate else ""
    return f"{clock.name.lower()} time{timing}"


def _try_connect(path: os.PathLike[str]) -> socket.socket | None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(os.fspath(path))
    except OSError as exc:
        sock.close()
        if exc.errno in (errno.ENOENT, errno.ECONNREFUSED):
            return None
        raise can.CanInitializationError(f"cannot connect to hub socket {path}: {exc}") from exc
    return sock


def _handshake(sock: socket.socket, hello: wire.Hello) -> wire.Welcome:
    sock.settimeout(HUB_START_TIMEOUT)
    sock.sendall(hello.encode())
    reply = b""
    while len(reply) < wire.RECORD_SIZE:
        chunk = sock.recv(wire.RECORD_SIZE - len(reply))
        if not chunk:
            raise ConnectionResetError("hub closed the connection during the handshake")
        reply += chunk
    sock.settimeout(None)
    return wire.Welcome.decode(reply)


def _start_hub_and_connect(name: str, hello: wire.Hello) -> socket.socket:
    """Spawn a hub for ``name`` (serialised by the bus lock) and connect to it."""
    path = paths.socket_path(name)
    with broadcast_hub.bus_lock(name):
        sock = _try_connect(path)  # another process may have started it meanwhile
        if sock is not None:
            return sock
        read_fd, write_fd = os.pipe()
        try:
            with paths.log_path(name).open("ab") as log_file:
                process = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "canloop.embedded.hub",
                        name,
                        "--idle-exit",
                        "0.5",
                        "--ready-fd",
                        str(write_fd),
                        "--lock-held-by-parent",
                        "--daemon",
                        "--clock",
                        hello.clock.name.lower(),
                        "--bitrate",
                        str(hello.bitrate),
                    ],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=log_file,
                    pass_fds=(write_fd,),
                    start_new_session=True,  # outlives a Ctrl-C to the bench; exits when idle
                )
                process.wait(HUB_START_TIMEOUT)  # the daemon's first half exits at once
            os.close(write_fd)
            write_fd = -1
            ready, _, _ = select.select([read_fd], [], [], HUB_START_TIMEOUT)
            line = os.read(read_fd, 4096) if ready else b""
        finally:
            os.close(read_fd)
            if write_fd >= 0:
                os.close(write_fd)
        if line.startswith(b"ERROR "):
            raise can.CanInitializationError(
                f"embedded bus {name!r}: {line[6:].decode(errors='replace').strip()}"
            )
        if not line.startswith(b"READY"):
            raise can.CanInitializationError(
                f"hub for embedded bus {name!r} did not start within {HUB_START_TIMEOUT} s; "
                f"see {paths.log_path(name)}"
            )
        sock = _try_connect(path)
        if sock is None:
            raise can.CanInitializationError(f"hub for {name!r} started but {path} refuses us")
        return sock
