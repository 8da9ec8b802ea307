"""Supervision into the fault memory (canloop/diag/supervision.py): COM's own receive
checks set and heal their DTCs, cycle by cycle, with no bus (frames fed by hand)."""

from __future__ import annotations

import can
import pytest

from canloop.com.matrix import Matrix
from canloop.com.rx import Receiver
from canloop.com.tx import TxState
from canloop.diag import description as diag_description
from canloop.diag.fault_memory import CLEARED, CONFIRMED, TEST_FAILED, FaultMemory
from canloop.diag.supervision import SUPERVISION_PERIOD_S, Supervision

MAB = diag_description.load("MAB")
STATE = "PLANT_VehicleState"
GRACE_S = 0.3


class Bench:
    def __init__(self, matrix: Matrix) -> None:
        self.rx = Receiver(matrix, matrix.received_by("MAB"))
        self.tx = TxState([matrix.get(STATE)])
        self.tx.update(STATE, {"VehicleSpeed": 15.0, "LongAccel": 0.0, "WheelForce": 0.0})
        self.memory = FaultMemory(MAB.dtcs, MAB.fault_memory)
        self.app: dict[str, bool] = {}
        self.supervision = Supervision(
            MAB,
            self.memory,
            receiver=lambda: self.rx,
            in_grace=lambda now: now < GRACE_S,
            snapshot=lambda: {0xDD00: 0.0, 0xDD01: 15.0, 0xDD02: 2},
            app_checks=lambda now: self.app,
        )
        self.t = 0.0

    def run(self, seconds: float, frame: str | None = "good") -> None:
        """10 ms frames of the vehicle state (good, with a bad CRC, repeated, or none)."""
        end = self.t + seconds
        last: can.Message | None = None
        while self.t < end - 1e-9:
            if frame is not None:
                msg = self.tx.frames(STATE, self.t)[0]
                if frame == "bad_crc":
                    msg.data[7] ^= 0xFF
                if frame == "repeated" and last is not None:
                    msg = last
                last = msg
                self.rx.feed(msg, self.t)
            if self.supervision.due(self.t):
                self.supervision.cycle(self.t)
            self.t = round(self.t + 0.01, 6)

    def status(self, check: str) -> int:
        dtc = MAB.dtc_for(check)
        assert dtc is not None
        return self.memory.status(dtc.code)


@pytest.fixture
def bench(matrix: Matrix) -> Bench:
    return Bench(matrix)


def test_nothing_is_reported_during_the_start_up_grace(bench: Bench) -> None:
    bench.run(GRACE_S - 0.01, frame=None)
    assert all(status == CLEARED for _, status in bench.memory.supported())


def test_a_timeout_fails_on_the_second_cycle_and_heals_after_four(bench: Bench) -> None:
    bench.run(1.0)
    assert bench.status(f"timeout:{STATE}") & (TEST_FAILED | 0x40) == 0  # tested, passed
    assert bench.status(f"crc:{STATE}") & 0x40 == 0  # accepted frames: the CRC test ran
    bench.run(0.05, frame=None)  # the 30 ms timeout passes in the next cycle
    bench.run(2 * SUPERVISION_PERIOD_S, frame=None)
    assert bench.status(f"timeout:{STATE}") & (TEST_FAILED | CONFIRMED) == TEST_FAILED | CONFIRMED
    assert not bench.status(f"crc:{STATE}") & TEST_FAILED  # no frame: the CRC not tested
    bench.run(3 * SUPERVISION_PERIOD_S)
    assert bench.status(f"timeout:{STATE}") & TEST_FAILED  # 3 clean cycles: not yet
    bench.run(2 * SUPERVISION_PERIOD_S)
    assert not bench.status(f"timeout:{STATE}") & TEST_FAILED


def test_bad_crcs_and_repeated_counters_set_their_own_dtcs(bench: Bench) -> None:
    bench.run(0.5)
    bench.run(3 * SUPERVISION_PERIOD_S, frame="bad_crc")
    assert bench.status(f"crc:{STATE}") & TEST_FAILED
    assert not bench.status(f"counter:{STATE}") & TEST_FAILED
    bench.run(1.0)
    assert not bench.status(f"crc:{STATE}") & TEST_FAILED  # healed
    bench.run(3 * SUPERVISION_PERIOD_S, frame="repeated")
    assert bench.status(f"counter:{STATE}") & TEST_FAILED


def test_the_applications_own_checks_report_too(bench: Bench) -> None:
    bench.run(0.5)
    bench.app = {"fallback": True, "solver_failure": False}
    bench.run(4 * SUPERVISION_PERIOD_S)  # four passed reports: that test completes
    assert bench.status("fallback") & TEST_FAILED
    assert bench.status("solver_failure") & 0x40 == 0  # tested and passed
    assert bench.status("solver_overrun") & 0x40  # not reported: not tested this cycle


def test_a_message_not_yet_received_is_missing_only_once_the_bench_says_run(
    bench: Bench, matrix: Matrix
) -> None:
    """A partner that boots later is not missing (in real time the PLANT started 0.5 s
    before the MAB and confirmed the MAB's commands missing in every make demo); once the
    bench says RUN every node is up, and a message never seen is."""
    lead = "timeout:EPC_Lead"  # never sent in this bench
    bench.run(1.0)
    assert bench.status(lead) == CLEARED  # not tested: no RUN yet
    control = TxState([matrix.get("BENCH_Control")])
    control.update("BENCH_Control", {"ScenarioState": 1})
    bench.rx.feed(control.frames("BENCH_Control", bench.t)[0], bench.t)
    bench.run(0.3)
    assert bench.status(lead) & (TEST_FAILED | CONFIRMED) == TEST_FAILED | CONFIRMED
