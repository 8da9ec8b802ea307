"""The hub as time master: conservative lockstep virtual time for every node on one bus.

Each *participant* (a node whose :class:`~canloop.clock.VirtualClock` the hub drives) runs
until it has nothing left to do before some deadline, then sends WAIT(deadline). While any
participant is still running, time stands still. Once all are waiting:

1. frames sent at the current time ``T`` are delivered to every receiver, stamped ``T``, in
   a fixed order (by arbitration ID — the order CAN arbitration gives — then sender name and
   send order), so the same run yields the same trace byte for byte whatever the OS
   scheduler did. Listeners get them at once; a participant gets them in its mailbox,
   handed over with its next release — as a periodic ECU task reads its controller's
   receive buffer when it next runs — so it wakes once per deadline, not once per frame
   (a participant without any deadline is woken by each delivery instead);
2. with no frame left to deliver, time jumps to the earliest deadline and those
   participants are released with their mail and TIME(T).

A participant released alone gets a *horizon* with its release: the next deadline of any
other participant. Nothing can reach it before then, so it runs its own deadlines up to the
horizon without a round trip (wire ADVANCE), its frames tagged with the time of the step
that sent them; a frame from anyone else arriving meanwhile (a listener that sends, a node
just joining) is held and counts as sent at the granted participant's time when the grant
ends. The schedule, the stamps and the delivery order are those of the plain barrier, step
for step (the bench's trace is byte-identical with grants off: ``CANLOOP_VIRTUAL_GRANTS=0``,
a developer's switch); what goes is a process wake per skipped release. No grants with the
bus timing model, or while a participant without a deadline waits for frames.

A frame sent at ``t`` therefore reaches every receiver before any node runs past ``t``
(conservative synchronisation, as in dSPACE VEOS or an HLA time-regulating federation);
execution itself takes no virtual time. Listeners that are not participants (loggers,
testers) see the same virtual timestamps and never hold the clock back.

Time holds at 0 until ``expect_participants`` (from the bench's HELLO) have joined, so a
slow process start cannot shift anyone's schedule. A waiting participant is told, every few
seconds of wall time without progress, who is still running (STALL), so a hung node is
named instead of freezing the bench silently.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import time

from canloop.embedded import wire
from canloop.embedded.broadcast_hub import Client, Hub, frame_key
from canloop.frame_bits import ERROR_FRAME_BITS, classic_frame_bits, frame_bits

log = logging.getLogger("canloop.hub")

FD_DATA_BITRATE = 2_000_000  # bit/s of a CAN FD data phase with bit-rate switching
STALL_NOTICE = 2.0  # s of wall time without progress before waiting participants hear why
# A developer's switch, as GRANTS_ENV: seconds for STALL_NOTICE. Notices every millisecond
# show that they never change a run (tests/test_virtual_time.py).
STALL_NOTICE_ENV = "CANLOOP_STALL_NOTICE_S"
_UNBOUNDED = 1 << 62  # participants must never lose a frame: that would break determinism
_COUNT_MASK = 0xFFFFFFFF
GRANTS_ENV = "CANLOOP_VIRTUAL_GRANTS"  # "0": release every deadline through the hub

# (send time, (arbitration priority, extended, sender name, sender id, sequence), record,
# sender, acceptance key or None for an error frame). Tuples sort in delivery order as they
# are: the sequence makes every key unique, so the comparison never reaches the record.
Pending = tuple[float, tuple[int, int, str, int, int], bytearray, "Client", int | None]


class VirtualHub(Hub):
    clock = wire.ClockMode.VIRTUAL
    fast_path = False  # every frame goes through the scheduler

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.max_queue_bytes = _UNBOUNDED
        self.time = 0.0
        self.expected = 0
        self.joined_participants = 0
        self.participants: dict[Client, None] = {}  # insertion-ordered set
        self.waiting: dict[Client, float] = {}  # blocked participants -> deadline
        # Frames for a waiting participant, handed over with its release: one wake per
        # deadline instead of one per delivery (most of the lockstep's cost).
        self.mailboxes: dict[Client, list[bytes | bytearray]] = {}
        self.pending: list[Pending] = []
        # The timing model's bus: the frame on the wire (end time, frame) and when it is free.
        self.on_wire: tuple[float, Pending] | None = None
        # The participant running on a grant (see the module docstring), its horizon, the
        # time of the step it is in, and what others sent meanwhile.
        self.granted: Client | None = None
        self.grant_horizon = 0.0
        self.granted_time = 0.0
        self.held_during_grant: list[tuple[bytearray, Client]] = []
        self.self_released: set[Client] = set()  # went on by ADVANCE: no TIME to send
        self.grants = os.environ.get(GRANTS_ENV, "1") != "0"
        self.stall_notice = _seconds_from_env(STALL_NOTICE_ENV, STALL_NOTICE)
        self.grants_given = 0
        self.bus_free_at = 0.0
        self._sequence = 0
        self._last_progress = time.monotonic()
        self._last_notice = 0.0
        self.releases = 0

    def now(self) -> float:
        return self.time

    def _shutdown(self) -> None:
        log.info(
            "hub %s: virtual time %.3f s, %d releases, %d of them with a grant",
            self.name,
            self.time,
            self.releases,
            self.grants_given,
        )
        super()._shutdown()

    # -- membership ----------------------------------------------------------------------
    def _joined(self, client: Client) -> None:
        hello = client.hello
        assert hello is not None
        self.expected = max(self.expected, hello.expect_participants)
        if hello.participant:
            self.participants[client] = None
            self.joined_participants += 1

    def _left(self, client: Client) -> None:
        self._end_grant(client)
        self.participants.pop(client, None)
        self.waiting.pop(client, None)  # frames it sent before leaving are still delivered
        self.mailboxes.pop(client, None)

    def _stop_participating(self, client: Client) -> None:
        self._end_grant(client)
        self.participants.pop(client, None)
        self.waiting.pop(client, None)
        mail = self.mailboxes.pop(client, None)
        if mail:  # it still listens
            self._enqueue(client, b"".join(mail), len(mail))

    # -- records -------------------------------------------------------------------------
    def _records(self, client: Client, chunk: bytearray) -> None:
        size = wire.RECORD_SIZE
        view = memoryview(chunk)
        for offset in range(0, len(chunk), size):
            kind = chunk[offset]
            if kind == wire.KIND_FRAME:
                record = bytearray(view[offset : offset + size])
                client.frames_in += 1
                if self.granted is None:
                    self._add_pending(self.time, record, client)
                elif client is self.granted:
                    self._add_pending(self.granted_time, record, client)
                else:  # sent while a grant runs: counts as sent when it ends
                    if not self.held_during_grant:  # rare (a listener that sends): say so
                        log.info(
                            "hub %s: frame from %s held during the grant of %s",
                            self.name,
                            client.label(),
                            self.granted.label(),
                        )
                    self.held_during_grant.append((record, client))
            elif kind == wire.Kind.WAIT:
                if client not in self.participants:
                    continue
                _k, _f, _l, _r, count, deadline = wire.HEADER.unpack_from(chunk, offset)
                if count != client.records_out & _COUNT_MASK:
                    # Records it has not read yet will wake it anyway: it is still running,
                    # and this WAIT changes nothing (not even a grant it has: it may still
                    # go on by ADVANCE once it reads its release).
                    continue
                if self.granted is not None and client is not self.granted:
                    # A node joining: not before the horizon.
                    deadline = max(deadline, self.grant_horizon)
                self._end_grant(client)  # it blocks now, whatever it went on to
                self.waiting[client] = deadline
            elif kind == wire.Kind.ADVANCE:
                deadline = wire.HEADER.unpack_from(chunk, offset)[5]
                if client is not self.granted or not (
                    self.granted_time < deadline <= self.grant_horizon
                ):
                    self._drop_client(
                        client,
                        f"protocol error: ADVANCE to {deadline:.6f} s outside its grant",
                    )
                    return
                self.granted_time = deadline
                self.waiting[client] = deadline
                self.self_released.add(client)
            elif kind == wire.Kind.LEAVE:
                self._stop_participating(client)
            elif kind == wire.Kind.FILTER:
                self._set_filter(client, chunk, offset)
            else:
                self._drop_client(client, f"protocol error: record kind {kind}")
                return

    def _add_pending(self, sent: float, record: bytearray, sender: Client) -> None:
        """Queue a frame sent at ``sent``, stamped now: its stamp is its send time (the
        timing model restamps it with its end of frame)."""
        key = (
            *arbitration_key(int.from_bytes(record[4:8], "little"), record[1] & wire.FLAG_EXTENDED),
            sender.name,
            sender.client_id,
            self._sequence,
        )
        self._sequence += 1
        wire.STAMP.pack_into(record, wire.TIMESTAMP_OFFSET, sent)
        self.pending.append((sent, key, record, sender, frame_key(record)))

    # -- grants ----------------------------------------------------------------------------
    def _end_grant(self, client: Client) -> None:
        """``client`` blocks or leaves: it no longer runs on by itself, and its grant (if it
        has one) is over — what others sent meanwhile counts as sent at the time it got to."""
        self.self_released.discard(client)
        if client is not self.granted:
            return
        self.granted = None
        for record, sender in self.held_during_grant:
            self._add_pending(self.granted_time, record, sender)
        self.held_during_grant = []

    def _horizon(self, client: Client) -> float:
        """How far ``client``, released alone now, may run on: to the next deadline of
        anyone else, and no further than a frame sent but not yet delivered (one from an
        instant a float ulp from this one, which it must see past there). No grant when a
        deadline-free participant could answer its frames at once, with the timing model,
        or when nobody else is there to bound it."""
        if not self.grants or self.bitrate or client.receive_own:
            return self.time
        others = [d for c, d in self.waiting.items() if c is not client]
        if len(others) != len(self.participants) - 1 or not others:
            return self.time
        if not all(math.isfinite(d) for d in others):  # woken by frames, it answers at once
            return self.time
        return min([*others, *(p[0] for p in self.pending)])

    # -- the scheduler -------------------------------------------------------------------
    def _after_events(self) -> None:
        while len(self.waiting) == len(self.participants):
            if self.joined_participants < self.expected:
                break  # hold time until the bench's whole cast is on the bus
            deadline = min(self.waiting.values(), default=math.inf)
            if self.bitrate:
                if self._transmit_until(deadline):
                    continue
            elif self.pending and self._deliver_before(deadline):
                continue
            if not self.waiting or math.isinf(deadline):
                break  # nobody needs time (a deadlock the STALL notice reports)
            self.time = max(self.time, deadline)
            due = [client for client, wake in self.waiting.items() if wake <= self.time]
            for client in due:
                del self.waiting[client]
            for client in due:
                self._release(client, alone=len(due) == 1)
            self._last_progress = time.monotonic()
        self._notice_stall()

    def _release(self, client: Client, alone: bool) -> None:
        mail = self.mailboxes.pop(client, [])
        if client in self.self_released:  # it went on by itself (ADVANCE) and runs already
            self.self_released.discard(client)
            if mail:  # cannot happen: all others waited and its echoes are not granted
                self._drop_client(client, "internal error: mail for a granted participant")
            return
        horizon = self._horizon(client) if alone else self.time
        if horizon > self.time:
            self.granted, self.grant_horizon, self.granted_time = client, horizon, self.time
            self.grants_given += 1
            release = wire.control_record(wire.Kind.TIME, self.time, horizon=horizon)
        else:
            release = wire.control_record(wire.Kind.TIME, self.time)
        self._enqueue(client, b"".join([*mail, release]), frames=len(mail))
        self.releases += 1

    def _deliver_before(self, deadline: float) -> bool:
        """Deliver the pending frames sent before ``deadline`` — or at the present instant,
        which a participant waiting for the present time is woken again to read — in time
        and bus order; True when there were any. (Frames sent at ``deadline`` by a
        participant that went on to it wait: those released then must not see them.)"""
        now = self.time
        ready: list[Pending] = []
        later: list[Pending] = []
        for p in self.pending:
            (ready if p[0] < deadline or p[0] <= now else later).append(p)
        if not ready:
            return False
        self.pending = later
        ready.sort()  # time, then bus order (see Pending)
        self._deliver(ready)
        return True

    # -- the bus timing model (bitrate > 0) ----------------------------------------------
    def _transmit_until(self, deadline: float) -> bool:
        """Move the bus on: start the winner of arbitration when the bus is idle, finish the
        frame on the wire if it ends before ``deadline``. True when something happened."""
        if self.on_wire is None and self.pending:
            # Arbitration among every frame waiting when the bus falls idle: lowest ID wins.
            winner = min(self.pending, key=lambda p: p[1])
            self.pending.remove(winner)
            start = max(self.time, self.bus_free_at)
            self.on_wire = (start + self._duration(winner[2]), winner)
        if self.on_wire is None or self.on_wire[0] > deadline:
            return False
        end, (_sent, key, record, sender, accept_key) = self.on_wire
        self.on_wire = None
        self.time = self.bus_free_at = end
        wire.STAMP.pack_into(record, wire.TIMESTAMP_OFFSET, end)  # its end, as a controller does
        self._deliver([(end, key, record, sender, accept_key)])
        return True

    def _duration(self, record: bytes | bytearray) -> float:
        return frame_duration(record, self.bitrate)

    def _deliver(self, batch: list[Pending]) -> None:
        """Frames that have just been on the bus, in bus order, stamped with the time they
        were sent (the timing model: their end of frame), to every receiver."""
        self.frames_forwarded += len(batch)
        records = [p[2] for p in batch]
        senders = [p[3] for p in batch]
        keys = [p[4] for p in batch]
        # Once per batch and receiver, not per frame and receiver: with every node, the
        # recorder and the bench on the bus this loop runs for each frame several times.
        for receiver in self._receivers:
            accept = receiver.accept
            if receiver.receive_own and receiver in senders:
                parts = self._parts_with_echo(receiver, records, senders, keys)
            elif accept is None:
                parts = [r for r, s in zip(records, senders, strict=True) if s is not receiver]
            else:
                parts = [
                    r
                    for r, s, k in zip(records, senders, keys, strict=True)
                    if s is not receiver and (k is None or k in accept)
                ]
            if not parts:
                continue
            if math.isfinite(self.waiting.get(receiver, math.inf)):
                self.mailboxes.setdefault(receiver, []).extend(parts)
            else:  # a listener, or a participant without a deadline: it reads them now
                self._enqueue(receiver, b"".join(parts), len(parts))
                self.waiting.pop(receiver, None)
        self._last_progress = time.monotonic()

    @staticmethod
    def _parts_with_echo(
        receiver: Client,
        records: list[bytearray],
        senders: list[Client],
        keys: list[int | None],
    ) -> list[bytes | bytearray]:
        """The batch for a receiver that sent some of it and wants its own frames back
        (flagged as echoes, unfiltered), in bus order. ``keys``: the records' acceptance
        keys."""
        parts: list[bytes | bytearray] = []
        for k, (record, sender) in enumerate(zip(records, senders, strict=True)):
            if sender is receiver:
                echo = bytearray(record)
                echo[1] |= wire.FLAG_ECHO
                parts.append(echo)
            elif receiver.accepts(keys[k]):
                parts.append(record)
        return parts

    def _notice_stall(self) -> None:
        now = time.monotonic()
        if not self.waiting or now - self._last_progress < self.stall_notice:
            return
        if now - self._last_notice < self.stall_notice:
            return
        self._last_notice = now
        running = [c.name for c in self.participants if c not in self.waiting]
        if self.joined_participants < self.expected:
            why = f"waiting for participants: {self.joined_participants} of {self.expected} joined"
        elif running:
            why = "still running: " + ",".join(running)
        else:
            why = "no participant has a deadline"
        log.warning("hub %s: virtual time stuck at %.6f s (%s)", self.name, self.time, why)
        notice = wire.control_record(wire.Kind.STALL, self.time, text=why)
        for client in self.waiting:
            if client not in self.self_released:  # it is not blocked: it runs on a grant
                self._enqueue(client, notice, frames=0)


def _seconds_from_env(name: str, default: float) -> float:
    text = os.environ.get(name)
    if text is None:
        return default
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value > 0 and math.isfinite(value)):
        log.warning("%s=%r is not a number of seconds > 0: %g s it is", name, text, default)
        return default
    return value


def frame_duration(record: bytes | bytearray, bitrate: int) -> float:
    """Seconds a frame record occupies a bus of ``bitrate`` bit/s (exact stuff bits)."""
    flags, length = record[1], record[2]
    if flags & wire.FLAG_ERROR:
        return ERROR_FRAME_BITS / bitrate
    arbitration_id = int.from_bytes(record[4:8], "little")
    data = bytes(record[wire.HEADER.size : wire.HEADER.size + length])
    if flags & wire.FLAG_FD:
        fd = frame_bits(
            arbitration_id,
            data,
            extended=bool(flags & wire.FLAG_EXTENDED),
            fd=True,
            bitrate_switch=bool(flags & wire.FLAG_BRS),
            error_state_indicator=bool(flags & wire.FLAG_ESI),
        )
        return fd.duration(bitrate, FD_DATA_BITRATE)
    extended, remote = bool(flags & wire.FLAG_EXTENDED), bool(flags & wire.FLAG_REMOTE)
    return _classic_bits(arbitration_id, data, extended, remote) / bitrate


def arbitration_key(arbitration_id: int, extended: int) -> tuple[int, int]:
    """Bus priority, smaller wins: the 11-bit base identifier first; on an equal base a
    standard frame wins over an extended one (its RTR/IDE bits are dominant where the
    extended frame's SRR/IDE are recessive); then the 18-bit extension."""
    if extended:
        return (arbitration_id >> 18) << 19 | 1 << 18 | (arbitration_id & 0x3FFFF), 1
    return arbitration_id << 19, 0


@functools.lru_cache(maxsize=1 << 16)
def _classic_bits(arbitration_id: int, data: bytes, extended: bool, remote: bool) -> int:
    # Periodic frames often repeat their payload (heartbeats, steady signals): cache.
    return classic_frame_bits(arbitration_id, data, extended=extended, remote=remote)
