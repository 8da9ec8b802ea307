"""``canloop diag`` against the ECUs' own processes on the embedded bus, in real time: the
MAB on the inputs it needs (tests/nodes.py), the EPC alone on a bus of its own (its inputs
missing, as its fault memory says). One process of each for the whole module."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest

from bench.cli.main import main
from canloop.com.matrix import Matrix
from canloop.com.node import NodeState
from canloop.com.tester import BusTester
from canloop.diag.description import load
from tests.nodes import mab_on_the_bus, start_node, stop

pytestmark = pytest.mark.realtime

MAB, EPC = load("MAB"), load("EPC")
VEHICLE_STATE_MISSING = MAB.dtc_for("timeout:PLANT_VehicleState")
SECURITY_DENIED = (
    "canloop diag: MAB: WriteDataByIdentifier: negative response 0x33 securityAccessDenied"
)


@dataclass
class Bench:
    tester: BusTester  # plays the MAB's inputs
    mab: str  # bus specs
    epc: str


def _wait_for_frame(channel: str, frame_id: int, within: float) -> None:
    with can.Bus(interface="canloop", channel=channel) as observer:
        deadline = time.monotonic() + within
        while (left := deadline - time.monotonic()) > 0:
            msg = observer.recv(left)
            if msg is not None and msg.arbitration_id == frame_id:
                return
    raise AssertionError(f"no frame 0x{frame_id:X} on {channel} within {within} s")


@pytest.fixture(scope="module")
def bench() -> Iterator[Bench]:
    name = f"tcli{uuid.uuid4().hex[:8]}"
    epc = start_node("ecu_firmware.epc", f"{name}e")  # starts beside the MAB
    try:
        with mab_on_the_bus(name) as tester:
            heartbeat = Matrix.load().get("EPC_Heartbeat").frame_id
            _wait_for_frame(f"{name}e", heartbeat, within=30.0)
            yield Bench(tester, f"canloop:{name}", f"canloop:{name}e")
    finally:
        print(stop(epc))


Run = tuple[int, str, str]  # exit status, stdout, stderr


@pytest.fixture
def diag(capsys: pytest.CaptureFixture[str]) -> Callable[..., Run]:
    """``canloop diag ARGS`` in this process (bench.cli.main)."""

    def run(*args: str) -> Run:
        status = main(["diag", *args])
        out, err = capsys.readouterr()
        return status, out, err

    return run


def _poll(
    diag: Callable[..., Run], args: tuple[str, ...], done: Callable[[Any], bool], within: float
) -> Any:
    """``diag(*args, "--json")`` until ``done(its JSON)``: the ECU's answers decide."""
    deadline = time.monotonic() + within
    while True:
        status, out, err = diag(*args, "--json")
        assert status == 0, err
        answer = json.loads(out)
        if done(answer):
            return answer
        assert time.monotonic() < deadline, f"{args}: still {answer}"


def _codes(answer: Any, flag: str = "testFailed") -> set[str]:
    return {d["dtc"] for d in answer["dtcs"] if flag in d["flags"]}


def test_read_did_prints_the_vin_of_the_description(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    status, out, err = diag("read-did", "F190", "vehicle_speed", "--ecu", "MAB", "--bus", bench.mab)
    assert (status, err) == (0, "")
    lines = out.splitlines()
    assert lines[0] == "MAB: 2 DID(s)"
    assert lines[1].split() == ["F190", "vin", MAB.dids[0xF190].value]
    assert lines[2].split() == ["DD01", "vehicle_speed", "20.00", "m/s"]  # what the MAB got
    status, out, _ = diag("--ecu", "epc", "--bus", bench.epc, "read-did", "vin", "--json")
    assert status == 0
    (record,) = json.loads(out)["dids"]
    assert record == {
        "did": "F190",
        "name": "vin",
        "value": EPC.dids[0xF190].value,
        "unit": "",
        "text": EPC.dids[0xF190].value,
    }


def test_the_session_stays_for_the_next_invocation(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    ecu = ("--ecu", "MAB", "--bus", bench.mab)
    try:
        assert diag("session", "extended", *ecu) == (
            0,
            "MAB: extended session (P2 50 ms, P2* 5000 ms)\n",
            "",
        )
        status, out, _ = diag("read-did", "F186", *ecu)
        assert status == 0 and out.splitlines()[1].split() == [
            "F186",
            "active_session",
            "3",
            "(extended)",
        ]
    finally:
        assert diag("session", "default", *ecu)[0] == 0


def test_the_time_gap_is_written_only_unlocked(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    ecu = ("--ecu", "MAB", "--bus", bench.mab)
    assert diag("session", "default", *ecu)[0] == 0  # locked, whatever ran before
    status, out, _ = diag("read-did", "time_gap", *ecu, "--json")
    before = json.loads(out)["dids"][0]["value"]
    assert diag("write-did", "0100", "1.8", *ecu) == (1, "", SECURITY_DENIED + "\n")
    try:
        status, out, err = diag("write-did", "time_gap", "1.8", *ecu, "--unlock", "1")
        assert (status, out, err) == (0, "MAB: wrote 0100 time_gap = 1.80 s\n", "")
        status, out, _ = diag("read-did", "0x0100", *ecu)
        assert out.splitlines()[1].split() == ["0100", "time_gap", "1.80", "s"]
    finally:
        assert diag("write-did", "time_gap", str(before), *ecu, "--unlock", "1")[0] == 0
        diag("session", "default", *ecu)


def test_read_dtc_shows_a_missing_vehicle_state_and_clear_dtc_clears_it(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    assert VEHICLE_STATE_MISSING is not None
    code = VEHICLE_STATE_MISSING.display
    ecu = ("--ecu", "MAB", "--bus", bench.mab)
    assert diag("clear-dtc", *ecu) == (0, "MAB: cleared all DTCs\n", "")
    bench.tester.pause("PLANT_VehicleState")
    try:
        _poll(diag, ("read-dtc", *ecu), lambda a: code in _codes(a, "confirmedDTC"), within=5.0)
        status, out, err = diag("read-dtc", "--snapshot", "--extended", *ecu)
    finally:
        bench.tester.resume("PLANT_VehicleState")
    assert (status, err) == (0, "")
    lines = out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith(code))
    assert lines[at].split(maxsplit=2) == [
        code,
        "0x2F",
        f"PLANT_VehicleState_missing: {VEHICLE_STATE_MISSING.meaning}",
    ]
    assert lines[at + 1].split() == [
        "testFailed",
        "testFailedThisOperationCycle",
        "pendingDTC",
        "confirmedDTC",
        "testFailedSinceLastClear",
    ]
    assert "vehicle_speed 20.00 m/s" in lines[at + 2].split(", ")  # the last speed it had
    assert lines[at + 3].strip() == (
        "extended data 1: occurrence counter 1, aging counter 0, raw 0100"
    )
    # Healed (every DTC: the MAB's fallback too), then cleared: nothing left to show.
    _poll(diag, ("read-dtc", "--mask", "01", *ecu), lambda a: not a["dtcs"], within=5.0)
    assert diag("clear-dtc", "U1001-87", *ecu) == (0, "MAB: cleared U1001-87\n", "")
    assert diag("clear-dtc", *ecu)[0] == 0
    # Cleared: U1001-87 is gone for good while the vehicle state flows. (Another DTC may
    # fail anew meanwhile: on a loaded host the tester thread playing the MAB's inputs can
    # miss a cycle, and the MAB's fallback then says so, as it should.)
    status, out, _ = diag("read-dtc", *ecu)
    assert status == 0 and code not in out, out


def test_the_epc_without_its_inputs_has_their_dtcs(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    """Alone on its bus the EPC hears none of its inputs. Until the bench says RUN that is
    a partner still booting, not a fault; from RUN on, every input it never heard is."""
    missing = {d.display for d in EPC.dtcs.values() if d.check.startswith("timeout:")}
    status, out, _ = diag("read-dtc", "--ecu", "EPC", "--bus", bench.epc, "--json")
    assert status == 0 and not missing & _codes(json.loads(out)), out
    control = Matrix.load().get("BENCH_Control")
    with can.Bus(interface="canloop", channel=bench.epc.removeprefix("canloop:")) as bus:
        data = control.encode({"ScenarioState": 1, "SimTime": 0.0})
        bus.send(can.Message(arbitration_id=control.frame_id, data=data, is_extended_id=False))
    answer = _poll(
        diag,
        ("read-dtc", "--ecu", "EPC", "--bus", bench.epc),
        lambda a: missing <= _codes(a),
        within=5.0,
    )
    assert all(d["meaning"].endswith("not received within its timeout") for d in answer["dtcs"])


def test_bad_did_name_is_one_line_naming_it(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    status, out, err = diag("read-did", "vin", "vni", "--ecu", "MAB", "--bus", bench.mab)
    assert (status, out) == (2, "")
    assert err.count("\n") == 1
    assert err.startswith("canloop diag: read-did: DID 'vni': MAB has no DID of that name")
    status, _, err = diag("write-did", "time_gap", "fast", "--ecu", "MAB", "--bus", bench.mab)
    assert status == 2 and err.startswith("canloop diag: write-did: VALUE 'fast': time_gap")
    status, _, err = diag("unlock", "5", "--ecu", "MAB", "--bus", bench.mab)
    assert (status, err) == (
        2,
        "canloop diag: unlock: LEVEL 5: MAB has no such security level (levels: 1)\n",
    )


def test_an_ecu_not_on_the_bus_is_a_timeout_naming_its_ids(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    started = time.monotonic()
    status, out, err = diag("read-dtc", "--ecu", "PLANT", "--bus", bench.mab, "--timeout", "0.2")
    took = time.monotonic() - started
    assert (status, out) == (2, "")
    assert err == (
        f"canloop diag: PLANT: no answer within 0.2 s: requested on 0x7E2, "
        f"listened on 0x7EA ({bench.mab})\n"
    )
    assert took < 2.0, f"{took:.2f} s"


def test_the_entry_point(bench: Bench) -> None:
    """The installed ``canloop`` script, as a user runs it."""
    canloop = Path(sys.executable).with_name("canloop")
    out = subprocess.run(
        [str(canloop), "diag", "read-did", "vin", "--ecu", "EPC", "--bus", bench.epc],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[1].split() == ["F190", "vin", EPC.dids[0xF190].value]


def test_reset_restarts_the_mab(bench: Bench, diag) -> None:  # type: ignore[no-untyped-def]
    assert diag("reset", "--ecu", "MAB", "--bus", bench.mab) == (
        0,
        "MAB: hard reset accepted\n",
        "",
    )
    bench.tester.expect("MAB_Heartbeat", {"NodeState": NodeState.INIT}, within=0.5)
    bench.tester.expect("MAB_Heartbeat", {"NodeState": NodeState.RUNNING}, within=5.0)
    status, _, err = diag("reset", "keyoff", "--ecu", "MAB", "--bus", bench.mab)
    assert (status, err) == (
        1,
        "canloop diag: MAB: ECUReset: negative response 0x12 subFunctionNotSupported\n",
    )
