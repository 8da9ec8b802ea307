"""UDS with the MAB's own process on the embedded bus: udsoncan's Client, unchanged, over
can-isotp (a NotifierBasedCanStack), against the MAB's UDS server on its node's loop
(canloop/diag/port.py), while the MAB runs its control loop on the inputs the test plays."""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
from udsoncan.client import Client
from udsoncan.services import CommunicationControl, ECUReset

from canloop.com.node import NodeState
from canloop.com.tester import BusTester
from canloop.diag import description as diag_description
from canloop.diag.client import uds_client
from tests import timing
from tests.nodes import MAB_CRUISE, mab_on_the_bus

pytestmark = pytest.mark.realtime

MAB = diag_description.load("MAB")
CRUISE = MAB_CRUISE
REQUESTS = 200  # for the response-time figure


@pytest.fixture(scope="module")
def mab() -> Iterator[tuple[BusTester, str, Client]]:
    name = "tdiag" + np.random.default_rng().bytes(4).hex()
    with mab_on_the_bus(name) as tester, can.Bus(interface="canloop", channel=name) as diag_bus:
        # One reader per bus: the client's ISO-TP stack and the tests' listeners share it.
        notifier = can.Notifier(diag_bus, [], timeout=0.01)
        try:
            with uds_client(diag_bus, MAB, notifier) as client:
                yield tester, name, client
        finally:
            notifier.stop()


def test_identification_and_live_data_in_one_multi_frame_reply(mab) -> None:  # type: ignore[no-untyped-def]
    _, _, client = mab
    values = client.read_data_by_identifier([0xF190, 0xF187, 0xDD01]).service_data.values
    assert values[0xF190] == "WCLBENCH000000001" and values[0xF187] == "CL-MAB-0001"
    assert values[0xDD01] == pytest.approx(CRUISE["VehicleSpeed"])  # what the MAB received


def test_response_time_within_p2(mab) -> None:  # type: ignore[no-untyped-def]
    """From the request's frame to the first response frame, as a third bus client sees them."""
    _, channel, client = mab
    with can.Bus(interface="canloop", channel=channel) as observer:
        for _ in range(REQUESTS):
            client.tester_present()
        frames: list[can.Message] = []
        replies, deadline = 0, time.monotonic() + 10.0
        while replies < REQUESTS and time.monotonic() < deadline:
            msg = observer.recv(0.1)
            if msg is not None:
                frames.append(msg)
                replies += msg.arbitration_id == MAB.response_id
    latencies = []
    pending = None
    for msg in frames:
        if msg.arbitration_id == MAB.request_id:
            pending = msg.timestamp
        elif msg.arbitration_id == MAB.response_id and pending is not None:
            latencies.append(msg.timestamp - pending)
            pending = None
    assert len(latencies) == REQUESTS
    p50, p99, worst = np.percentile(latencies, [50, 99, 100]) * 1e3
    print(f"UDS response time over {len(latencies)} TesterPresent: median {p50:.2f} ms, "
          f"p99 {p99:.2f} ms, max {worst:.2f} ms ({timing.describe()})")  # fmt: skip
    assert worst < MAB.p2_s * 1e3 + timing.os_slack() * 1e3


def _count(channel: str, frame_id: int, seconds: float) -> int:
    with can.Bus(interface="canloop", channel=channel) as observer:
        deadline = time.monotonic() + seconds
        count = 0
        while (left := deadline - time.monotonic()) > 0:
            msg = observer.recv(left)
            count += msg is not None and msg.arbitration_id == frame_id
    return count


def test_communication_control_silences_the_normal_messages(mab) -> None:  # type: ignore[no-untyped-def]
    tester, channel, client = mab
    command = tester.node.matrix.get("MAB_LongCmd").frame_id
    client.change_session(3)
    try:
        client.communication_control(CommunicationControl.ControlType.enableRxAndDisableTx, 1)
        assert _count(channel, command, 0.5) == 0  # 25 slots of a 20 ms message
    finally:
        client.communication_control(CommunicationControl.ControlType.enableRxAndTx, 1)
        client.change_session(1)
    tester.expect("MAB_LongCmd", within=0.5)


def test_the_time_gap_is_written_behind_security_access(mab) -> None:  # type: ignore[no-untyped-def]
    _, _, client = mab
    time_gap = MAB.did_named("time_gap").ident
    client.change_session(3)
    try:
        client.unlock_security_access(1)
        client.write_data_by_identifier(time_gap, 1.8)
        assert client.read_data_by_identifier_first(time_gap) == pytest.approx(1.8)
        client.write_data_by_identifier(time_gap, 1.2)
    finally:
        client.change_session(1)


def _status(client: Client, code: int) -> int:
    found = client.get_dtc_by_status_mask(0xFF).service_data.dtcs
    return next((d.status.get_byte_as_int() for d in found if d.id == code), 0)


def _poll(client: Client, code: int, done, within: float) -> float:  # type: ignore[no-untyped-def]
    started = time.monotonic()
    while time.monotonic() - started < within:
        if done(_status(client, code)):
            return time.monotonic() - started
        time.sleep(0.02)  # polling the ECU over UDS: its answer decides, not the time
    raise AssertionError(f"DTC 0x{code:06X} stayed at 0x{_status(client, code):02X}")


def test_a_lost_vehicle_state_sets_its_dtc_and_heals(mab) -> None:  # type: ignore[no-untyped-def]
    """The fault memory is fed by COM's own timeout supervision: pause the PLANT's vehicle
    state, the DTC fails (and is confirmed), with a snapshot; resume it, the DTC heals
    (testFailed off; confirmed stays until it ages out over operation cycles)."""
    tester, _, client = mab
    timeout_dtc = MAB.dtc_for("timeout:PLANT_VehicleState")
    fallback_dtc = MAB.dtc_for("fallback")
    assert timeout_dtc is not None and fallback_dtc is not None
    client.clear_dtc()
    assert _status(client, timeout_dtc.code) & 0x01 == 0
    tester.pause("PLANT_VehicleState")
    try:
        set_s = _poll(client, timeout_dtc.code, lambda st: st & 0x09 == 0x09, within=5.0)
        # The MAB fell back (at its next MPC period), and its fault memory says so.
        _poll(client, fallback_dtc.code, lambda st: st & 0x01, within=5.0)
    finally:
        tester.resume("PLANT_VehicleState")
    heal_s = _poll(client, timeout_dtc.code, lambda st: st & 0x01 == 0, within=5.0)
    status = _status(client, timeout_dtc.code)
    assert status & 0x08 and status & 0x20  # confirmed, failed since the last clear
    snapshot = client.get_dtc_snapshot_by_dtc_number(timeout_dtc.code, 1).service_data
    values = {s.did: s.data for s in snapshot.dtcs[0].snapshots}
    assert values[0xDD01] == pytest.approx(CRUISE["VehicleSpeed"])  # the last speed it had
    print(f"DTC {timeout_dtc.display}: failed and confirmed {set_s * 1e3:.0f} ms after the "
          f"pause, healed {heal_s * 1e3:.0f} ms after the resume (supervision every 100 ms, "
          f"fail on the 2nd failed cycle, pass after 4 clean ones)")  # fmt: skip


def test_ecu_reset_restarts_the_node(mab) -> None:  # type: ignore[no-untyped-def]
    tester, _, client = mab
    client.ecu_reset(ECUReset.ResetType.hardReset)
    tester.expect("MAB_Heartbeat", {"NodeState": NodeState.INIT}, within=0.5)
    tester.expect("MAB_Heartbeat", {"NodeState": NodeState.RUNNING}, within=5.0)
