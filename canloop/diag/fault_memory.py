"""An ECU's fault memory (the AUTOSAR Dem's role): DTC status bytes per ISO 14229-1 Annex D.

Supervision reports each check's result once per cycle (:meth:`FaultMemory.report`). A
counter-based debounce (the fault detection counter, -128..127, jumping to 0 when the result
changes direction, as AUTOSAR Dem's jump-up / jump-down) turns reports into
testFailed / testPassed; operation cycles confirm and age DTCs. Each DTC keeps one snapshot
record (the ECU's values at the first failure since it was last cleared) and one extended
data record (occurrence counter, aging counter).

The eight status bits, and when they change (ISO 14229-1:2013, D.2):

====  =====================================  =========================================
bit   name                                   set / cleared
====  =====================================  =========================================
0     testFailed                             debounced failed / debounced passed
1     testFailedThisOperationCycle           on failure / at a new operation cycle
2     pendingDTC                             on failure / after a cycle without one
3     confirmedDTC                           failed in ``confirm_cycles`` cycles / aged
4     testNotCompletedSinceLastClear         at clear / when the test completes
5     testFailedSinceLastClear               on failure / at clear
6     testNotCompletedThisOperationCycle     at a new cycle / when the test completes
7     warningIndicatorRequested              confirmed, for DTCs with a warning lamp
====  =====================================  =========================================

The memory is plain data (:meth:`FaultMemory.to_json`), kept across an ECUReset as NVRAM.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field

from canloop.diag.description import Dtc, FaultMemoryConfig

TEST_FAILED = 0x01
FAILED_THIS_CYCLE = 0x02
PENDING = 0x04
CONFIRMED = 0x08
NOT_COMPLETED_SINCE_CLEAR = 0x10
FAILED_SINCE_CLEAR = 0x20
NOT_COMPLETED_THIS_CYCLE = 0x40
WARNING_INDICATOR = 0x80
AVAILABILITY_MASK = 0xFF  # all eight bits are supported
CLEARED = NOT_COMPLETED_SINCE_CLEAR | NOT_COMPLETED_THIS_CYCLE
FDC_MAX, FDC_MIN = 127, -128
EXTENDED_DATA_SIZE = 2  # record 0x01: occurrence counter, aging counter
STATUS_BITS = (
    (TEST_FAILED, "testFailed"),
    (FAILED_THIS_CYCLE, "testFailedThisOperationCycle"),
    (PENDING, "pendingDTC"),
    (CONFIRMED, "confirmedDTC"),
    (NOT_COMPLETED_SINCE_CLEAR, "testNotCompletedSinceLastClear"),
    (FAILED_SINCE_CLEAR, "testFailedSinceLastClear"),
    (NOT_COMPLETED_THIS_CYCLE, "testNotCompletedThisOperationCycle"),
    (WARNING_INDICATOR, "warningIndicatorRequested"),
)


def status_flags(status: int) -> list[str]:
    """The ISO 14229-1 names of the bits set in a DTC status byte."""
    return [name for bit, name in STATUS_BITS if status & bit]


@dataclass
class DtcRecord:
    status: int = CLEARED
    fdc: int = 0  # fault detection counter
    occurrences: int = 0  # debounced failures since the last clear (saturating at 255)
    aging: int = 0  # cycles without a failure since it was confirmed
    cycles_failed: int = 0  # operation cycles with a failure, towards confirmation
    snapshot: dict[str, float] | None = None  # DID (hex) -> value, at the first failure
    completed_this_cycle: bool = False


@dataclass
class FaultMemory:
    dtcs: Mapping[int, Dtc]
    config: FaultMemoryConfig
    records: dict[int, DtcRecord] = field(default_factory=dict)
    frozen: bool = False  # ControlDTCSetting off: statuses keep their value

    def __post_init__(self) -> None:
        for code in self.dtcs:
            self.records.setdefault(code, DtcRecord())

    def report(
        self,
        code: int,
        failed: bool,
        snapshot: Callable[[], Mapping[int, float]] | None = None,
    ) -> None:
        """One result of the check behind ``code``. ``snapshot`` gives the snapshot DIDs'
        values; it is called only when the record is taken (the first failure)."""
        if self.frozen:
            return
        record = self.records[code]
        # AUTOSAR Dem's counter debounce with jump-up and jump-down to 0: a first failure
        # after passing starts from 0, not from -128 (and a first pass after failing too),
        # so a fault is seen in fail_step's cycles whatever came before it.
        if (failed and record.fdc < 0) or (not failed and record.fdc > 0):
            record.fdc = 0
        step = self.config.fail_step if failed else -self.config.pass_step
        record.fdc = max(FDC_MIN, min(FDC_MAX, record.fdc + step))
        if failed and record.fdc >= FDC_MAX:
            self._failed(code, record, snapshot)
        elif not failed and record.fdc <= FDC_MIN:
            self._passed(record)

    def _failed(
        self,
        code: int,
        record: DtcRecord,
        snapshot: Callable[[], Mapping[int, float]] | None,
    ) -> None:
        newly = not record.status & TEST_FAILED
        if not record.status & FAILED_THIS_CYCLE:
            record.cycles_failed += 1
        record.status |= TEST_FAILED | FAILED_THIS_CYCLE | PENDING | FAILED_SINCE_CLEAR
        record.status &= ~(NOT_COMPLETED_SINCE_CLEAR | NOT_COMPLETED_THIS_CYCLE)
        record.completed_this_cycle = True
        record.aging = 0
        if newly:
            record.occurrences = min(255, record.occurrences + 1)
        if record.cycles_failed >= self.config.confirm_cycles:
            record.status |= CONFIRMED
            if self.dtcs[code].warning_indicator:
                record.status |= WARNING_INDICATOR
        if record.snapshot is None and snapshot is not None:
            record.snapshot = {f"{k:04X}": float(v) for k, v in snapshot().items()}

    def _passed(self, record: DtcRecord) -> None:
        record.status &= ~(TEST_FAILED | NOT_COMPLETED_SINCE_CLEAR | NOT_COMPLETED_THIS_CYCLE)
        record.completed_this_cycle = True

    def new_operation_cycle(self) -> None:
        """A bench run or an ECUReset begins: close the last cycle (pending and aging),
        open the next one."""
        if self.frozen:
            return
        for record in self.records.values():
            failed = bool(record.status & FAILED_THIS_CYCLE)
            if record.completed_this_cycle and not failed:
                record.status &= ~PENDING
                if record.status & CONFIRMED:
                    record.aging += 1
                    if record.aging >= self.config.aging_cycles:
                        record.status &= ~(CONFIRMED | WARNING_INDICATOR)
                        record.cycles_failed = 0
            record.status &= ~FAILED_THIS_CYCLE
            record.status |= NOT_COMPLETED_THIS_CYCLE
            record.completed_this_cycle = False

    def clear(self, codes: Iterable[int] | None = None) -> None:
        """ClearDiagnosticInformation: ``None`` clears all. Clearing works when frozen too
        (ISO 14229-1 lets ControlDTCSetting stop status updates, not a clear)."""
        for code in self.dtcs if codes is None else codes:
            self.records[code] = DtcRecord()

    def status(self, code: int) -> int:
        return self.records[code].status

    def matching(self, mask: int) -> list[tuple[int, int]]:
        """(code, status) of every DTC whose status has a bit of ``mask``, in code order."""
        return [
            (code, r.status)
            for code, r in sorted(self.records.items())
            if r.status & mask & AVAILABILITY_MASK
        ]

    def supported(self) -> list[tuple[int, int]]:
        return [(code, r.status) for code, r in sorted(self.records.items())]

    def extended_data(self, code: int) -> bytes:
        """Extended data record 0x01: occurrence counter, aging counter (one byte each)."""
        record = self.records[code]
        return bytes([record.occurrences, min(255, record.aging)])

    def to_json(self) -> str:
        return json.dumps(
            {f"{code:06X}": asdict(r) for code, r in self.records.items()}, sort_keys=True
        )

    def load_json(self, text: str) -> None:
        """NVRAM back after a reset; DTCs the description no longer has are dropped."""
        for key, values in json.loads(text).items():
            code = int(key, 16)
            if code in self.dtcs:
                self.records[code] = DtcRecord(**values)
