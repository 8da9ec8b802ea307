"""The bench's fault-memory readout against the ECUs' own UDS servers, frame by frame.

No bus: the readout's ISO-TP links and each ECU's diagnostic port hand their CAN frames to
each other through lists, on a clock the test moves, so every multi-frame reply, flow
control and timeout runs as on the bus. The ECU side is the real server
(canloop.diag.uds_server) over the real port, or a stand-in that answers what the test
wants (silence, a negative reply, ResponsePending).
"""

from __future__ import annotations

from collections.abc import Callable

import can
import pytest

from canloop.diag.description import DiagDescription, load
from canloop.diag.fault_memory import FaultMemory
from canloop.diag.isotp_link import IsoTpLink
from canloop.diag.port import DiagPort
from canloop.diag.readout import FAILED_MASK, FaultMemoryReadout
from canloop.diag.uds_server import EcuAccess, UdsServer

MAB, EPC, PLANT = load("MAB"), load("EPC"), load("PLANT")
STEP = 0.001


class Wire:
    """Frames sent by one side, delivered to the other on the next step."""

    def __init__(self) -> None:
        self.to_ecus: list[can.Message] = []
        self.to_bench: list[can.Message] = []
        self.frames = 0

    def bench_send(self, msg: can.Message) -> None:
        self.to_ecus.append(msg)
        self.frames += 1

    def ecu_send(self, msg: can.Message) -> None:
        self.to_bench.append(msg)
        self.frames += 1


def ecu_port(description: DiagDescription, wire: Wire, memory: FaultMemory) -> DiagPort:
    values = {"time": 12.5, "rx:PLANT_VehicleState.VehicleSpeed": 19.87, "node_state": 2.0}
    access = EcuAccess(value=lambda source: values.get(source, 0.0))
    return DiagPort(UdsServer(description, memory, access), wire.ecu_send)


def run(
    readout: FaultMemoryReadout,
    wire: Wire,
    ecus: dict[int, Callable[[can.Message], None]],
    tick: Callable[[float], None],
    *,
    limit: float = 10.0,
) -> float:
    now = 0.0
    readout.start(now)
    while not readout.done and now < limit:
        now += STEP
        for msg in wire.to_ecus:
            if msg.arbitration_id in ecus:
                ecus[msg.arbitration_id](msg)
        wire.to_ecus.clear()
        tick(now)
        for msg in wire.to_bench:
            readout.on_frame(msg)
        wire.to_bench.clear()
        readout.process(now)
    return now


def failed_memory(description: DiagDescription, check: str, cycles: int) -> FaultMemory:
    memory = FaultMemory(description.dtcs, description.fault_memory)
    dtc = description.dtc_for(check)
    assert dtc is not None
    for _ in range(cycles):
        memory.report(dtc.code, True, snapshot=lambda: {0xDD00: 12.5, 0xDD01: 19.87, 0xDD02: 2})
    return memory


def test_every_ecu_reports_its_failed_dtcs_with_snapshot_and_counters() -> None:
    wire = Wire()
    memories = {
        "MAB": failed_memory(MAB, "timeout:PLANT_VehicleState", 2),
        "EPC": FaultMemory(EPC.dtcs, EPC.fault_memory),  # nothing failed
        "PLANT": failed_memory(PLANT, "crc:MAB_LongCmd", 2),
    }
    ports = {d.ecu: ecu_port(d, wire, memories[d.ecu]) for d in (MAB, EPC, PLANT)}
    readout = FaultMemoryReadout([MAB, EPC, PLANT], wire.bench_send)
    ecus = {d.request_id: ports[d.ecu].on_frame for d in (MAB, EPC, PLANT)}

    def tick(now: float) -> None:
        for port in ports.values():
            port.process(now)

    took = run(readout, wire, ecus, tick)
    summary = readout.summary()
    assert all(summary[ecu]["complete"] and summary[ecu]["error"] is None for ecu in summary)
    assert summary["EPC"]["dtcs"] == []
    (mab,) = summary["MAB"]["dtcs"]
    assert (
        mab["code"] == "U1001-87" and mab["name"] == MAB.dtc_for("timeout:PLANT_VehicleState").name
    )  # type: ignore[union-attr]
    assert "testFailed" in mab["flags"] and "confirmedDTC" in mab["flags"]
    assert mab["snapshot"] == {
        "bench_time": pytest.approx(12.5),
        "vehicle_speed": pytest.approx(19.87),
        "node_state": 2.0,
    }
    assert mab["occurrences"] == 1 and mab["aging"] == 0
    (plant,) = summary["PLANT"]["dtcs"]
    assert plant["name"] == "MAB_LongCmd_crc"
    # Three ECUs, one 0x02 each plus a snapshot and an extended record per failed DTC.
    assert readout.finished_at == pytest.approx(took)
    assert took < 0.1, f"the readout took {took * 1e3:.0f} ms of bench time"


def test_a_dtc_that_failed_once_and_healed_is_still_reported() -> None:
    memory = failed_memory(MAB, "crc:EPC_Lead", 2)
    dtc = MAB.dtc_for("crc:EPC_Lead")
    assert dtc is not None
    for _ in range(4):
        memory.report(dtc.code, False)
    status = memory.status(dtc.code)
    assert status & FAILED_MASK and not status & 0x01
    wire = Wire()
    port = ecu_port(MAB, wire, memory)
    readout = FaultMemoryReadout([MAB], wire.bench_send)
    run(readout, wire, {MAB.request_id: port.on_frame}, port.process)
    (entry,) = readout.summary()["MAB"]["dtcs"]
    assert "testFailed" not in entry["flags"] and "confirmedDTC" in entry["flags"]


def test_a_silent_ecu_times_out_and_the_others_are_still_read() -> None:
    wire = Wire()
    memory = failed_memory(PLANT, "timeout:MAB_LongCmd", 2)
    port = ecu_port(PLANT, wire, memory)
    readout = FaultMemoryReadout([MAB, PLANT], wire.bench_send, no_answer_s=0.5)
    took = run(readout, wire, {PLANT.request_id: port.on_frame}, port.process)
    summary = readout.summary()
    assert summary["MAB"]["error"] == ("no answer on 0x7E8 within 0.5 s to ReadDTCInformation 0x02")
    assert not summary["MAB"]["complete"]
    assert summary["PLANT"]["complete"] and len(summary["PLANT"]["dtcs"]) == 1
    assert 0.5 <= took < 0.6


class StandIn:
    """An ECU that answers every request with the replies a test gives, after a delay."""

    def __init__(self, wire: Wire, replies: list[tuple[float, bytes]]) -> None:
        self.link = IsoTpLink(
            txid=MAB.response_id, rxid=MAB.request_id, send_frame=wire.ecu_send, on_error=print
        )
        self.replies = replies
        self.due: list[tuple[float, bytes]] = []
        self.now = 0.0

    def tick(self, now: float) -> None:
        self.now = now
        if self.link.process():
            self.due = [(now + delay, reply) for delay, reply in self.replies]
        while self.due and self.due[0][0] <= now:
            self.link.send(self.due.pop(0)[1])
        self.link.process()


def test_a_negative_reply_is_reported_by_name() -> None:
    wire = Wire()
    ecu = StandIn(wire, [(0.0, bytes([0x7F, 0x19, 0x22]))])
    readout = FaultMemoryReadout([MAB], wire.bench_send)
    run(readout, wire, {MAB.request_id: ecu.link.feed}, ecu.tick)
    assert readout.summary()["MAB"]["error"] == (
        "negative reply 0x22 (ConditionsNotCorrect) to ReadDTCInformation 0x02"
    )


def test_response_pending_waits_up_to_p2_star() -> None:
    """A reply 2 s late (after 0x78) is taken although it is later than the 1 s timeout."""
    wire = Wire()
    no_dtcs = bytes([0x59, 0x02, 0xFF])
    ecu = StandIn(wire, [(0.01, bytes([0x7F, 0x19, 0x78])), (2.0, no_dtcs)])
    readout = FaultMemoryReadout([MAB], wire.bench_send)
    took = run(readout, wire, {MAB.request_id: ecu.link.feed}, ecu.tick)
    summary = readout.summary()["MAB"]
    assert summary == {"complete": True, "error": None, "dtcs": []}
    assert 2.0 <= took < 2.01


def test_a_garbled_reply_is_an_error_not_a_crash() -> None:
    wire = Wire()
    ecu = StandIn(wire, [(0.0, bytes([0x59, 0x02, 0xFF, 0x01, 0x02]))])  # a DTC cut short
    readout = FaultMemoryReadout([MAB], wire.bench_send)
    run(readout, wire, {MAB.request_id: ecu.link.feed}, ecu.tick)
    error = readout.summary()["MAB"]["error"]
    assert error is not None and error.startswith("unreadable reply to ReadDTCInformation")
