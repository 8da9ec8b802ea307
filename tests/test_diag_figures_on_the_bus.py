"""Issue 16's functional figures with the MAB's own process on the embedded bus, in real
time: ISO-TP's largest message (4095 bytes) through the ECU's port both ways, byte for byte,
and the S3 session timeout as the bus shows it. The timed figures under load are
``make bench``'s (bench/perf/diag_suite.py); these tests judge what must hold on any machine
and print what they measured (``-s``)."""

from __future__ import annotations

import random
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
from udsoncan.client import Client
from udsoncan.services import CommunicationControl

from bench.perf.diag_figures import consecutive_frames_of, transfers
from canloop.com.matrix import Matrix
from canloop.com.node import NodeState
from canloop.com.tester import BusTester
from canloop.diag import description as diag_description
from canloop.diag.client import uds_client
from canloop.diag.description import ISOTP_MAX_MESSAGE
from tests import timing
from tests.nodes import play_mab_inputs, start_node, stop

pytestmark = pytest.mark.realtime

MAB = diag_description.load("MAB")
BLOCK = MAB.did_named("calibration_block")
# The whole reassembled 4095-byte reply must arrive within udsoncan's P2 wait (it waits for
# the complete message, where ISO 14229-2's P2 ends at its first frame): a generous bound.
TRANSFER_TIMEOUT_S = 5.0


@pytest.fixture(scope="module")
def mab() -> Iterator[tuple[BusTester, str, Client]]:
    matrix = Matrix.load()
    name = "tfig" + np.random.default_rng().bytes(4).hex()
    bus = can.Bus(interface="canloop", channel=name)
    tester = BusTester("MAB", matrix, bus)
    play_mab_inputs(tester)
    tester.start()
    proc = start_node("ecu_firmware.mab", name)
    diag_bus = can.Bus(interface="canloop", channel=name)
    notifier = can.Notifier(diag_bus, [], timeout=0.01)
    try:
        tester.expect("MAB_Heartbeat", {"NodeState": NodeState.RUNNING}, within=30.0)
        with uds_client(
            diag_bus,
            MAB,
            notifier,
            p2_timeout=TRANSFER_TIMEOUT_S,
            use_server_timing=False,
        ) as client:
            yield tester, name, client
    finally:
        tester.stop()
        notifier.stop()
        print(stop(proc))
        diag_bus.shutdown()
        bus.shutdown()


def _frames_until(observer: can.BusABC, done, within: float) -> list[can.Message]:  # type: ignore[no-untyped-def]
    """What ``observer`` receives until ``done(frames)`` holds, at most ``within`` s."""
    frames: list[can.Message] = []
    deadline = time.monotonic() + within
    while not done(frames) and (left := deadline - time.monotonic()) > 0:
        msg = observer.recv(min(left, 0.1))
        if msg is not None:
            frames.append(msg)
    return frames


def _frames_until_more(observer: can.BusABC, frames: list[can.Message], done) -> list[can.Message]:  # type: ignore[no-untyped-def]
    return frames + _frames_until(observer, lambda more: done(frames + more), within=1.0)


def test_a_4095_byte_block_round_trips_byte_for_byte(mab) -> None:  # type: ignore[no-untyped-def]
    """0x2E writes the calibration block (a 4095-byte request), 0x22 reads it back (a
    4095-byte reply): the same bytes, in the first frame plus 585 consecutive frames each way."""
    _, channel, client = mab
    assert 3 + BLOCK.codec.size == ISOTP_MAX_MESSAGE
    data = random.Random(16).randbytes(BLOCK.codec.size)
    cfs = consecutive_frames_of(ISOTP_MAX_MESSAGE)
    with can.Bus(interface="canloop", channel=channel) as observer:
        observer.set_filters(
            [{"can_id": i, "can_mask": 0x7FF} for i in (MAB.request_id, MAB.response_id)]
        )
        # Read while the transfers run: a listener that reads only afterwards holds 1172
        # frames in its queue, and the embedded bus drops for a reader that falls behind
        # (it did once, on a loaded host: the observer had the write but not the reply).
        seen: list[can.Message] = []
        notifier = can.Notifier(observer, [seen.append], timeout=0.01)
        try:
            client.change_session(3)
            try:
                client.unlock_security_access(1)
                started = time.monotonic()
                client.write_data_by_identifier(BLOCK.ident, data)
                read_back = client.read_data_by_identifier_first(BLOCK.ident)
                took = time.monotonic() - started
            finally:
                client.change_session(1)

            def both_done() -> bool:
                return all(
                    len(transfers(list(seen), can_id, ISOTP_MAX_MESSAGE)) >= 1
                    for can_id in (MAB.request_id, MAB.response_id)
                )

            deadline = time.monotonic() + 5.0
            while not both_done() and time.monotonic() < deadline:
                time.sleep(0.05)  # polling the listener's progress, with a deadline
        finally:
            notifier.stop()
        frames = list(seen)
    assert read_back == data  # byte for byte, through both directions of the ECU's port
    sent = transfers(frames, MAB.request_id, ISOTP_MAX_MESSAGE)
    received = transfers(frames, MAB.response_id, ISOTP_MAX_MESSAGE)
    assert len(sent) == len(received) == 1
    assert sent[0].frames == received[0].frames == 1 + cfs
    assert b"".join(sent[0].payload) == b"\x2e" + BLOCK.ident.to_bytes(2, "big") + data
    assert b"".join(received[0].payload) == b"\x62" + BLOCK.ident.to_bytes(2, "big") + data
    print(f"4095-byte transfers through the MAB's port: write (tester -> ECU) "
          f"{sent[0].duration * 1e3:.1f} ms, read (ECU -> tester) "
          f"{received[0].duration * 1e3:.1f} ms, first frame to last, {1 + cfs} frames each; "
          f"write + read-back {took * 1e3:.0f} ms as the tester sees it")  # fmt: skip


def test_writing_the_block_needs_the_extended_session_and_security(mab) -> None:  # type: ignore[no-untyped-def]
    """In the default session there is no write at all (0x7F), in the extended one not
    without SecurityAccess (0x33). Reading needs neither."""
    from udsoncan.exceptions import NegativeResponseException

    _, _, client = mab
    data = bytes(BLOCK.codec.size)
    with pytest.raises(NegativeResponseException) as default:
        client.write_data_by_identifier(BLOCK.ident, data)
    assert default.value.response.code == 0x7F  # serviceNotSupportedInActiveSession
    client.change_session(3)
    try:
        with pytest.raises(NegativeResponseException) as locked:
            client.write_data_by_identifier(BLOCK.ident, data)
        assert locked.value.response.code == 0x33
    finally:
        client.change_session(1)
    assert len(client.read_data_by_identifier_first(BLOCK.ident)) == BLOCK.codec.size


def test_the_s3_timeout_returns_to_the_default_session(mab) -> None:  # type: ignore[no-untyped-def]
    """S3 measured without a request in between (in ISO 14229 every request restarts S3, so
    a tester polling F186 would keep the session alive): in the extended session the tester
    switches the MAB's normal messages off (CommunicationControl), then only listens. The
    fallback to the default session switches them back on, so the first cyclic frame of the
    MAB marks it: S3 measured from the last request's frame, to within one cycle of the
    messages (each message's first frame minus its cycle is a lower bound)."""
    tester, channel, client = mab
    s3_ms = MAB.s3_s * 1e3
    cyclic = {s.frame_id: s.cycle_time for s in tester.node.matrix.messages if "MAB" in s.senders}
    cyclic = {k: v for k, v in cyclic.items() if v}
    diag_ids = (MAB.request_id, MAB.response_id)

    def is_single(f: can.Message, can_id: int, sid: int) -> bool:
        return f.arbitration_id == can_id and f.data[0] >> 4 == 0 and f.data[1] == sid

    def after_reply(frames: list[can.Message]) -> list[can.Message]:
        """The MAB's cyclic frames after its positive CommunicationControl reply (0x68):
        from then on its normal messages are off until the session falls back. Judged on
        what has arrived so far, so only that reply opens the wait, not an earlier one."""
        replies = [i for i, f in enumerate(frames) if is_single(f, MAB.response_id, 0x68)]
        start = replies[-1] + 1 if replies else len(frames)
        return [f for f in frames[start:] if f.arbitration_id in cyclic]

    with can.Bus(interface="canloop", channel=channel) as observer:
        observer.set_filters([{"can_id": i, "can_mask": 0x7FF} for i in (*cyclic, *diag_ids)])
        client.change_session(3)
        client.communication_control(CommunicationControl.ControlType.enableRxAndDisableTx, 1)
        frames = _frames_until(observer, lambda fs: bool(after_reply(fs)), within=2 * MAB.s3_s)
        # Every MAB message once more, for the bounds (at most its cycle, 100 ms, away).
        frames = _frames_until_more(
            observer, frames, lambda fs: {f.arbitration_id for f in after_reply(fs)} >= set(cyclic)
        )
    assert client.read_data_by_identifier_first(0xF186) == 1  # the ECU says so itself
    requests = [f for f in frames if is_single(f, MAB.request_id, 0x28)]
    assert requests, "the CommunicationControl request was not seen"
    requested_at = requests[-1].timestamp
    first: dict[int, float] = {}
    for f in after_reply(frames):
        first.setdefault(f.arbitration_id, f.timestamp)
    assert first, f"no MAB frame within {2 * s3_ms:.0f} ms: no S3 fallback"
    upper = (min(first.values()) - requested_at) * 1e3
    lower = max((t - cyclic[i] - requested_at) * 1e3 for i, t in first.items())
    print(f"S3 fallback measured on the bus: {lower:.0f}-{upper:.0f} ms after the last "
          f"request (S3 = {s3_ms:.0f} ms: error {lower - s3_ms:+.0f} to {upper - s3_ms:+.0f} "
          f"ms; the MAB's first cyclic frames after it bound it; {timing.describe()})")  # fmt: skip
    assert s3_ms / 2 <= upper, "fell back before half of S3"
    assert upper >= s3_ms - 1.0, "fell back before S3"  # 1 ms: bus vs node clock rounding
    assert upper <= s3_ms + max(cyclic.values()) * 1e3 + timing.os_slack() * 1e3
