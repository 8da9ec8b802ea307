"""E2E profiles chosen per message in the DBC (tests/files/e2e_profiles.dbc): what the matrix
reads, tx -> rx round trips, what supervision rejects, and DBC mistakes named clearly."""

from __future__ import annotations

import re
from pathlib import Path

import can
import crccheck  # type: ignore[import-untyped]
import pytest

from canloop.com import e2e
from canloop.com.matrix import Matrix, MatrixError, MessageSpec
from canloop.com.rx import Receiver
from canloop.com.tx import TxState

FIXTURE = Path(__file__).parent / "files" / "e2e_profiles.dbc"

# message -> (profile, Data ID, CRC byte, counter modulo)
EXPECTED = {
    "E2E_Canloop": (e2e.CANLOOP, 0x110, 7, 16),
    "E2E_P01Both": (e2e.P01, 0x123, 0, 15),
    "E2E_P01Alt": (e2e.P01, 0x4567, 0, 15),
    "E2E_P01Low": (e2e.P01, 0x122, 0, 15),
    "E2E_P01Nibble": (e2e.P01, 0xABC, 0, 15),
    "E2E_P01CrcLast": (e2e.P01, 0x123, 7, 15),
    "E2E_P02": (e2e.P02, None, 0, 16),
    "E2E_P05": (e2e.P05, 0x1234, 0, 256),
    "E2E_P05Offset": (e2e.P05, 0x141, 4, 256),
}
NAMES = sorted(EXPECTED)


@pytest.fixture(scope="module")
def profiles() -> Matrix:
    return Matrix.load(FIXTURE)


def _frame(tx: TxState, name: str, value: float) -> can.Message:
    tx.update(name, {"Value": value})
    (frame,) = tx.frames(name)
    return frame


def _copy(frame: can.Message, data: bytes | bytearray) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=False, data=data)


def _reference_ok(spec: MessageSpec, data: bytes | bytearray) -> bool:
    """An implementation other than ours, where one covers the message's layout."""
    protection = spec.protection
    assert protection is not None
    if isinstance(protection, e2e.CanloopProfile):
        return data[protection.crc_byte] == e2e.message_crc(
            spec.frame_id, data, protection.crc_byte
        )
    if isinstance(protection, e2e.Profile02):
        import cantools.autosar

        ids = protection.data_ids
        return bool(cantools.autosar.check_profile2_crc(bytes(data), ids[data[1] & 0x0F]))
    if isinstance(protection, e2e.Profile01) and protection.crc_byte != 0:
        # autosar-e2e puts the header at bytes 0-1 only: crccheck's CRC-8 SAE J1850 with init
        # 0 and the final XOR undone, over the NIBBLE-mode Data ID bytes and bytes 0..6.
        assert (protection.mode, protection.crc_byte) == ("NIBBLE", 7)
        prefix = bytes([protection.data_id & 0xFF, 0])
        return data[7] == crccheck.crc.Crc8SaeJ1850.calc(prefix + data[:7], initvalue=0) ^ 0xFF
    reference = pytest.importorskip("e2e", reason="autosar-e2e (test extra) not installed")
    if isinstance(protection, e2e.Profile05):
        offset = protection.crc_byte
        return bool(reference.p05.e2e_p05_check(data, protection.data_id, offset=offset))
    assert isinstance(protection, e2e.Profile01)
    mode = getattr(reference.p01, f"E2E_P01_DATAID_{protection.mode}")
    return bool(reference.p01.e2e_p01_check(data, protection.data_id, data_id_mode=mode))


def test_the_matrix_reads_each_message_profile(profiles: Matrix) -> None:
    for name, (profile, data_id, crc_byte, modulo) in EXPECTED.items():
        spec = profiles.get(name)
        assert spec.protection is not None and spec.e2e
        assert spec.protection.profile == profile, name
        assert getattr(spec.protection, "data_id", None) == data_id, name
        assert (spec.crc_byte, spec.counter_modulo) == (crc_byte, modulo), name
        assert e2e.DATA_ID_NIBBLE_SIGNAL not in spec.app_signals  # the profile sets it
    assert profiles.get("E2E_P02").protection.data_ids[:4] == (0x42, 0x52, 0x55, 0x53)  # type: ignore[union-attr]


def test_canloop_dbc_keeps_the_canloop_profile(matrix: Matrix) -> None:
    protected = [spec for spec in matrix.messages if spec.protection is not None]
    assert sorted(spec.name for spec in protected) == [
        "ENV_DriverInput",
        "EPC_CloudPlan",
        "EPC_Lead",
        "MAB_LongCmd",
        "MAB_SteerCmd",
        "PLANT_VehicleState",
    ]
    assert {spec.protection.profile for spec in protected} == {e2e.CANLOOP}  # type: ignore[union-attr]


@pytest.mark.parametrize("name", NAMES)
def test_round_trip_through_tx_and_rx(profiles: Matrix, name: str) -> None:
    spec = profiles.get(name)
    tx, rx = TxState([spec]), Receiver(profiles, [spec])
    modulo = spec.counter_modulo
    assert modulo is not None
    for i in range(2 * modulo + 3):  # wraps the counter twice
        frame = _frame(tx, name, 0.5 * i)
        accepted = rx.feed(frame, now=0.01 * i)
        assert accepted is not None, (i, frame.data.hex())
        assert accepted[1].signals["Counter"] == i % modulo
        assert accepted[1].signals["Value"] == pytest.approx(0.5 * i)
    assert rx.stats.rejected == 0 and rx.stats.accepted == 2 * modulo + 3


@pytest.mark.parametrize("name", NAMES)
def test_sent_frames_pass_an_independent_check(profiles: Matrix, name: str) -> None:
    spec = profiles.get(name)
    tx = TxState([spec])
    for i in range(20):
        frame = _frame(tx, name, 0.5 * i)
        assert _reference_ok(spec, frame.data), frame.data.hex()


@pytest.mark.parametrize("name", NAMES)
def test_a_flipped_bit_is_rejected_and_updates_nothing(profiles: Matrix, name: str) -> None:
    spec = profiles.get(name)
    tx, rx = TxState([spec]), Receiver(profiles, [spec])
    assert rx.feed(_frame(tx, name, 1.0), now=0.0) is not None
    good = _frame(tx, name, 2.0)
    before = rx.latest(name)
    for bit in range(spec.length * 8):
        data = bytearray(good.data)
        data[bit // 8] ^= 1 << (bit % 8)
        assert rx.feed(_copy(good, data), now=0.01) is None, bit
    assert rx.latest(name) is before
    assert rx.stats.bad_crc + rx.stats.out_of_range == spec.length * 8
    assert rx.feed(good, now=0.01) is not None  # the intact frame still passes


@pytest.mark.parametrize("name", NAMES)
def test_an_old_counter_is_rejected(profiles: Matrix, name: str) -> None:
    spec = profiles.get(name)
    tx, rx = TxState([spec]), Receiver(profiles, [spec])
    frames = [_frame(tx, name, float(i)) for i in range(6)]
    for i, frame in enumerate(frames):
        assert rx.feed(frame, now=0.01 * i) is not None
    assert rx.feed(frames[5], now=0.06) is None  # the last one again
    assert rx.stats.repeated_counter == 1
    assert rx.feed(frames[1], now=0.07) is None  # an old one: a jump backwards
    assert rx.stats.wrong_sequence == 1
    assert rx.latest(name).signals["Value"] == 5.0  # type: ignore[union-attr]


def test_profile1_counter_15_is_rejected_even_with_a_good_crc(profiles: Matrix) -> None:
    spec = profiles.get("E2E_P01Both")
    protection = spec.protection
    assert protection is not None
    tx, rx = TxState([spec]), Receiver(profiles, [spec])
    assert rx.feed(_frame(tx, spec.name, 1.0), now=0.0) is not None  # counter 0
    frame = _frame(tx, spec.name, 2.0)  # counter 1
    forged = bytearray(frame.data)
    forged[1] = (forged[1] & 0xF0) | 15
    protection.seal(forged)
    assert rx.feed(_copy(frame, forged), now=0.01) is None
    assert rx.stats.wrong_sequence == 1 and rx.stats.bad_crc == 0
    assert rx.feed(frame, now=0.02) is not None  # 1 follows 0: the 15 left no state


def test_profile1_nibble_mismatch_is_rejected_even_with_a_good_crc(profiles: Matrix) -> None:
    spec = profiles.get("E2E_P01Nibble")
    protection = spec.protection
    assert protection is not None
    tx, rx = TxState([spec]), Receiver(profiles, [spec])
    frame = _frame(tx, spec.name, 1.0)
    assert frame.data[1] >> 4 == 0xA  # the Data ID 0xABC's nibble, sent
    other = bytearray(frame.data)
    other[1] = (other[1] & 0x0F) | 0xB << 4  # another sender's Data ID 0xBBC
    protection.seal(other)
    assert rx.feed(_copy(frame, other), now=0.0) is None and rx.stats.bad_crc == 1


def test_the_canloop_profile_is_not_accepted_as_profile1(profiles: Matrix) -> None:
    # What issue 19 is about: canloop's CRC over the same bytes fails a real profile-1 check.
    spec = profiles.get("E2E_P01Both")
    tx, rx = TxState([spec]), Receiver(profiles, [spec])
    frame = _frame(tx, spec.name, 1.0)
    data = bytearray(frame.data)
    canloop = e2e.CanloopProfile(0x123, 0, 16)  # Data ID 0x123 as well
    canloop.seal(data)
    assert data != frame.data
    assert rx.feed(_copy(frame, data), now=0.0) is None and rx.stats.bad_crc == 1


def test_a_profile2_frame_with_another_data_id_list_is_rejected(profiles: Matrix) -> None:
    spec = profiles.get("E2E_P02")
    tx, rx = TxState([spec]), Receiver(profiles, [spec])
    frame = _frame(tx, spec.name, 1.0)
    data = bytearray(frame.data)
    e2e.Profile02(tuple(range(16))).seal(data)  # a sender configured with other Data IDs
    assert rx.feed(_copy(frame, data), now=0.0) is None and rx.stats.bad_crc == 1


# -- DBC mistakes --------------------------------------------------------------------------


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = FIXTURE.read_text()
    assert old in text, old
    path = tmp_path / "variant.dbc"
    path.write_text(text.replace(old, new, 1))
    return path


BAD_DBCS = [
    (  # not one of the profiles
        '"canloop","P01","P02","P05";',
        '"canloop","P01","P02","P05","P04";\nBA_ "E2EProfile" BO_ 272 4;',
        r"E2E_Canloop: E2EProfile 'P04' is not one of canloop, P01, P02, P05",
    ),
    (  # an enum index past its choices
        'BA_ "E2EProfile" BO_ 288 1;',
        'BA_ "E2EProfile" BO_ 288 9;',
        r"E2E_P01Both: E2EProfile 9 is not one of",
    ),
    (
        '"BOTH","ALT","LOW","NIBBLE";',
        '"BOTH","ALT","LOW","NIBBLE","HIGH";\nBA_ "E2EDataIDMode" BO_ 288 4;',
        r"E2E_P01Both \(E2EProfile P01\): E2EDataIDMode 'HIGH' is not one of",
    ),
    (  # the mode of another profile
        'BA_ "E2EDataID" BO_ 320 4660;',
        'BA_ "E2EDataID" BO_ 320 4660;\nBA_ "E2EDataIDMode" BO_ 320 1;',
        r"E2E_P05 \(E2EProfile P05\): E2EDataIDMode applies to P01 only",
    ),
    (
        'BA_ "E2EDataIDList" BO_ 304 "0x42 0x52 0x55 0x53',
        'BA_ "E2EDataIDList" BO_ 304 "0x52 0x55 0x53',
        r"E2E_P02: profile P02 needs E2EDataIDList: 16 Data IDs",
    ),
    (
        'BA_ "E2EDataIDList" BO_ 304 "0x42',
        'BA_ "E2EDataIDList" BO_ 304 "0x142',
        r"E2E_P02: profile P02 needs E2EDataIDList",
    ),
    (
        'BA_ "E2EDataIDList" BO_ 304 "0x42 0x52 0x55 0x53 0x41 0x20 0x48 0x59 0x50 0x4F 0x57 0x45 '
        '0x52 0x20 0x41 0x47";',
        "",
        r"E2E_P02: profile P02 needs E2EDataIDList.*got ''",
    ),
    (
        ' SG_ Counter : 8|4@1+ (1,0) [0|15] "" B\n SG_ Mode : 12|4@1+',
        ' SG_ Counter : 12|4@1+ (1,0) [0|15] "" B\n SG_ Mode : 8|4@1+',
        r"E2E_P02 \(E2EProfile P02\): CRC must be byte 0 and Counter the low nibble of byte 1",
    ),
    (
        ' SG_ CRC : 32|16@1+ (1,0) [0|65535] "" B\n SG_ Counter : 48|8@1+',
        ' SG_ CRC : 40|16@1+ (1,0) [0|65535] "" B\n SG_ Counter : 32|8@1+',
        r"E2E_P05Offset \(E2EProfile P05\): CRC must be 16 bits, byte aligned, and Counter",
    ),
    (
        ' SG_ Counter : 8|4@1+ (1,0) [0|15] "" B\n SG_ Flag : 12|1@1+',
        ' SG_ Counter : 8|3@1+ (1,0) [0|7] "" B\n SG_ Flag : 12|1@1+',
        r"E2E_P01Both \(E2EProfile P01\): Counter must be 4 bits at a multiple of 4",
    ),
    (  # NIBBLE without the nibble's signal
        ' SG_ DataIDNibble : 12|4@1+ (1,0) [0|15] "" B\n SG_ Value : 16|16',
        " SG_ Value : 16|16",
        r"E2E_P01Nibble \(E2EProfile P01\): a DataIDNibble signal goes with P01 Data ID mode",
    ),
    (  # a nibble signal where the mode has none
        ' SG_ Flag : 12|1@1+ (1,0) [0|1] "" B',
        ' SG_ DataIDNibble : 12|4@1+ (1,0) [0|15] "" B',
        r"E2E_P01Both \(E2EProfile P01\): a DataIDNibble signal goes with",
    ),
    (
        'BA_ "E2EDataID" BO_ 291 2748;',
        'BA_ "E2EDataID" BO_ 291 4660;',
        r"E2E_P01Nibble: Data ID 0x1234 \(E2EDataID\) is outside 0..0xFFF",
    ),
    (  # the canloop profile's Data ID is its frame ID
        'BA_ "E2EProfile" BO_ 288 1;',
        'BA_ "E2EProfile" BO_ 288 1;\nBA_ "E2EDataID" BO_ 272 5;',
        r"E2E_Canloop \(E2EProfile canloop\): its Data ID is the frame ID",
    ),
    (  # E2E attributes on a message without a CRC
        ' SG_ Counter : 48|4@1+ (1,0) [0|15] "" B\n SG_ CRC : 56|8@1+ (1,0) [0|255] "" B\n\n'
        "BO_ 288",
        ' SG_ Counter : 48|4@1+ (1,0) [0|15] "" B\n\nBO_ 288',
        None,  # set below: needs the profile on 272 too
    ),
    (  # an authenticated message stays on the canloop profile
        ' SG_ Value : 16|16@1+ (0.1,0) [0|1000] "" B\n\nBO_ 289',
        ' SG_ Value : 16|16@1+ (0.1,0) [0|1000] "" B\n SG_ MAC : 32|20@1+ (1,0) [0|1048575] "" B'
        "\n\nBO_ 289",
        r"E2E_P01Both: an authenticated message uses the canloop E2E profile",
    ),
]


@pytest.mark.parametrize(("old", "new", "error"), [c for c in BAD_DBCS if c[2]])
def test_dbc_mistakes_are_named(tmp_path: Path, old: str, new: str, error: str) -> None:
    with pytest.raises(MatrixError, match=error) as caught:
        Matrix.load(_variant(tmp_path, old, new))
    assert "variant.dbc" in str(caught.value)


def test_e2e_attributes_without_a_crc_are_an_error(tmp_path: Path) -> None:
    old, new, _ = next(c for c in BAD_DBCS if c[2] is None)
    path = _variant(tmp_path, old, new)
    path.write_text(path.read_text() + 'BA_ "E2EProfile" BO_ 272 1;\n')
    message = "E2E_Canloop sets E2EProfile P01 but has no CRC signal"
    with pytest.raises(MatrixError, match=re.escape(message)):
        Matrix.load(path)


def test_the_profile_default_comes_from_the_attribute_definition(tmp_path: Path) -> None:
    # BA_DEF_DEF_ "E2EProfile" "P01": every protected message without its own value is P01.
    path = _variant(
        tmp_path, 'BA_DEF_DEF_  "E2EProfile" "canloop";', 'BA_DEF_DEF_  "E2EProfile" "P01";'
    )
    spec = Matrix.load(path).get("E2E_Canloop")
    assert spec.protection is not None and spec.protection.profile == e2e.P01
    assert spec.counter_modulo == 15 and spec.protection.data_id == 0x110  # type: ignore[attr-defined]
