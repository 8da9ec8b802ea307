"""The generated payload codecs (canloop.com.codec) give cantools' results exactly: same
values, same number types, same key order, same bytes, same errors."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.perf import com_suite
from canloop import DEFAULT_DBC
from canloop.com.codec import compile_codec, compile_range_check
from canloop.com.matrix import Matrix, MessageSpec
from tests.test_trace_decode import SYNTHETIC_DBC

OUR = Matrix.load(DEFAULT_DBC)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Matrix:
    path: Path = tmp_path_factory.mktemp("dbc") / "synthetic.dbc"
    path.write_text(SYNTHETIC_DBC)
    return Matrix.load(path)


def _reference_decode(spec: MessageSpec, data: bytes) -> dict[str, float]:
    return spec.message.decode(data, decode_choices=False, scaling=True)  # type: ignore[return-value]


def _reference_encode(spec: MessageSpec, values: dict[str, float]) -> bytes:
    return bytes(spec.message.encode(values, scaling=True, strict=False))


def _typed(values: dict[str, float]) -> list[tuple[str, type, float]]:
    return [(k, type(v), v) for k, v in values.items()]


def _check_payload(spec: MessageSpec, data: bytes) -> None:
    assert spec.codec is not None
    ref = _reference_decode(spec, data)
    got = spec.codec.decode(data)
    assert _typed(got) == _typed(ref), spec.codec.source
    assert spec.codec.encode(ref) == _reference_encode(spec, ref), spec.codec.source


def test_every_message_of_our_dbc_has_a_generated_codec() -> None:
    assert [s.name for s in OUR.messages if s.codec is None] == []


def test_what_the_generated_codecs_leave_to_cantools(synthetic: Matrix) -> None:
    # IEEE floats and signals that exist under one multiplexor value only.
    left = {s.name for s in synthetic.messages if s.codec is None}
    assert left == {"Floats", "Doubles", "Muxed", "Nested"}
    assert compile_codec(synthetic.get("Moto").message) is not None


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_our_dbc_decodes_and_encodes_like_cantools(data: st.DataObject) -> None:
    spec = data.draw(st.sampled_from(OUR.messages))
    _check_payload(spec, data.draw(st.binary(min_size=spec.length, max_size=spec.length)))


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_motorola_signed_wide_and_fd_signals_like_cantools(
    synthetic: Matrix, data: st.DataObject
) -> None:
    spec = data.draw(st.sampled_from([s for s in synthetic.messages if s.codec is not None]))
    _check_payload(spec, data.draw(st.binary(min_size=spec.length, max_size=spec.length)))


@pytest.mark.parametrize("fill", [0x00, 0xFF, 0x55, 0xAA, 0x80])
def test_edge_payloads(synthetic: Matrix, fill: int) -> None:
    for spec in [*OUR.messages, *synthetic.messages]:
        if spec.codec is not None:
            _check_payload(spec, bytes([fill]) * spec.length)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_physical_values_inside_the_dbc_range_encode_like_cantools(data: st.DataObject) -> None:
    spec = data.draw(st.sampled_from(OUR.messages))
    values = {name: data.draw(st.floats(lo, hi)) for name, (lo, hi) in spec.ranges.items()}
    assert spec.codec is not None
    try:
        expected: bytes | type[BaseException] = _reference_encode(spec, values)
    except Exception as exc:
        expected = type(exc)
    if isinstance(expected, bytes):
        assert spec.codec.encode(values) == expected
    else:
        with pytest.raises(expected):
            spec.codec.encode(values)


def test_values_cantools_refuses_are_refused_the_same_way() -> None:
    spec = OUR.get("PLANT_VehicleState")
    assert spec.codec is not None
    good = _reference_decode(spec, bytes(spec.length))
    name = next(iter(good))
    for bad in (1e12, -1e12, math.nan, math.inf, "fast"):
        values = dict(good, **{name: bad})
        with pytest.raises(Exception) as ours:
            spec.codec.encode(values)  # type: ignore[arg-type]
        with pytest.raises(Exception) as theirs:
            _reference_encode(spec, values)  # type: ignore[arg-type]
        assert type(ours.value) is type(theirs.value)
    missing = dict(good)
    del missing[name]
    with pytest.raises(Exception) as ours:
        spec.codec.encode(missing)
    with pytest.raises(Exception) as theirs:
        _reference_encode(spec, missing)
    assert type(ours.value) is type(theirs.value)


def test_payloads_of_another_length_behave_as_in_cantools() -> None:
    spec = OUR.get("EPC_Lead")
    assert spec.codec is not None
    longer = bytes(range(spec.length + 3))
    assert _typed(spec.codec.decode(longer)) == _typed(_reference_decode(spec, longer))
    with pytest.raises(cantools.database.DecodeError):
        spec.codec.decode(bytes(spec.length - 1))


def test_range_check_matches_the_ranges_with_slack() -> None:
    ranges = {"A": (0.0, 10.0), "B": (-5.0, 5.0)}
    for every in (True, False):
        check = compile_range_check(ranges, every_signal=every)
        assert check({"A": 10.0 + 1e-10, "B": -5.0})
        assert not check({"A": 10.01, "B": 0.0})
        assert not check({"A": 1.0, "B": math.nan})
    assert compile_range_check(ranges, every_signal=False)({"A": 3.0})  # B multiplexed out


def test_the_codec_benchmark_runs_and_checks_what_it_times() -> None:
    """``make bench``'s com suite (not a timed test: it only has to run and compare)."""
    rows, details = com_suite.run(quick=True)
    assert [r.metric for r in rows] == [
        "decode, median per frame",
        "decode, p99 per frame",
        "encode, median per frame",
        "encode, p99 per frame",
    ]
    assert all(r.value > 0 and r.baseline for r in rows)
    assert details["messages"] == len(OUR.messages)
