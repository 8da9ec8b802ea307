"""Every fault class of docs/safe_states.md, injected into the running closed loop.

One virtual-time bench run of the catch-up scenario, started already following (35 m at
20 m/s), with one fault window after the other; each test asserts one window from the
trace: the MAB's safe state within the time the table states (FallbackActive 1, no
traction, braking bounded), held through the fault, left again after it — or, for the
faults the ECUs only degrade for, no fallback at all. No collision anywhere.
"""

from __future__ import annotations

from typing import Any

import pytest

from bench.faults import checks as fault_checks
from bench.trace import checks
from canloop.com.matrix import Matrix
from tests.fault_runs import FaultRun, run_following

#: (name, fault entry, safe state within s | None = no fallback, recovered within s)
WINDOWS: list[tuple[str, dict[str, Any], float | None, float]] = [
    ("EPC_Lead timeout", {"kind": "stop", "message": "EPC_Lead", "start": 4, "end": 6}, 0.35, 0.3),
    ("EPC_Lead bad CRC", {"kind": "corrupt", "message": "EPC_Lead", "start": 8, "end": 9,
                          "params": {"bits": [3]}}, 0.35, 0.3),
    ("EPC_Lead stuck counter", {"kind": "counter", "message": "EPC_Lead", "start": 11,
                                "end": 12, "params": {"mode": "repeat"}}, 0.35, 0.3),
    ("EPC_Lead negative speed", {"kind": "set", "message": "EPC_Lead", "start": 14, "end": 15,
                                 "params": {"signal": "Speed", "value": -5.0}}, 0.25, 0.9),
    ("PLANT_VehicleState timeout", {"kind": "stop", "message": "PLANT_VehicleState",
                                    "start": 17, "end": 18}, 0.25, 0.3),
    ("PLANT_VehicleState wrong checksum", {"kind": "crc", "message": "PLANT_VehicleState",
                                           "start": 20, "end": 21}, 0.25, 0.3),
    ("PLANT_VehicleState skipping counter", {"kind": "counter", "message": "PLANT_VehicleState",
                                             "start": 23, "end": 24,
                                             "params": {"mode": "skip"}}, 0.25, 0.3),
    ("ENV_RadarObject timeout (EPC: lead unknown)", {"kind": "stop", "message": "ENV_RadarObject",
                                                    "start": 31, "end": 33}, 0.45, 0.5),
    ("PLANT_VehicleState lost at the EPC only", {"kind": "stop", "message": "PLANT_VehicleState",
                                                "direction": "rx", "node": "EPC", "start": 35,
                                                "end": 37}, 0.35, 0.5),
    ("EPC_RoutePlan timeout", {"kind": "stop", "message": "EPC_RoutePlan", "start": 39,
                               "end": 40}, 0.5, 0.3),
    ("ENV_V2VForecast timeout (degraded only)", {"kind": "stop", "message": "ENV_V2VForecast",
                                                "start": 42, "end": 44}, None, 0.0),
    ("EPC_LeadForecast timeout (degraded only)", {"kind": "stop", "message": "EPC_LeadForecast",
                                                 "start": 46, "end": 48}, None, 0.0),
]  # fmt: skip
#: A speed that jumps 5 m/s down and, 2 s later, back: each jump is not believed for the
#: acceleration-consistency window (1 s) plus the recovery time (0.5 s); in between the
#: offset speed is consistent with itself again and taken (no second speed source).
SPEED_JUMP = {"kind": "set", "message": "PLANT_VehicleState", "start": 26, "end": 28,
              "params": {"signal": "VehicleSpeed", "offset": -5.0}}  # fmt: skip
BUS_OFF = {"kind": "bus_off", "node": "MAB", "start": 50, "end": 51}
RUN_TIME = 54.0
#: The DTC each fault sets, read from the fault memory after the run: (ecu, check, first
#: failure within s of the fault's start, occurrences over the whole run). Supervision
#: reports every 100 ms and fails on the second failed report; a timeout first has to
#: elapse (30-150 ms), and a message whose frames COM rejects (CRC, counter) also times
#: out, which is why a timeout DTC counts the CRC and counter windows too.
#: ``None`` for the time: the DTC first failed in an earlier window (its snapshot is of that
#: one); the occurrence count shows this fault set it again.
DTCS: dict[str, tuple[str, str, float | None, int | None]] = {
    "EPC_Lead timeout": ("MAB", "timeout:EPC_Lead", 0.4, None),
    "EPC_Lead bad CRC": ("MAB", "crc:EPC_Lead", 0.3, 1),
    "EPC_Lead stuck counter": ("MAB", "counter:EPC_Lead", 0.3, 1),
    "EPC_Lead negative speed": ("MAB", "plausibility:lead", 0.3, None),
    "PLANT_VehicleState timeout": ("MAB", "timeout:PLANT_VehicleState", 0.3, 3),
    "PLANT_VehicleState wrong checksum": ("MAB", "crc:PLANT_VehicleState", 0.3, 1),
    "PLANT_VehicleState skipping counter": ("MAB", "counter:PLANT_VehicleState", 0.3, 1),
    "ENV_RadarObject timeout (EPC: lead unknown)": ("EPC", "timeout:ENV_RadarObject", 0.5, 1),
    # At the EPC: 17 s, the CRC window (20 s; its counter window passes its longer timeout)
    # and this one; at the MAB: 17, 20 and 23 s, and not this one.
    "PLANT_VehicleState lost at the EPC only": ("EPC", "timeout:PLANT_VehicleState", None, 3),
    "EPC_RoutePlan timeout": ("MAB", "timeout:EPC_RoutePlan", 0.5, 1),
    "ENV_V2VForecast timeout (degraded only)": ("EPC", "timeout:ENV_V2VForecast", 0.5, 1),
    "EPC_LeadForecast timeout (degraded only)": ("MAB", "timeout:EPC_LeadForecast", 0.5, 1),
}
#: Set by the faults without being theirs alone: the MAB's fallback (every safe state), the
#: EPC's view of PLANT_VehicleState's CRC and counter windows, the PLANT's of the bus-off MAB.
ALSO_SET = {
    ("MAB", "fallback"),
    ("EPC", "crc:PLANT_VehicleState"),
    ("EPC", "counter:PLANT_VehicleState"),
    ("PLANT", "timeout:MAB_LongCmd"),
    ("PLANT", "timeout:MAB_SteerCmd"),
    ("PLANT", "fallback"),
}


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> FaultRun:
    matrix = Matrix.load()
    plan = {"faults": [w[1] for w in WINDOWS] + [SPEED_JUMP, BUS_OFF]}
    faulted = run_following(plan, tmp_path_factory.mktemp("safe-states"), matrix, run_time=RUN_TIME)
    assert faulted.result.ok, (faulted.result.aborted, faulted.result.run_dir)
    return faulted


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "fault", "within", "recovery"), WINDOWS, ids=[w[0] for w in WINDOWS]
)
def test_fault_window(
    run: FaultRun, name: str, fault: dict[str, Any], within: float | None, recovery: float
) -> None:
    start, end = run.at(fault["start"]), run.at(fault["end"])
    if within is None:
        checks.assert_all(fault_checks.no_fallback(run.trace, start=start, end=end + 1.0))
        return
    checks.assert_all(
        fault_checks.safe_state_within(run.trace, start=start, within=within, end=end),
        fault_checks.recovers_within(run.trace, end=end, within=recovery, until=end + 2.0),
    )


@pytest.mark.slow
def test_a_speed_jump_is_not_believed_until_consistent_again(run: FaultRun) -> None:
    start, end = run.at(SPEED_JUMP["start"]), run.at(SPEED_JUMP["end"])
    checks.assert_all(
        fault_checks.safe_state_within(run.trace, start=start, within=0.25, end=start + 1.2),
        fault_checks.safe_state_within(run.trace, start=end, within=0.25, end=end + 1.2),
        fault_checks.recovers_within(run.trace, end=end + 1.2, within=0.6, until=end + 3.0),
    )


@pytest.mark.slow
def test_no_collision_and_the_gap_stays_near_d_min(run: FaultRun) -> None:
    checks.assert_all(
        fault_checks.no_collision(run.trace),
        checks.signal_bounds(run.trace, "ENV_GroundTruth", "TrueGap", low=25.0),
    )


@pytest.mark.slow
def test_a_bus_off_mab_survives_and_sends_again(run: FaultRun) -> None:
    """The node runtime counts the refused sends and goes on; the plant coasts meanwhile."""
    start, end = run.at(BUS_OFF["start"]), run.at(BUS_OFF["end"])
    mab = run.node("MAB")
    assert mab["exit_code"] == 0
    assert mab["stats"]["send_errors"] >= 50 * 1.0  # MAB_LongCmd alone: 50 frames/s
    gap = checks.no_gaps(run.trace.window(start - 0.5, end + 0.5), "MAB_LongCmd")
    assert not gap.passed and gap.measured == pytest.approx(1.0, abs=0.05), gap.message
    checks.no_gaps(run.trace.window(end + 0.1, end + 2.0), "MAB_LongCmd").assert_ok()
    lost = [e for e in mab["events"] if e["event"] == "heartbeat lost" and "sim_t" in e]
    assert lost and BUS_OFF["start"] < lost[0]["sim_t"] <= BUS_OFF["start"] + 0.45


@pytest.mark.slow
def test_every_fault_did_what_the_plan_says(run: FaultRun) -> None:
    counted = {
        f["fault"]: f
        for record in run.result.nodes.values()
        for f in (record["stats"] or {}).get("faults", [])
    }
    assert len(counted) == len(WINDOWS) + 2
    rx = run.node("MAB")["stats"]["rx"]
    assert rx["bad_crc"] >= 2 * 20 and rx["repeated_counter"] >= 19 and rx["wrong_sequence"] >= 99
    implausible = run.node("MAB")["stats"]["app"]["implausible"]
    assert implausible["lead speed out of range"] >= 9
    assert implausible["ego speed step"] >= 2


@pytest.mark.slow
@pytest.mark.parametrize("name", list(DTCS))
def test_each_fault_sets_its_dtc_in_time_and_it_heals(run: FaultRun, name: str) -> None:
    """Read over UDS after the run, as a tester would: the DTC's snapshot says when it first
    failed, its status that it healed once the fault was over."""
    fault = next(w[1] for w in WINDOWS if w[0] == name)
    ecu, check, within, occurrences = DTCS[name]
    start = run.at(fault["start"])
    checks.assert_all(
        fault_checks.dtc_recorded(
            run.result.diagnostics, ecu, check, start=start, within=within, occurrences=occurrences
        )
    )


@pytest.mark.slow
def test_no_dtc_without_a_fault(run: FaultRun) -> None:
    expected = {(ecu, check) for ecu, check, _, _ in DTCS.values()} | ALSO_SET
    fault_checks.no_other_dtcs(run.result.diagnostics, expected).assert_ok()
    for check in ("timeout:MAB_LongCmd", "fallback"):  # the bus-off MAB, seen by the PLANT
        checks.assert_all(
            fault_checks.dtc_recorded(
                run.result.diagnostics, "PLANT", check, start=run.at(50), within=0.3
            )
        )
