"""The diagnostic descriptions: the three ECUs' files load, agree with the DBC, and a bad
file fails with one line naming the file, the key and what is wrong."""

from __future__ import annotations

from pathlib import Path

import pytest

from canloop.com.matrix import Matrix
from canloop.com.node import CONTROL_MESSAGE
from canloop.diag import description as diag_description
from canloop.diag.description import DiagDescriptionError

ECUS = ("MAB", "EPC", "PLANT")
IDENTIFICATION = {0xF186, 0xF187, 0xF18C, 0xF190, 0xF195}


@pytest.mark.parametrize("ecu", ECUS)
def test_each_description_agrees_with_the_dbc(ecu: str, matrix: Matrix) -> None:
    description = diag_description.load(ecu)
    assert description.ecu == ecu
    assert set(description.dids) >= IDENTIFICATION
    if ecu != "PLANT":  # the PLANT's road load is fixed per run
        assert any(d.writable and d.write_security for d in description.dids.values())
    received = {s.name for s in matrix.received_by(ecu)}
    sent = {s.name for s in matrix.sent_by(ecu)}
    for dtc in description.dtcs.values():
        kind, _, message = dtc.check.partition(":")
        if kind in ("timeout", "crc", "counter", "length", "range", "secoc"):
            assert message in received, dtc  # a receive check of a message it receives
    for did in description.dids.values():
        if did.source and did.source.startswith(("rx:", "tx:")):
            message, signal = did.source[3:].split(".")
            assert message in (received if did.source.startswith("rx:") else sent), did
            assert signal in matrix.get(message).app_signals, did
    used = set()
    for other in ECUS:
        d = diag_description.load(other)
        used |= {d.request_id, d.response_id}
    assert len(used) == 2 * len(ECUS)  # every ECU its own pair
    assert not used & {s.frame_id for s in matrix.messages}  # and none a DBC message's


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


GOOD_ECU = '[ecu]\nname = "X"\nrequest_id = 0x7E0\nresponse_id = 0x7E8\nfunctional_id = 0x7DF\n'


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[ecu\n", "not TOML"),
        ('[ecu]\nname = "X"\n', "ecu.request_id: missing"),
        (GOOD_ECU.replace("0x7E0", "0x1000"), "ecu.request_id: 0x1000 is not an 11-bit CAN ID"),
        (GOOD_ECU.replace('"X"', "3"), "ecu.name: expected str, got 3"),
        (GOOD_ECU + '[[did]]\nid = 1\nname = "a"\ncodec = { type = "f64" }\nvalue = 1\n',
         "did[0].codec.type: unknown codec 'f64'"),
        (GOOD_ECU + '[[did]]\nid = 1\nname = "a"\ncodec = { type = "u8" }\n',
         "did[0]: needs exactly one of value, source, calibration"),
        (GOOD_ECU + '[[did]]\nid = 1\nname = "a"\ncodec = { type = "ascii", length = 2 }\n'
         'value = "abc"\n', "did[0].value: 'abc' is longer than 2 characters"),
        (GOOD_ECU + '[[did]]\nid = 1\nname = "a"\ncodec = { type = "u8" }\ncalibration = "k"\n',
         "security level 1 is not declared"),
        (GOOD_ECU + '[[security]]\nlevel = 1\nsecret = "00"\n', "security[0].secret: 1 bytes"),
        (GOOD_ECU + '[[did]]\nid = 1\nname = "a"\ncodec = { type = "bytes", length = 4093 }\n'
         'block = "b"\n', "did[0].codec.length: the bytes codec needs a length of 1..4092"),
        (GOOD_ECU + '[[did]]\nid = 1\nname = "a"\ncodec = { type = "bytes", length = 8 }\n'
         'value = "abc"\n', "did[0]: a block has the bytes codec, and only a block has it"),
        (GOOD_ECU + '[[did]]\nid = 1\nname = "a"\ncodec = { type = "u8" }\nblock = "b"\n',
         "did[0]: a block has the bytes codec, and only a block has it"),
        (GOOD_ECU + '[fault_memory]\nsnapshot_dids = [0xDD00]\n',
         "fault_memory.snapshot_dids: 0xDD00 is not a declared DID"),
        (GOOD_ECU + '[[routine]]\nid = 1\nname = "r"\nsessions = ["factory"]\n',
         "routine[0].sessions: unknown session 'factory'"),
    ],
)  # fmt: skip
def test_a_bad_file_names_the_key_and_the_problem(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(DiagDescriptionError) as raised:
        diag_description.read(path)
    assert str(raised.value).startswith(f"{path}: ")
    assert message in str(raised.value)
    assert "\n" not in str(raised.value)


def test_a_missing_description_says_so(tmp_path: Path) -> None:
    with pytest.raises(DiagDescriptionError, match="no such diagnostic description"):
        diag_description.load("NOPE", tmp_path)


@pytest.mark.parametrize("ecu", ECUS)
def test_every_receive_check_of_every_received_message_is_a_dtc(ecu: str, matrix: Matrix) -> None:
    """What COM checks on a message the ECU receives (its DBC receivers) has a DTC: the
    timeout of a cyclic one, its length and ranges, its E2E CRC and counter, its MAC. The
    bench's own BENCH_Control is the tester's, not a vehicle signal: no DTC."""
    checks = {dtc.check for dtc in diag_description.load(ecu).dtcs.values()}
    expected = set()
    for spec in matrix.received_by(ecu):
        if spec.name == CONTROL_MESSAGE:
            continue
        kinds = ["length", "range"]
        kinds += ["timeout"] if spec.cycle_time else []
        kinds += ["crc", "counter"] if spec.e2e else []
        kinds += ["secoc"] if spec.secoc is not None else []
        expected |= {f"{kind}:{spec.name}" for kind in kinds}
    assert sorted(expected - checks) == []


@pytest.mark.parametrize("ecu", ECUS)
def test_the_dbc_declares_each_ecus_diagnostic_ids(ecu: str, matrix: Matrix) -> None:
    """The request/response IDs of the description are the DBC's diagnostic messages (so
    trace readers and rate checks know their frames), the tester (BENCH) sends the requests
    and the ECU its responses; the functional request is one for all."""
    description = diag_description.load(ecu)
    request, response = matrix.diagnostic_of(ecu)
    assert (request.frame_id, request.sender) == (description.request_id, "BENCH")
    assert (response.frame_id, response.sender) == (description.response_id, ecu)
    (functional,) = [d for d in matrix.diagnostic if d.request and d.ecu is None]
    assert functional.frame_id == description.functional_id
    assert not matrix.diagnostic_ids & {s.frame_id for s in matrix.messages}
