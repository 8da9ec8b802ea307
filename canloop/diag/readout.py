"""The bench as tester after a run: read every ECU's fault memory over UDS.

When RUN ends the bench reads, ECU after ECU, ReadDTCInformation 0x02 (the DTCs whose status
says they failed: :data:`FAILED_MASK`), then for each of them the snapshot record (0x04: when
it first failed and what the ECU saw) and the extended data record (0x06: occurrence and
aging counters). The same ISO 14229-1 requests a workshop tester sends, so the readout works
on a real ECU on can0 as on an emulated one.

It runs on the bench node's own loop (the node's diagnostic port, one ISO-TP link per ECU,
canloop.diag.isotp_link), not on a tester thread: in virtual time its requests then go out at
the bench's own steps, and the trace stays byte-identical run after run. Requests are made
and replies interpreted by udsoncan (``ReadDTCInformation.make_request`` and
``interpret_response``); only the order of the requests and the timeouts are ours.
:func:`plan_requests` and :func:`interpret` are pure; :class:`FaultMemoryReadout` drives them.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import can
from udsoncan.Response import Response
from udsoncan.services.ReadDTCInformation import ReadDTCInformation
from udsoncan.typing import ClientConfig

from canloop.diag.description import DiagDescription
from canloop.diag.fault_memory import (
    CONFIRMED,
    EXTENDED_DATA_SIZE,
    FAILED_SINCE_CLEAR,
    FAILED_THIS_CYCLE,
    PENDING,
    TEST_FAILED,
    WARNING_INDICATOR,
    status_flags,
)
from canloop.diag.isotp_link import BUSY_POLL_S, IsoTpLink
from canloop.diag.tester import udsoncan_config

log = logging.getLogger(__name__)

#: The DTCs worth a line in a report: they failed (now, this cycle, since the last clear),
#: are pending or confirmed, or light a lamp; not those merely "not yet tested".
FAILED_MASK = (
    TEST_FAILED | FAILED_THIS_CYCLE | PENDING | CONFIRMED | FAILED_SINCE_CLEAR | WARNING_INDICATOR
)
NO_ANSWER_S = 1.0  # udsoncan's default P2 client timeout: an ECU that says nothing by then
RESPONSE_PENDING = 0x78
SNAPSHOT_RECORD = 0x01
EXTENDED_RECORD = 0x01


@dataclass(frozen=True)
class Request:
    """One request of the readout: ``subfunction`` of ReadDTCInformation, for ``dtc``."""

    subfunction: int
    dtc: int | None = None

    def payload(self) -> bytes:
        sub = self.subfunction
        if sub == ReadDTCInformation.Subfunction.reportDTCByStatusMask:
            request = ReadDTCInformation.make_request(sub, status_mask=FAILED_MASK)
        elif sub == ReadDTCInformation.Subfunction.reportDTCSnapshotRecordByDTCNumber:
            request = ReadDTCInformation.make_request(
                sub, dtc=self.dtc, snapshot_record_number=SNAPSHOT_RECORD
            )
        else:
            request = ReadDTCInformation.make_request(
                sub, dtc=self.dtc, extended_data_record_number=EXTENDED_RECORD
            )
        return request.get_payload()


FIRST = Request(ReadDTCInformation.Subfunction.reportDTCByStatusMask)


@dataclass
class DtcEntry:
    """One DTC as the readout found it."""

    code: str  # SAE J2012 form, e.g. U1001-87
    name: str
    meaning: str
    status: int
    snapshot: dict[str, float] = field(default_factory=dict)  # DID name -> value
    occurrences: int | None = None
    aging: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "code": self.code,
            "name": self.name,
            "meaning": self.meaning,
            "status": f"0x{self.status:02X}",
            "flags": status_flags(self.status),
            "snapshot": self.snapshot,
            "occurrences": self.occurrences,
            "aging": self.aging,
        }


@dataclass
class EcuFaultMemory:
    """What one ECU's fault memory said (``error``: why the readout is incomplete)."""

    ecu: str
    dtcs: dict[int, DtcEntry] = field(default_factory=dict)
    error: str | None = None
    complete: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "complete": self.complete,
            "error": self.error,
            "dtcs": [entry.as_dict() for entry in self.dtcs.values()],
        }


def plan_requests(found: Iterable[int]) -> list[Request]:
    """After 0x02: the snapshot and the extended record of each DTC it reported."""
    snapshot = ReadDTCInformation.Subfunction.reportDTCSnapshotRecordByDTCNumber
    extended = ReadDTCInformation.Subfunction.reportDTCExtendedDataRecordByDTCNumber
    return [Request(sub, code) for code in found for sub in (snapshot, extended)]


def interpret(
    description: DiagDescription,
    request: Request,
    payload: bytes,
    memory: EcuFaultMemory,
    config: ClientConfig | None = None,
) -> list[Request]:
    """Fold the reply ``payload`` to ``request`` into ``memory``; the requests that follow
    from it. A negative reply, or one udsoncan cannot read, sets ``memory.error``.
    ``config``: the description's udsoncan configuration, if the caller has it already."""
    response = Response.from_payload(payload)
    if not response.valid:
        memory.error = f"invalid reply to {request}: {response.invalid_reason}"
        return []
    if not response.positive:
        memory.error = (
            f"negative reply 0x{response.code:02X} ({response.code_name}) to "
            f"ReadDTCInformation 0x{request.subfunction:02X}"
        )
        return []
    config = config or udsoncan_config(description)
    try:
        ReadDTCInformation.interpret_response(
            response,
            request.subfunction,
            extended_data_size=EXTENDED_DATA_SIZE,
            dtc_snapshot_did_size=config["dtc_snapshot_did_size"],
            didconfig=config["data_identifiers"],
            standard_version=config["standard_version"],
        )
    except Exception as exc:  # udsoncan raises several types for a malformed reply
        memory.error = f"unreadable reply to ReadDTCInformation: {exc}"
        return []
    service_data = cast("ReadDTCInformation.ResponseData", response.service_data)
    if request.dtc is None:
        for dtc in service_data.dtcs:
            known = description.dtcs.get(dtc.id)
            memory.dtcs[dtc.id] = DtcEntry(
                code=known.display if known else f"0x{dtc.id:06X}",
                name=known.name if known else "unknown",
                meaning=known.meaning if known else "not in the description",
                status=dtc.status.get_byte_as_int(),
            )
        return plan_requests(memory.dtcs)
    entry = memory.dtcs[request.dtc]
    for dtc in service_data.dtcs:
        for snapshot in dtc.snapshots:
            if isinstance(snapshot, int) or snapshot.did is None:
                continue  # udsoncan lists a record number alone where it has no data
            did = description.dids.get(snapshot.did)
            entry.snapshot[did.name if did else f"0x{snapshot.did:04X}"] = cast(
                "float",
                snapshot.data,  # decoded by the description's codec (tester.py)
            )
        for record in dtc.extended_data:
            if record.raw_data is not None and len(record.raw_data) >= EXTENDED_DATA_SIZE:
                entry.occurrences, entry.aging = record.raw_data[0], record.raw_data[1]
    return []


class FaultMemoryReadout:
    """The readout as a node's diagnostic port (canloop.com.node.DiagnosticPort): attach it
    to the bench node, :meth:`start` it when RUN ends, and it is :attr:`done` when every ECU
    has answered or timed out; :attr:`results` holds what each said."""

    def __init__(
        self,
        descriptions: Sequence[DiagDescription],
        send: Callable[[can.Message], None],
        *,
        no_answer_s: float = NO_ANSWER_S,
    ) -> None:
        self.descriptions = {d.ecu: d for d in descriptions}
        self.no_answer_s = no_answer_s
        self.links = {
            d.ecu: IsoTpLink(
                txid=d.request_id,
                rxid=d.response_id,
                send_frame=send,
                on_error=functools.partial(self._transport_error, d.ecu),
            )
            for d in descriptions
        }
        self._configs = {d.ecu: udsoncan_config(d) for d in descriptions}  # once, not per reply
        self._by_response_id = {d.response_id: d.ecu for d in descriptions}
        self.ids = frozenset(self._by_response_id)
        self.results = {d.ecu: EcuFaultMemory(d.ecu) for d in descriptions}
        self._queue: deque[tuple[str, Request]] = deque()
        self._current: tuple[str, Request] | None = None
        self._deadline = math.inf
        self.started = False
        self.started_at: float | None = None
        self.finished_at: float | None = None

    @property
    def done(self) -> bool:
        return self.started and self._current is None and not self._queue

    def start(self, now: float) -> None:
        if self.started:
            return
        self.started, self.started_at = True, now
        self._queue.extend((ecu, FIRST) for ecu in self.descriptions)
        self._next(now)

    def on_frame(self, msg: can.Message) -> None:
        ecu = self._by_response_id.get(msg.arbitration_id)
        if ecu is not None and self.started:
            self.links[ecu].feed(msg)

    def process(self, now: float) -> None:
        if self._current is None:
            return
        ecu, request = self._current
        for payload in self.links[ecu].process():
            if len(payload) >= 3 and payload[0] == 0x7F and payload[2] == RESPONSE_PENDING:
                self._deadline = now + self.descriptions[ecu].p2_star_s
                continue
            follow = interpret(
                self.descriptions[ecu], request, payload, self.results[ecu], self._configs[ecu]
            )
            self._queue.extendleft((ecu, r) for r in reversed(follow))
            if not follow and self.results[ecu].error is None and not self._pending(ecu):
                self.results[ecu].complete = True
            self._next(now)
            return
        if now >= self._deadline:
            self.results[ecu].error = (
                f"no answer on 0x{self.descriptions[ecu].response_id:03X} within "
                f"{self.no_answer_s:.1f} s to ReadDTCInformation 0x{request.subfunction:02X}"
            )
            self._drop(ecu)
            self._next(now)

    def next_deadline(self, now: float) -> float:
        if self._current is None:
            return math.inf
        return min(self._deadline, now + BUSY_POLL_S)

    def summary(self) -> dict[str, Any]:
        return {ecu: memory.as_dict() for ecu, memory in self.results.items()}

    def _pending(self, ecu: str) -> bool:
        return any(queued == ecu for queued, _ in self._queue)

    def _next(self, now: float) -> None:
        self._current = None
        while self._queue:
            ecu, request = self._queue.popleft()
            if self.results[ecu].error is not None:
                continue
            self._current = (ecu, request)
            self._deadline = now + self.no_answer_s
            self.links[ecu].send(request.payload())
            self.links[ecu].process()
            return
        if self.finished_at is None:
            self.finished_at = now
            log.info("readout of %s done", ", ".join(self.descriptions))

    def _drop(self, ecu: str) -> None:
        self._queue = deque((e, r) for e, r in self._queue if e != ecu)

    def _transport_error(self, ecu: str, exc: Exception) -> None:
        log.warning("readout of %s: %s", ecu, exc)
        if self.results[ecu].error is None:
            self.results[ecu].error = f"ISO-TP: {exc}"


def format_readout(diagnostics: Mapping[str, Any]) -> str:
    """The readout of a run's summary (``RunResult.diagnostics``) as report lines."""
    ecus: Mapping[str, Any] = diagnostics.get("ecus", {})
    if not ecus:
        return "fault memory: not read (no ECU with a diagnostic description ran)"
    took = diagnostics.get("readout_s")
    lines = [f"fault memory (read over UDS after RUN{f', {took:.2f} s' if took else ''})"]
    for ecu, memory in ecus.items():
        if memory["error"]:
            lines.append(f"  {ecu:<6} incomplete: {memory['error']}")
        if not memory["dtcs"] and not memory["error"]:
            lines.append(f"  {ecu:<6} no DTC failed")
        for dtc in memory["dtcs"]:
            first = dtc["snapshot"].get("bench_time")
            seen = f", first at {first:.1f} s" if first is not None else ""
            flags = ", ".join(f.removesuffix("DTC") for f in dtc["flags"])
            lines.append(
                f"  {ecu:<6} {dtc['code']}  {dtc['status']}  {dtc['meaning']}"
                f"  [{flags}; {dtc['occurrences']}x{seen}]"
            )
    return "\n".join(lines)
