"""What ``canloop diag`` shows and how it reads arguments (canloop/diag/display.py): no bus."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from canloop.diag import display
from canloop.diag.description import j2012, load
from canloop.diag.fault_memory import (
    CLEARED,
    CONFIRMED,
    FAILED_SINCE_CLEAR,
    TEST_FAILED,
    status_flags,
)

MAB = load("MAB")


def test_j2012_codes_of_the_description() -> None:
    assert j2012(0xD00187) == "U1001-87"
    assert j2012(0x500400) == "C1004-00"
    assert j2012(0x000000) == "P0000-00"
    assert j2012(0x8ABCFF) == "B0ABC-FF"
    assert all(d.display == j2012(d.code) for d in MAB.dtcs.values())


@given(st.integers(0, 0xFFFFFF))
def test_parse_dtc_reads_back_what_j2012_shows(code: int) -> None:
    assert display.parse_dtc(j2012(code)) == code
    assert display.parse_dtc(f"{code:06X}") == code


@pytest.mark.parametrize("text", ["X1001-87", "U4001-87", "U1001-8", "U1001", "1234567", "zz"])
def test_parse_dtc_refuses_what_is_not_a_dtc(text: str) -> None:
    with pytest.raises(display.DiagArgumentError, match=f"^DTC {text}: neither J2012"):
        display.parse_dtc(text)


def test_status_flags_in_bit_order() -> None:
    assert status_flags(0) == []
    assert status_flags(CLEARED) == [
        "testNotCompletedSinceLastClear",
        "testNotCompletedThisOperationCycle",
    ]
    assert status_flags(TEST_FAILED | CONFIRMED | FAILED_SINCE_CLEAR) == [
        "testFailed",
        "confirmedDTC",
        "testFailedSinceLastClear",
    ]
    assert len(status_flags(0xFF)) == 8


def test_dids_by_name_or_hex() -> None:
    vin = MAB.dids[0xF190]
    assert display.find_did(MAB, "vin") is vin
    assert display.find_did(MAB, "F190") is vin
    assert display.find_did(MAB, "0xf190") is vin
    with pytest.raises(display.DiagArgumentError, match=r"^DID 'vni': MAB has no DID of that"):
        display.find_did(MAB, "vni")
    with pytest.raises(display.DiagArgumentError, match=r"^DID 1234: MAB has no DID 0x1234 "):
        display.find_did(MAB, "1234")
    with pytest.raises(display.DiagArgumentError, match=r"^DID '12345': MAB has no DID of that"):
        display.find_did(MAB, "12345")  # five digits: not a 2-byte identifier


def test_routines_by_name_or_any_hex() -> None:
    assert display.find_routine(MAB, "actuator_self_test") == (0x0201, "actuator_self_test")
    assert display.find_routine(MAB, "0202") == (0x0202, "mpc_solver_benchmark")
    assert display.find_routine(MAB, "FF00") == (0xFF00, "")  # not described: sent as it is
    with pytest.raises(display.DiagArgumentError, match=r"^routine self_test: not hex nor"):
        display.find_routine(MAB, "self_test")
    assert display.parse_hex_data("01a0ff", "data") == b"\x01\xa0\xff"
    with pytest.raises(display.DiagArgumentError, match=r"^data 1: not hex bytes"):
        display.parse_hex_data("1", "data")


def test_values_a_codec_cannot_carry_are_refused() -> None:
    time_gap = MAB.did_named("time_gap")  # u16, 0.01 s
    assert display.parse_value(time_gap, "1.8") == 1.8
    assert display.parse_value(time_gap, "5") == 5.0  # beyond max: the ECU's to refuse
    for text in ("fast", "nan", "-0.01", "655.36", "inf"):
        with pytest.raises(display.DiagArgumentError, match=rf"^VALUE '{text}': time_gap \(u16\)"):
            display.parse_value(time_gap, text)
    force = MAB.did_named("traction_force_request")  # i32, 0.1 N
    assert display.parse_value(force, "-1500.5") == -1500.5
    vin = MAB.did_named("vin")
    assert display.parse_value(vin, "WCLBENCH000000002") == "WCLBENCH000000002"
    with pytest.raises(display.DiagArgumentError, match="up to 17 ASCII characters"):
        display.parse_value(vin, "W" * 18)


def test_values_print_with_their_unit_and_scale() -> None:
    assert display.format_value(MAB.did_named("time_gap"), 1.8) == "1.80 s"
    assert display.format_value(MAB.did_named("bench_time"), 12.3456) == "12.346 s"
    assert display.format_value(MAB.did_named("node_state"), 1.0) == "1"
    assert display.format_value(MAB.did_named("active_session"), 3.0) == "3 (extended)"
    assert display.format_value(MAB.did_named("vin"), "WCLBENCH000000001") == "WCLBENCH000000001"


def test_a_dtc_record_and_its_lines() -> None:
    record = display.dtc_record(MAB, 0xD00187, 0x29)
    record["snapshot"] = [display.did_record(MAB.did_named("vehicle_speed"), 20.0)]
    record["extended"] = [display.extended_record(1, b"\x02\x00")]
    assert display.format_dtc(record) == [
        "U1001-87  0x29  PLANT_VehicleState_missing: "
        "PLANT_VehicleState not received within its timeout",
        "          testFailed confirmedDTC testFailedSinceLastClear",
        "          snapshot: vehicle_speed 20.00 m/s",
        "          extended data 1: occurrence counter 2, aging counter 0, raw 0200",
    ]
    foreign = display.dtc_record(MAB, 0x123456, 0x00)
    assert display.format_dtc(foreign) == [
        "P1234-56  0x00  not in the description",
        "          no status bit set",
    ]
    assert display.extended_record(2, b"\x07") == {"record": 2, "raw": "07"}
