"""The pure helpers behind ``make bench``'s diagnostics figures (bench/perf/diag_figures.py):
request/reply pairing, ISO-TP transfers (against can-isotp's own segmentation), period
statistics and the with/without comparison. No bus, no processes."""

from __future__ import annotations

import random

import can
import isotp
import numpy as np
import pytest

from bench.perf.diag_figures import (
    Exchange,
    PeriodStats,
    Summary,
    bursts,
    compare_rates,
    consecutive_frames_of,
    exchanges,
    missing,
    pauses,
    period_stats,
    periods_in,
    sent_by,
    transfers,
    values_in,
)
from canloop.com.matrix import Matrix
from canloop.diag.port import ISOTP_PARAMS

TESTER, ECU, OTHER = 0x7E0, 0x7E8, 0x7E1


def frame(t: float, can_id: int, *data: int) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=False,
                       data=bytes(data).ljust(8, b"\xcc"))  # fmt: skip


@pytest.mark.parametrize(
    ("length", "expected"), [(1, 0), (7, 0), (8, 1), (13, 1), (14, 2), (20, 2), (4095, 585)]
)
def test_consecutive_frames_of(length: int, expected: int) -> None:
    assert consecutive_frames_of(length) == expected


def test_exchanges_pair_the_last_request_frame_with_the_first_reply_frame() -> None:
    frames = [
        # TesterPresent, a single-frame answer.
        frame(0.000, TESTER, 0x02, 0x3E, 0x00),
        frame(0.002, ECU, 0x02, 0x7E, 0x00),
        # A multi-frame reply: its first frame answers; the tester's flow control is not a
        # request, the consecutive frames are the same reply.
        frame(1.000, TESTER, 0x03, 0x22, 0xF1, 0x90),
        frame(1.001, ECU, 0x10, 0x14, 0x62, 0xF1, 0x90, 0x57, 0x43, 0x4C),
        frame(1.0015, TESTER, 0x30, 0x00, 0x00),
        frame(1.002, ECU, 0x21, 1, 2, 3, 4, 5, 6, 7),
        frame(1.003, ECU, 0x22, 1, 2, 3, 4, 5, 6, 7),
        # A multi-frame request: from its last consecutive frame; the ECU's flow control is
        # the transport's, not an answer.
        frame(2.000, TESTER, 0x10, 0x0A, 0x2E, 0x01, 0x00, 1, 2, 3),
        frame(2.0005, ECU, 0x30, 0x00, 0x00),
        frame(2.001, TESTER, 0x21, 4, 5, 6, 7),
        frame(2.004, ECU, 0x03, 0x6E, 0x01, 0x00),
        # ResponsePending, then the final answer: one exchange, answered by the 0x78.
        frame(3.000, TESTER, 0x04, 0x31, 0x01, 0x02, 0x02),
        frame(3.001, ECU, 0x03, 0x7F, 0x31, 0x78),
        frame(3.300, ECU, 0x05, 0x71, 0x01, 0x02, 0x02, 0x00),
        # Another ECU's traffic, and a reply nobody asked for: neither counts.
        frame(4.000, OTHER, 0x02, 0x3E, 0x00),
        frame(4.500, ECU, 0x02, 0x7E, 0x00),
    ]
    found = exchanges(frames, TESTER, ECU)
    assert [x.sid for x in found] == [0x3E, 0x22, 0x2E, 0x31]
    assert [round(x.latency * 1e4) for x in found] == [20, 10, 30, 10]  # 0.1 ms units


def _isotp_frames(payload: bytes, start: float = 10.0) -> list[can.Message]:
    """``payload`` segmented by can-isotp itself (the ECU's port parameters), with the
    receiver's flow control, one frame every 0.1 ms."""
    wire: list[can.Message] = []
    inbox: dict[int, list[isotp.CanMessage]] = {TESTER: [], ECU: []}

    def txfn(msg: isotp.CanMessage) -> None:
        t = start + len(wire) * 1e-4
        wire.append(frame(t, msg.arbitration_id, *msg.data))
        inbox[msg.arbitration_id].append(msg)

    def rxfn(can_id: int):  # type: ignore[no-untyped-def]
        def take(timeout: float = 0.0) -> isotp.CanMessage | None:
            return inbox[can_id].pop(0) if inbox[can_id] else None

        return take

    params = {**ISOTP_PARAMS, "blocking_send": False}
    address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=ECU, rxid=TESTER)
    sender = isotp.TransportLayerLogic(rxfn(TESTER), txfn, address, params=params)
    back = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=TESTER, rxid=ECU)
    receiver = isotp.TransportLayerLogic(rxfn(ECU), txfn, back, params=params)
    sender.send(payload)
    for _ in range(10_000):
        sender.process()
        receiver.process()
        if receiver.available():
            assert receiver.recv() == payload
            return wire
    raise AssertionError("can-isotp did not deliver the payload")


def test_a_4095_byte_transfer_is_found_and_reassembled_exactly() -> None:
    payload = random.Random(4095).randbytes(4095)
    wire = _isotp_frames(payload)
    found = transfers(wire, ECU, 4095)
    assert len(found) == 1
    assert found[0].frames == 1 + 585
    assert b"".join(found[0].payload) == payload
    assert found[0].duration == pytest.approx(wire[-1].timestamp - wire[0].timestamp)
    assert transfers(wire, TESTER, 4095) == []  # only the flow control went that way
    assert transfers(wire, ECU, 4094) == []  # another length is another message


def test_a_broken_transfer_is_not_counted() -> None:
    wire = _isotp_frames(random.Random(1).randbytes(100))
    assert len(transfers(wire, ECU, 100)) == 1
    assert transfers(wire[:-1], ECU, 100) == []  # stopped one frame early
    skipped = [f for i, f in enumerate(wire) if i != 3]  # a consecutive frame lost
    assert transfers(skipped, ECU, 100) == []
    again = [*wire[:5], *_isotp_frames(random.Random(2).randbytes(100), start=20.0)]
    assert len(found := transfers(again, ECU, 100)) == 1  # a new first frame starts afresh
    assert found[0].start == 20.0


def test_summary_and_period_statistics() -> None:
    summary = Summary.of([0.001, 0.002, 0.003])
    assert (summary.count, summary.median_ms, summary.max_ms) == (3, 2.0, 3.0)
    assert summary.p99_ms == pytest.approx(2.98)
    assert Summary.of([]).count == 0
    steady = PeriodStats.of(0.01, np.diff(np.arange(0.0, 1.0, 0.01)) * 1e3)
    assert steady is not None
    assert steady.median_ms == pytest.approx(10.0) and steady.jitter_ms == pytest.approx(0.0)
    late = np.arange(0.0, 1.0, 0.01)
    late[50] += 0.004  # one frame 4 ms late: one period of 14 ms, the next of 6 ms
    stats = PeriodStats.of(0.01, np.diff(late) * 1e3)
    assert stats is not None and stats.max_ms == pytest.approx(14.0)
    assert stats.p99_ms > steady.p99_ms and stats.jitter_ms > 0
    assert PeriodStats.of(0.01, np.array([10.0])) is None


def test_periods_count_only_inside_their_window() -> None:
    t = np.arange(0.0, 10.0, 0.1)  # frames every 100 ms
    assert len(periods_in(t, [(0.0, 10.0)])) == 99
    inside = periods_in(t, [(1.05, 2.05), (5.05, 6.05)])  # 10 frames each: 9 periods each
    assert len(inside) == 18 and np.allclose(inside, 100.0)  # not the 3 s across the gap
    assert len(periods_in(t, [])) == 0


def test_bursts_and_the_pauses_between_them() -> None:
    found = [Exchange(b * 4.0 + k * 0.02, b * 4.0 + k * 0.02 + 0.001, 0x3E)
             for b in range(3) for k in range(100)]  # fmt: skip
    on = bursts(found, gap=0.5)
    assert len(on) == 3
    assert on[0] == pytest.approx((0.0, 1.981))
    assert on[2] == pytest.approx((8.0, 9.981))
    off = pauses(on, margin=0.1)
    assert np.allclose(off, [(2.081, 3.9), (6.081, 7.9)])
    assert pauses(on, margin=1.5) == []  # no room left between them


def test_compare_rates_reports_the_worst_increase_first() -> None:
    def stats(p99: float, jitter: float) -> PeriodStats:
        return PeriodStats(10.0, 100, 10.0, p99, p99, jitter)

    without = {"A": stats(10.5, 0.1), "B": stats(11.0, 0.2), "C": stats(10.2, 0.1)}
    with_diag = {"A": stats(10.4, 0.1), "B": stats(11.8, 0.5), "D": stats(10.0, 0.0)}
    diffs = compare_rates(without, with_diag)
    assert [d.label for d in diffs] == ["B", "A"]
    assert diffs[0].p99_ms == pytest.approx(0.8) and diffs[0].jitter_ms == pytest.approx(0.3)
    assert diffs[1].p99_ms == pytest.approx(-0.1)
    assert missing(without, with_diag) == ["C", "D"]


def test_period_stats_of_a_dbc_message_in_a_window(matrix: Matrix) -> None:
    spec = matrix.get("MAB_Heartbeat")
    payload = bytes(spec.length)
    frames = [
        can.Message(timestamp=k * spec.cycle_time, arbitration_id=spec.frame_id,
                    is_extended_id=False, data=payload)
        for k in range(50)
    ]  # fmt: skip
    frames.append(frame(0.55, TESTER, 0x02, 0x3E, 0x00))  # not a DBC message: ignored
    found = period_stats(frames, matrix, [(1.0, 3.0)])
    assert set(found) == {"MAB_Heartbeat"}
    assert found["MAB_Heartbeat"].count == 19  # 20 frames in [1, 3), 19 periods
    assert found["MAB_Heartbeat"].median_ms == pytest.approx(spec.cycle_time * 1e3)


def test_values_in_takes_a_signal_only_inside_its_windows(matrix: Matrix) -> None:
    status = matrix.get("MAB_MpcStatus").message
    frames = [
        can.Message(timestamp=0.1 * k, arbitration_id=status.frame_id, is_extended_id=False,
                    data=status.encode({"SolveTime": k, "SolverStatus": 0, "Iterations": 1,
                                        "FallbackActive": 0}))
        for k in range(30)
    ]  # fmt: skip
    got = values_in(frames, matrix, "MAB_MpcStatus", "SolveTime", [(0.45, 0.85), (2.0, 2.25)])
    assert got.tolist() == pytest.approx([5, 6, 7, 8, 20, 21, 22])
    assert values_in(frames, matrix, "EPC_Lead", "Distance", [(0.0, 9.0)]).size == 0


def test_sent_by_keeps_the_messages_of_the_named_senders(matrix: Matrix) -> None:
    stats = PeriodStats(100.0, 10, 100.0, 100.0, 100.0, 0.0)
    names = ["BENCH_Control", "MAB_LongCmd", "ENV_RadarObject[2]", "PLANT_VehicleState"]
    diffs = compare_rates(dict.fromkeys(names, stats), dict.fromkeys(names, stats))
    assert {d.label for d in sent_by(diffs, matrix, {"MAB", "PLANT"})} == {
        "MAB_LongCmd",
        "PLANT_VehicleState",
    }
    assert [d.label for d in sent_by(diffs, matrix, {"ENV"})] == ["ENV_RadarObject[2]"]
