"""A UDS server (ISO 14229-1) as a pure state machine: request bytes and time in, replies out.

No bus, no threads, no clock of its own: :meth:`UdsServer.handle` takes one complete
request (ISO-TP has reassembled it) and the time, and returns what to send now;
:meth:`UdsServer.poll` returns what falls due later (a long routine's final answer after
ResponsePending, the S3 session timeout). What it may read or change in its ECU goes
through :class:`EcuAccess`. That is how it is unit-tested without a bus, driven by
udsoncan's own client, and how it runs unchanged in a node on any bus.

Checks run in ISO 14229-1:2013's order (7.5, figures 5 and 6): service supported (0x11),
in the active session (0x7F), security (0x33); then, for services with a sub-function, the
minimum length (0x13), sub-function supported (0x12), in the active session (0x7E),
security (0x33), sequence (0x24); then the service's own checks (length 0x13, conditions
0x22, range 0x31, ...). A functionally addressed request gets no 0x11, 0x12, 0x31, 0x7E
or 0x7F answer, and the suppressPosRspMsgIndicationBit suppresses a positive answer only.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from canloop.diag import security
from canloop.diag.description import ISOTP_MAX_MESSAGE, SESSIONS, DiagDescription, Did
from canloop.diag.fault_memory import AVAILABILITY_MASK, FaultMemory

DEFAULT, PROGRAMMING, EXTENDED = SESSIONS["default"], SESSIONS["programming"], SESSIONS["extended"]
ALL_SESSIONS = frozenset(SESSIONS.values())

# Negative response codes used here (ISO 14229-1 Annex A.1).
GENERAL_REJECT = 0x10
SERVICE_NOT_SUPPORTED = 0x11
SUBFUNCTION_NOT_SUPPORTED = 0x12
INCORRECT_LENGTH = 0x13
RESPONSE_TOO_LONG = 0x14
BUSY_REPEAT_REQUEST = 0x21
CONDITIONS_NOT_CORRECT = 0x22
REQUEST_SEQUENCE_ERROR = 0x24
REQUEST_OUT_OF_RANGE = 0x31
SECURITY_ACCESS_DENIED = 0x33
INVALID_KEY = 0x35
EXCEEDED_ATTEMPTS = 0x36
TIME_DELAY_NOT_EXPIRED = 0x37
RESPONSE_PENDING = 0x78
SUBFUNCTION_NOT_IN_SESSION = 0x7E
SERVICE_NOT_IN_SESSION = 0x7F
# Not sent on a functionally addressed request (ISO 14229-1 7.5.2 / 7.5.3).
SILENT_WHEN_FUNCTIONAL = frozenset(
    {
        SERVICE_NOT_SUPPORTED,
        SUBFUNCTION_NOT_SUPPORTED,
        REQUEST_OUT_OF_RANGE,
        SUBFUNCTION_NOT_IN_SESSION,
        SERVICE_NOT_IN_SESSION,
    }
)
SUPPRESS_POSITIVE = 0x80
ALL_DTCS = 0xFFFFFF
DTC_FORMAT_ISO14229 = 0x01
EXTENDED_RECORD = 0x01
SNAPSHOT_RECORD = 0x01


class _NegativeResponseError(Exception):
    def __init__(self, code: int) -> None:
        self.code = code


@dataclass
class EcuAccess:
    """What the server may read and do in its ECU. Every hook has a harmless default, so a
    test can give only what it checks."""

    value: Callable[[str], float] = lambda source: 0.0  # live data, by DID source
    calibration: dict[str, float] = field(default_factory=dict)  # writable DIDs' values
    blocks: dict[str, bytes] = field(default_factory=dict)  # block DIDs' bytes (ECU's NVRAM)
    reset: Callable[[int], None] = lambda kind: None  # after the positive reply
    communication: Callable[[bool, bool], None] = lambda rx, tx: None  # normal messages
    routine_result: Callable[[int], bytes] = lambda ident: b"\x00"  # its status record
    seed: Callable[[], bytes] = security.new_seed


@dataclass
class _Pending:
    """A long routine: ResponsePending until ``done_at``, then its final reply."""

    sid: int
    done_at: float
    final: bytes
    next_pending_at: float


@dataclass
class _SecurityState:
    unlocked: int = 0  # level, 0: locked
    seed_level: int = 0  # a seed is out for this level
    seed: bytes = b""
    attempts: int = 0
    delay_until: float = 0.0


class UdsServer:
    """One ECU's UDS server. Not thread-safe: its node calls it from its loop."""

    # sid: (sessions it is supported in, has a sub-function)
    SERVICES: Mapping[int, tuple[frozenset[int], bool]] = {
        0x10: (ALL_SESSIONS, True),
        0x11: (ALL_SESSIONS, True),
        0x14: (frozenset({DEFAULT, EXTENDED}), False),
        0x19: (frozenset({DEFAULT, EXTENDED}), True),
        0x22: (ALL_SESSIONS, False),
        0x27: (frozenset({PROGRAMMING, EXTENDED}), True),
        0x28: (frozenset({EXTENDED}), True),
        0x2E: (frozenset({EXTENDED}), False),
        0x31: (frozenset({EXTENDED}), True),
        0x3E: (ALL_SESSIONS, True),
        0x85: (frozenset({EXTENDED}), True),
    }
    # sid: {sub-function: sessions}; the ones not listed are not supported.
    SUBFUNCTIONS: Mapping[int, Mapping[int, frozenset[int]]] = {
        0x10: {DEFAULT: ALL_SESSIONS, PROGRAMMING: ALL_SESSIONS, EXTENDED: ALL_SESSIONS},
        0x11: {0x01: ALL_SESSIONS, 0x03: frozenset({PROGRAMMING, EXTENDED})},  # hard, soft
        0x19: dict.fromkeys((0x01, 0x02, 0x04, 0x06, 0x0A), ALL_SESSIONS),
        0x28: {0x00: ALL_SESSIONS, 0x01: ALL_SESSIONS, 0x02: ALL_SESSIONS, 0x03: ALL_SESSIONS},
        0x31: {0x01: ALL_SESSIONS, 0x02: ALL_SESSIONS, 0x03: ALL_SESSIONS},
        0x3E: {0x00: ALL_SESSIONS},
        0x85: {0x01: ALL_SESSIONS, 0x02: ALL_SESSIONS},
    }
    # ReadDTCInformation reports always answer (its sub-function has no suppress bit here).
    NO_SUPPRESS = frozenset({0x19})

    def __init__(
        self,
        description: DiagDescription,
        memory: FaultMemory,
        ecu: EcuAccess | None = None,
    ) -> None:
        self.description = description
        self.memory = memory
        self.ecu = ecu or EcuAccess()
        self.session = DEFAULT
        self.security = _SecurityState()
        self.rx_enabled = self.tx_enabled = True
        self._last_request = 0.0
        self._pending: _Pending | None = None
        self._started: dict[int, bool] = {}  # routines started and not stopped
        self._results: dict[int, bytes] = {}
        self.subfunctions = dict(self.SUBFUNCTIONS)
        self.subfunctions[0x27] = {
            sub: ALL_SESSIONS
            for level in description.security
            for sub in (2 * level - 1, 2 * level)
        }

    # -- the two entry points -------------------------------------------------------------

    def handle(self, request: bytes, now: float, *, functional: bool = False) -> list[bytes]:
        """The replies to send now for one complete request (none, one, or 0x78 first)."""
        if not request:
            return []
        self._last_request = now
        sid = request[0]
        try:
            if self._pending is not None:
                raise _NegativeResponseError(BUSY_REPEAT_REQUEST)
            positive = self._dispatch(sid, request, now)
        except _NegativeResponseError as negative:
            if functional and negative.code in SILENT_WHEN_FUNCTIONAL:
                return []
            reply = bytes([0x7F, sid, negative.code])
            return [reply]
        if positive is None:  # ResponsePending: the final reply comes from poll()
            return [bytes([0x7F, sid, RESPONSE_PENDING])]
        if self._suppressed(sid, request):
            return []
        return [positive]

    def poll(self, now: float) -> list[bytes]:
        """What falls due by ``now``: a routine's final reply (or another ResponsePending
        while it runs), and the S3 timeout back to the default session."""
        out: list[bytes] = []
        pending = self._pending
        if pending is not None:
            if now >= pending.done_at:
                self._pending = None
                out.append(pending.final)  # sent even with the suppress bit (A.1, NRC 0x78)
            elif now >= pending.next_pending_at:
                pending.next_pending_at = now + 0.8 * self.description.p2_star_s
                out.append(bytes([0x7F, pending.sid, RESPONSE_PENDING]))
            self._last_request = now  # the server is busy: S3 does not run
        elif self.session != DEFAULT and now - self._last_request >= self.description.s3_s:
            self._to_default()
        return out

    def next_poll(self) -> float:
        """When :meth:`poll` next has something to do (inf: nothing pending)."""
        if self._pending is not None:
            return min(self._pending.done_at, self._pending.next_pending_at)
        if self.session != DEFAULT:
            return self._last_request + self.description.s3_s
        return float("inf")

    # -- the checks of figures 5 and 6, then each service -----------------------------------

    def _dispatch(self, sid: int, request: bytes, now: float) -> bytes | None:
        known = self.SERVICES.get(sid)
        if known is None:
            raise _NegativeResponseError(SERVICE_NOT_SUPPORTED)
        sessions, has_subfunction = known
        if self.session not in sessions:
            raise _NegativeResponseError(SERVICE_NOT_IN_SESSION)
        if has_subfunction:
            if len(request) < 2:
                raise _NegativeResponseError(INCORRECT_LENGTH)
            sub = request[1] & ~SUPPRESS_POSITIVE
            allowed = self.subfunctions[sid].get(sub)
            if allowed is None:
                raise _NegativeResponseError(SUBFUNCTION_NOT_SUPPORTED)
            if self.session not in allowed:
                raise _NegativeResponseError(SUBFUNCTION_NOT_IN_SESSION)
        handler: Callable[[bytes, float], bytes | None] = getattr(self, f"_service_{sid:02x}")
        return handler(request, now)

    def _suppressed(self, sid: int, request: bytes) -> bool:
        has_subfunction = self.SERVICES[sid][1]
        return (
            has_subfunction
            and sid not in self.NO_SUPPRESS
            and len(request) > 1
            and bool(request[1] & SUPPRESS_POSITIVE)
        )

    @staticmethod
    def _length(request: bytes, expected: int) -> None:
        if len(request) != expected:
            raise _NegativeResponseError(INCORRECT_LENGTH)

    # 0x10 DiagnosticSessionControl
    def _service_10(self, request: bytes, now: float) -> bytes:
        self._length(request, 2)
        sub = request[1] & ~SUPPRESS_POSITIVE
        if sub == PROGRAMMING and self.session == DEFAULT:
            raise _NegativeResponseError(CONDITIONS_NOT_CORRECT)  # programming only from extended
        if sub == DEFAULT:
            self._to_default()
        else:
            if sub != self.session:
                self.security = _SecurityState(delay_until=self.security.delay_until)
            self.session = sub
        p2_ms = round(self.description.p2_s * 1e3)
        p2_star_10ms = round(self.description.p2_star_s * 100)
        return bytes([0x50, sub]) + struct.pack(">HH", p2_ms, p2_star_10ms)

    def _to_default(self) -> None:
        """Back to the default session: locked, normal communication and DTC setting on."""
        self.session = DEFAULT
        self.security = _SecurityState(delay_until=self.security.delay_until)
        if not (self.rx_enabled and self.tx_enabled):
            self.rx_enabled = self.tx_enabled = True
            self.ecu.communication(True, True)
        self.memory.frozen = False

    # 0x11 ECUReset
    def _service_11(self, request: bytes, now: float) -> bytes:
        self._length(request, 2)
        sub = request[1] & ~SUPPRESS_POSITIVE
        self._to_default()
        self._started.clear()
        self.ecu.reset(sub)
        return bytes([0x51, sub])

    # 0x14 ClearDiagnosticInformation
    def _service_14(self, request: bytes, now: float) -> bytes:
        self._length(request, 4)
        group = int.from_bytes(request[1:4], "big")
        if group == ALL_DTCS:
            self.memory.clear()
        elif group in self.description.dtcs:
            self.memory.clear([group])
        else:
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        return b"\x54"

    # 0x19 ReadDTCInformation
    def _service_19(self, request: bytes, now: float) -> bytes:
        sub = request[1] & ~SUPPRESS_POSITIVE
        head = bytes([0x59, sub])
        if sub in (0x01, 0x02):
            self._length(request, 3)
            found = self.memory.matching(request[2])
            if sub == 0x01:
                return (
                    head
                    + bytes([AVAILABILITY_MASK, DTC_FORMAT_ISO14229])
                    + struct.pack(">H", len(found))
                )
            return head + bytes([AVAILABILITY_MASK]) + b"".join(_dtc(c, s) for c, s in found)
        if sub == 0x0A:
            self._length(request, 2)
            return (
                head
                + bytes([AVAILABILITY_MASK])
                + b"".join(_dtc(c, s) for c, s in self.memory.supported())
            )
        self._length(request, 6)
        code, record = int.from_bytes(request[2:5], "big"), request[5]
        if code not in self.description.dtcs:
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        entry = _dtc(code, self.memory.status(code))
        if sub == 0x04:
            if record not in (SNAPSHOT_RECORD, 0xFF):
                raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
            return head + entry + self._snapshot(code)
        if record not in (EXTENDED_RECORD, 0xFF):
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        return head + entry + bytes([EXTENDED_RECORD]) + self.memory.extended_data(code)

    def _snapshot(self, code: int) -> bytes:
        values = self.memory.records[code].snapshot
        if values is None:
            return b""  # no record taken yet: the DTC and its status only
        dids = self.description.fault_memory.snapshot_dids
        out = bytes([SNAPSHOT_RECORD, len(dids)])
        for ident in dids:
            did = self.description.dids[ident]
            out += struct.pack(">H", ident) + did.codec.encode(values.get(f"{ident:04X}", 0.0))
        return out

    # 0x22 ReadDataByIdentifier
    def _service_22(self, request: bytes, now: float) -> bytes:
        count, odd = divmod(len(request) - 1, 2)
        if count == 0 or odd or count > self.description.max_dids_per_request:
            raise _NegativeResponseError(INCORRECT_LENGTH)
        out = b"\x62"
        for index in range(count):
            ident = int.from_bytes(request[1 + 2 * index : 3 + 2 * index], "big")
            did = self.description.dids.get(ident)
            if did is None or self.session not in did.read_sessions:
                continue  # one supported DID is enough (ISO 14229-1 10.2.5)
            out += struct.pack(">H", ident) + self._read(did)
        if len(out) == 1:
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        if len(out) > ISOTP_MAX_MESSAGE:  # several large DIDs at once: more than ISO-TP carries
            raise _NegativeResponseError(RESPONSE_TOO_LONG)
        return out

    def _read(self, did: Did) -> bytes:
        if did.ident == 0xF186:  # ActiveDiagnosticSessionDataIdentifier
            return bytes([self.session])
        if did.value is not None:
            return did.codec.encode(did.value)
        if did.calibration is not None:
            return did.codec.encode(self.ecu.calibration[did.calibration])
        if did.block is not None:
            erased = b"\xff" * did.codec.size  # never written: reads as erased flash does
            return did.codec.encode(self.ecu.blocks.get(did.block, erased))
        assert did.source is not None
        return did.codec.encode(self.ecu.value(did.source))

    # 0x27 SecurityAccess
    def _service_27(self, request: bytes, now: float) -> bytes:
        sub = request[1] & ~SUPPRESS_POSITIVE
        level = (sub + 1) // 2
        state = self.security
        spec = self.description.security[level]
        if sub % 2:  # requestSeed
            self._length(request, 2)
            if now < state.delay_until:
                raise _NegativeResponseError(TIME_DELAY_NOT_EXPIRED)
            if state.unlocked == level:
                return bytes([0x67, sub]) + bytes(security.SEED_LENGTH)  # already unlocked
            state.seed_level, state.seed = level, self.ecu.seed()
            return bytes([0x67, sub]) + state.seed
        # sendKey
        if state.seed_level != level:
            raise _NegativeResponseError(REQUEST_SEQUENCE_ERROR)
        self._length(request, 2 + security.KEY_LENGTH)
        expected = security.key_for(spec.secret, level, state.seed)
        state.seed_level = 0  # a seed answers one key
        if request[2:] != expected:
            state.attempts += 1
            if state.attempts >= spec.max_attempts:
                state.attempts = 0
                state.delay_until = now + spec.delay_s
                raise _NegativeResponseError(EXCEEDED_ATTEMPTS)
            raise _NegativeResponseError(INVALID_KEY)
        state.attempts = 0
        state.unlocked = level
        return bytes([0x67, sub])

    # 0x28 CommunicationControl
    def _service_28(self, request: bytes, now: float) -> bytes:
        self._length(request, 3)
        sub = request[1] & ~SUPPRESS_POSITIVE
        communication_type = request[2] & 0x03
        if communication_type not in (0x01, 0x03):  # normal messages (and NM: we have none)
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        self.rx_enabled = sub in (0x00, 0x01)
        self.tx_enabled = sub in (0x00, 0x02)
        self.ecu.communication(self.rx_enabled, self.tx_enabled)
        return bytes([0x68, sub])

    # 0x2E WriteDataByIdentifier
    def _service_2e(self, request: bytes, now: float) -> bytes:
        if len(request) < 3:
            raise _NegativeResponseError(INCORRECT_LENGTH)
        ident = int.from_bytes(request[1:3], "big")
        did = self.description.dids.get(ident)
        if did is None or not did.writable or self.session not in did.write_sessions:
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        self._length(request, 3 + did.codec.size)
        if did.write_security and self.security.unlocked < did.write_security:
            raise _NegativeResponseError(SECURITY_ACCESS_DENIED)
        if did.block is not None:
            self.ecu.blocks[did.block] = bytes(request[3:])  # opaque: any bytes are in range
            return bytes([0x6E]) + request[1:3]
        value = did.codec.decode(request[3:])
        assert isinstance(value, float) and did.calibration is not None
        if (did.minimum is not None and value < did.minimum - 1e-9) or (
            did.maximum is not None and value > did.maximum + 1e-9
        ):
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        self.ecu.calibration[did.calibration] = value
        return bytes([0x6E]) + request[1:3]

    # 0x31 RoutineControl
    def _service_31(self, request: bytes, now: float) -> bytes | None:
        if len(request) < 4:
            raise _NegativeResponseError(INCORRECT_LENGTH)
        sub = request[1] & ~SUPPRESS_POSITIVE
        ident = int.from_bytes(request[2:4], "big")
        routine = self.description.routines.get(ident)
        if routine is None or self.session not in routine.sessions:
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        if routine.security and self.security.unlocked < routine.security:
            raise _NegativeResponseError(SECURITY_ACCESS_DENIED)
        head = bytes([0x71, sub]) + request[2:4]
        if sub == 0x01:  # start
            if self._started.get(ident):
                raise _NegativeResponseError(REQUEST_SEQUENCE_ERROR)
            result = self.ecu.routine_result(ident)
            self._results[ident] = result
            if routine.duration_s > self.description.p2_s:
                self._started[ident] = False  # runs to its end, then may be started again
                self._pending = _Pending(
                    0x31,
                    now + routine.duration_s,
                    head + result,
                    now + 0.8 * self.description.p2_star_s,
                )
                return None
            self._started[ident] = True
            return head + result
        if sub == 0x02:  # stop
            if not self._started.get(ident):
                raise _NegativeResponseError(REQUEST_SEQUENCE_ERROR)
            self._started[ident] = False
            return head
        if ident not in self._results:  # requestResults before any start
            raise _NegativeResponseError(REQUEST_SEQUENCE_ERROR)
        return head + self._results[ident]

    # 0x3E TesterPresent
    def _service_3e(self, request: bytes, now: float) -> bytes:
        self._length(request, 2)
        return b"\x7e\x00"

    # 0x85 ControlDTCSetting
    def _service_85(self, request: bytes, now: float) -> bytes:
        if len(request) not in (2, 5):  # optional DTCSettingControlOptionRecord: all DTCs
            raise _NegativeResponseError(INCORRECT_LENGTH)
        if len(request) == 5 and int.from_bytes(request[2:5], "big") != ALL_DTCS:
            raise _NegativeResponseError(REQUEST_OUT_OF_RANGE)
        sub = request[1] & ~SUPPRESS_POSITIVE
        self.memory.frozen = sub == 0x02
        return bytes([0xC5, sub])


def _dtc(code: int, status: int) -> bytes:
    return code.to_bytes(3, "big") + bytes([status])
