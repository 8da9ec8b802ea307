"""A real ECU on its own wire: the MAB on vcan1, the rest of the bench on vcan0, joined by
the kernel's CAN gateway with rules from the DBC (bench/kernel_can/gateway.py).

The rules are checked as data on any machine; the gateway itself runs on a real kernel CAN
stack (natively or in the guest, tests/kernel_can_rig.py): the tester on vcan0 plays what
the MAB receives, the MAB answers from vcan1, only DBC traffic crosses (the diagnostic
channel too: the tester reads the MAB through it), and the gateway's added latency is
measured from candump on both sides.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from bench.kernel_can.gateway import gateway_rules
from bench.trace.reading import read_trace
from canloop.busspec import open_bus
from canloop.com.matrix import Matrix
from canloop.com.node import NodeState, ScenarioState
from canloop.com.tester import BusTester
from canloop.diag.description import load
from tests.socketcan_tools import STARTUP_S, Candump, EcuProcess, KernelGateway

BENCH, ECU = "vcan0", "vcan1"
CRUISE = {"VehicleSpeed": 20.0, "LongAccel": 0.0, "WheelForce": 400.0}
NO_LEAD = {"Distance": 150.0, "Speed": 0.0, "Valid": 0, "Source": 0}
DIAG_ATTEMPTS = 3  # canloop diag reads through the gateway, asking again on no answer
# The gateway's own forwarding, in the guest's one CPU: see the note for the measured figure.
LATENCY_P99_MS = 1.0


def test_rules_carry_exactly_what_the_dbc_says_crosses(matrix: Matrix) -> None:
    rules = gateway_rules(matrix, "MAB", bench=BENCH, ecu=ECU)
    inbound = {r[-1] for r in rules if r[2] == BENCH}
    outbound = {r[-1] for r in rules if r[2] == ECU}
    request, response = matrix.diagnostic_of("MAB")
    functional = next(d for d in matrix.diagnostic if d.ecu is None)
    received = {s.frame_id for s in matrix.received_by("MAB")}
    assert inbound == {f"{i:03X}:7FF" for i in received | {request.frame_id, functional.frame_id}}
    sent = {s.frame_id for s in matrix.sent_by("MAB")} | {response.frame_id}
    assert outbound == {f"{i:03X}:7FF" for i in sent}
    assert all(r[:1] == ["-A"] and r[4] in (BENCH, ECU) for r in rules)
    with pytest.raises(KeyError, match="no node 'NOPE'"):
        gateway_rules(matrix, "NOPE", bench=BENCH, ecu=ECU)


@pytest.fixture
def gateway(matrix: Matrix) -> Iterator[list[list[str]]]:
    with KernelGateway(matrix, "MAB", bench=BENCH, ecu=ECU) as gw:
        yield gw.rules


@pytest.mark.socketcan
def test_the_mab_on_its_own_wire_answers_through_the_gateway(
    gateway: list[list[str]], matrix: Matrix, tmp_path: Path
) -> None:
    bench_dump, ecu_dump = tmp_path / "vcan0.log", tmp_path / "vcan1.log"
    with (
        Candump(BENCH, bench_dump),
        Candump(ECU, ecu_dump),
        open_bus(f"socketcan:{BENCH}") as bus,
    ):
        tester = BusTester("MAB", matrix, bus)
        tester.set("BENCH_Control", {"ScenarioState": ScenarioState.RUN})
        tester.set("PLANT_VehicleState", CRUISE)
        tester.set("EPC_Lead", NO_LEAD)
        tester.set("EPC_RoutePlan", {"DesiredSpeed": 20.0, "SpeedLimit": 27.0})
        tester.set("ENV_LaneDetection", {"Quality": 3})
        tester.start()
        try:
            with EcuProcess("ecu_firmware.mab", ECU, log=tmp_path / "MAB.log"):
                tester.expect("MAB_Heartbeat", {"NodeState": NodeState.RUNNING}, within=STARTUP_S)
                for _ in range(50):  # a second of commands, every one through the gateway
                    tester.expect("MAB_LongCmd", within=1.0)
                # Something the MAB does not receive stays on the bench's side.
                bus.send(can.Message(arbitration_id=0x7AB, data=b"\x01", is_extended_id=False))
                tester.expect("MAB_LongCmd", within=1.0)
                # The latency is judged before the tester's process starts: in the guest it
                # takes the one CPU from the kernel's forwarding for a while.
                reading_from = time.time()  # candump -L stamps are wall-clock time
                _read_through_the_gateway()
        finally:
            tester.stop()
    on_bench, on_ecu = read_trace(bench_dump), read_trace(ecu_dump)
    assert 0x7AB not in {m.arbitration_id for m in on_ecu}
    crossing = {int(r[-1].split(":")[0], 16) for r in gateway}
    assert {m.arbitration_id for m in on_ecu} <= crossing
    sent = {s.frame_id for s in matrix.sent_by("MAB")}
    latencies = _latencies_ms(
        [m for m in on_ecu if m.arbitration_id in sent and m.timestamp < reading_from],
        on_bench,
    )
    assert len(latencies) > 100
    p50, p99 = np.percentile(latencies, [50, 99])
    print(f"gateway vcan1 -> vcan0: {len(latencies)} frames, latency median {p50:.3f} ms, "
          f"p99 {p99:.3f} ms, max {latencies.max():.3f} ms")  # fmt: skip
    assert p99 < LATENCY_P99_MS


def _read_through_the_gateway() -> None:
    """The tester on the bench's side reads the MAB through the gateway's diagnostic routes
    (ISO-TP both ways: udsoncan's client, canloop diag), as after every run: its VIN, and
    the speed it received through the gateway's inbound routes."""
    # A tester asks again when an answer does not come, as one does on a real bench: the
    # guest's MAB can be starved of CPU for over a second beside a loaded host, and ISO-TP's
    # consecutive-frame timeout (1 s) then ends that transfer (a hog run, issue 13). A route
    # that does not work fails every attempt.
    for _attempt in range(DIAG_ATTEMPTS):
        answer = subprocess.run(
            [sys.executable, "-m", "bench.cli", "diag", "--bus", f"socketcan:{BENCH}", "--ecu",
             "MAB", "--timeout", "5", "--json", "read-did", "vin", "vehicle_speed"],
            capture_output=True, text=True, timeout=STARTUP_S,
        )  # fmt: skip
        if answer.returncode != 2 or "no answer" not in answer.stderr:
            break
        print(f"no answer through the gateway, asking again: {answer.stderr.strip()}")
    assert answer.returncode == 0, answer.stderr
    values = {d["name"]: d["value"] for d in json.loads(answer.stdout)["dids"]}
    print("read through the gateway:", values)
    vin = load("MAB").dids[0xF190].value
    assert values == {"vin": vin, "vehicle_speed": CRUISE["VehicleSpeed"]}


def _latencies_ms(sent: list[can.Message], seen: list[can.Message]) -> np.ndarray:
    """For each frame sent on one side, the time until the same frame (ID and data) shows on
    the other side, matched in order per identifier."""
    copies: dict[tuple[int, bytes], list[float]] = defaultdict(list)
    for msg in seen:
        copies[(msg.arbitration_id, bytes(msg.data))].append(msg.timestamp)
    taken: dict[tuple[int, bytes], int] = defaultdict(int)
    out = []
    for msg in sent:
        key = (msg.arbitration_id, bytes(msg.data))
        index = taken[key]
        if index < len(copies[key]):
            out.append((copies[key][index] - msg.timestamp) * 1e3)
            taken[key] += 1
    return np.asarray(out)
