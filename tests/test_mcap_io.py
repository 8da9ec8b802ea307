"""MCAP traces: lossless raw frames, DBC-decoded channels, crash recovery, corrupt files."""

from __future__ import annotations

import bisect
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from bench.trace.decode import TracePlan
from bench.trace.mcap_encode import DecodedEncoder, raw_json
from bench.trace.mcap_io import (
    DECODED_PREFIX,
    RAW_TOPIC,
    McapReader,
    McapTraceError,
    McapWriter,
    add_json_channel,
    frame_to_json,
    read_counts,
    timestamp_ns,
)
from canloop.com.matrix import Matrix

REPO = Path(__file__).resolve().parent.parent
FD_LENGTHS = tuple(can.util.CAN_FD_DLC)
FIELDS = (
    "arbitration_id",
    "is_extended_id",
    "is_fd",
    "is_remote_frame",
    "is_error_frame",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
    "dlc",
    "data",
    "channel",
)


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    kind = draw(st.sampled_from(["classic", "fd", "remote", "error"]))
    extended = draw(st.booleans())
    common: dict[str, Any] = {
        "timestamp": draw(st.floats(min_value=0, max_value=4e9, allow_nan=False)),
        "arbitration_id": draw(st.integers(0, 0x1FFF_FFFF if extended else 0x7FF)),
        "is_extended_id": extended,
        "is_rx": draw(st.booleans()),
        "channel": draw(st.sampled_from([None, "vcan0", "can1", 0, 3])),
    }
    if kind == "fd":
        length = draw(st.sampled_from(FD_LENGTHS))
        return can.Message(
            **common,
            is_fd=True,
            bitrate_switch=draw(st.booleans()),
            error_state_indicator=draw(st.booleans()),
            data=draw(st.binary(min_size=length, max_size=length)),
        )
    if kind == "remote":
        return can.Message(**common, is_remote_frame=True, dlc=draw(st.integers(0, 8)))
    data = draw(st.binary(max_size=8))
    return can.Message(**common, is_error_frame=kind == "error", data=data)


def write(path: Path, messages: list[can.Message], **kwargs: Any) -> McapWriter:
    writer = McapWriter(path, **kwargs)
    for msg in messages:
        writer.on_message_received(msg)
    writer.stop()
    return writer


def assert_same_frames(got: list[can.Message], want: list[can.Message]) -> None:
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        for name in FIELDS:
            assert getattr(g, name) == getattr(w, name), f"frame {i}: {name}"
        assert abs(g.timestamp - w.timestamp) <= 1e-6, f"frame {i}: timestamp"


def in_log_time_order(messages: list[can.Message]) -> list[can.Message]:
    return sorted(messages, key=lambda m: timestamp_ns(m.timestamp))  # stable: ties keep order


def mcap_entry_point(group: str) -> bool:
    return any(ep.name == ".mcap" for ep in entry_points(group=group))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages=st.lists(frames(), max_size=40), chunk_size=st.sampled_from([64, 128 * 1024]))
def test_round_trip_is_lossless_and_in_log_time_order(
    messages: list[can.Message], chunk_size: int
) -> None:
    # chunk_size 64 puts every frame in its own chunk, so unordered timestamps take the
    # reader's "chunks overlap" path and ordered ones its streaming path.
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.mcap"
        write(path, messages, decode=False, chunk_size=chunk_size)
        with McapReader(path) as reader:
            got = list(reader)
            assert reader.finished
    assert_same_frames(got, in_log_time_order(messages))


def test_sorted_multi_chunk_trace_streams_in_order(tmp_path: Path) -> None:
    messages = [
        can.Message(timestamp=1_700_000_000 + i * 1e-4, arbitration_id=i % 0x800, data=b"\x01")
        for i in range(3000)
    ]
    path = tmp_path / "sorted.mcap"
    write(path, messages, decode=False, chunk_size=4096)
    summary = make_reader(path.open("rb")).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 10
    assert_same_frames(list(McapReader(path)), messages)


def expected_values(spec_values: dict[str, float]) -> dict[str, float | None]:
    return {k: (v if math.isfinite(v) else None) for k, v in spec_values.items()}


@settings(max_examples=15, deadline=None)
@given(data=st.data())
def test_decoded_channels_match_messagespec_decode(matrix: Matrix, data: st.DataObject) -> None:
    messages: list[can.Message] = []
    for i, spec in enumerate(matrix.messages):
        payload = data.draw(st.binary(min_size=spec.length, max_size=spec.length))
        messages.append(
            can.Message(
                timestamp=100.0 + i * 0.001,
                arbitration_id=spec.frame_id,
                is_extended_id=spec.is_extended_id,
                data=payload,
            )
        )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "decoded.mcap"
        writer = write(path, messages, matrix=matrix)
        decoded: dict[str, list[dict[str, object]]] = {}
        schemas: dict[str, dict[str, object]] = {}
        with path.open("rb") as f:  # mcap's own reader: what Foxglove-like tools see
            for schema, channel, record in make_reader(f).iter_messages():
                if channel.topic.startswith(DECODED_PREFIX):
                    name = channel.topic.removeprefix(DECODED_PREFIX)
                    decoded.setdefault(name, []).append(json.loads(record.data))
                    assert schema is not None and schema.encoding == "jsonschema"
                    assert channel.message_encoding == "json"
                    schemas[name] = json.loads(schema.data)
    undecodable = 0
    for msg, spec in zip(messages, matrix.messages, strict=True):
        try:
            want: dict[str, object] = dict(expected_values(spec.decode(msg.data)))
        except Exception:  # e.g. a multiplexor value the DBC does not define
            undecodable += 1
            assert spec.name not in decoded
            continue
        if spec.mux_signal:
            want["mux"] = want[spec.mux_signal]
        assert decoded[spec.name] == [want]
        properties = schemas[spec.name]["properties"]
        assert isinstance(properties, dict)
        for sig in spec.message.signals:
            assert sig.name in properties
            if sig.unit:
                assert properties[sig.name]["unit"] == sig.unit
    assert writer.counts.frames == len(messages)
    assert writer.counts.raw_only == undecodable


def test_unknown_ids_and_wrong_lengths_go_to_raw_only(matrix: Matrix, tmp_path: Path) -> None:
    spec = matrix.messages[0]
    known = {(s.frame_id, s.is_extended_id) for s in matrix.messages}
    unknown_id = next(i for i in range(0x7FF, 0, -1) if (i, False) not in known)
    base: dict[str, Any] = {"arbitration_id": spec.frame_id, "is_extended_id": spec.is_extended_id}
    messages = [
        can.Message(timestamp=1.0, arbitration_id=unknown_id, data=bytes(8)),
        can.Message(timestamp=2.0, **base, data=bytes(spec.length + 1)),
        can.Message(timestamp=3.0, **base, data=bytes(max(spec.length - 1, 0))),
        can.Message(timestamp=4.0, **base, is_remote_frame=True, dlc=spec.length),
        can.Message(
            timestamp=5.0,
            arbitration_id=spec.frame_id,
            is_extended_id=not spec.is_extended_id,
            data=bytes(spec.length),
        ),
        can.Message(timestamp=6.0, **base, data=bytes(spec.length)),  # the one decodable frame
    ]
    path = tmp_path / "unknown.mcap"
    writer = write(path, messages, matrix=matrix)
    assert (writer.counts.frames, writer.counts.decoded, writer.counts.raw_only) == (6, 1, 5)
    with path.open("rb") as f:
        topics = [channel.topic for _, channel, _ in make_reader(f).iter_messages()]
    assert topics.count(RAW_TOPIC) == 6
    assert topics.count(DECODED_PREFIX + spec.name) == 1
    assert len(topics) == 7
    assert_same_frames(list(McapReader(path)), messages)


def test_truncated_file_yields_a_prefix_and_never_raises(tmp_path: Path) -> None:
    """Cut anywhere: exactly the frames of the chunks that are complete, by the full file's
    chunk index (chunks hold consecutive frames, so those are the frames up to the last
    complete chunk's end time), and ``lost_bytes`` is the torn record's part of the file."""
    messages = [
        can.Message(timestamp=10 + i * 1e-3, arbitration_id=0x100, data=i.to_bytes(4, "little"))
        for i in range(2000)
    ]
    full = tmp_path / "full.mcap"
    write(full, messages, decode=False, chunk_size=2048)
    blob = full.read_bytes()
    with full.open("rb") as file:
        summary = make_reader(file).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda index: index.chunk_start_offset)
    assert len(chunks) > 100  # small chunks: most cuts fall after some complete ones
    log_times = [timestamp_ns(m.timestamp) for m in messages]
    record_ends = []  # top-level records: opcode u8, length u64, body
    end = 8  # after the magic
    while end < len(blob) - 8:
        end += 9 + int.from_bytes(blob[end + 1 : end + 9], "little")
        record_ends.append(end)
    assert end == len(blob) - 8  # the closing magic
    cut = tmp_path / "cut.mcap"
    recovered = set()
    for size in range(64, len(blob), max(len(blob) // 150, 1)):
        complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= size]
        expected = bisect.bisect_right(log_times, complete[-1].message_end_time) if complete else 0
        cut.write_bytes(blob[:size])
        reader = McapReader(cut)
        got = list(reader)
        reader.stop()
        assert not reader.finished
        assert len(got) == expected, size
        assert_same_frames(got, messages[:expected])
        torn_at = max((e for e in record_ends if e <= size), default=8)
        assert reader.lost_bytes == size - torn_at, size
        recovered.add(len(got))
    assert len(recovered) > 100 and max(recovered) > 0.95 * len(messages)
    cut.write_bytes(blob[:-1])  # only the footer is damaged: every chunk is complete
    assert_same_frames(list(McapReader(cut)), messages)


CHILD = """
import sys, time
import can
from bench.trace.mcap_io import McapWriter

rate = float(sys.argv[2])
writer = McapWriter(sys.argv[1])
start = time.monotonic()
i = 0
while True:
    writer.on_message_received(
        can.Message(timestamp=time.time(), arbitration_id=0x123, data=i.to_bytes(8, "little"))
    )
    if i == 0:
        print("writing", flush=True)
    i += 1
    pause = start + i / rate - time.monotonic()
    if pause > 0:
        time.sleep(pause)
"""


def test_sigkilled_writer_leaves_a_readable_trace(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), "2000"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "writing"
        time.sleep(2.5)  # the recording length under test, not a wait for a condition
        killed_at = time.time()
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait(timeout=10)
    reader = McapReader(path)
    got = list(reader)
    reader.stop()
    assert not reader.finished
    assert got, "nothing recovered"
    counters = [int.from_bytes(m.data, "little") for m in got]
    assert counters == list(range(len(got))), "recovered frames are not a gap-free prefix"
    lag = killed_at - got[-1].timestamp
    print(f"recovered {len(got)} frames; last one {lag:.3f} s before the kill")
    assert lag <= 1.5


def test_random_bytes_raise_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "noise.mcap"
    path.write_bytes(os.urandom(4096))
    with pytest.raises(McapTraceError, match=re.escape(str(path))):
        list(McapReader(path))


@pytest.mark.parametrize("size", [0, 5, 8, 12])
def test_truncated_header_raises_naming_the_file(tmp_path: Path, size: int) -> None:
    full = tmp_path / "full.mcap"
    write(full, [can.Message(timestamp=1.0)], decode=False)
    path = tmp_path / "stub.mcap"
    path.write_bytes(full.read_bytes()[:size])
    with pytest.raises(McapTraceError, match=re.escape(str(path))):
        list(McapReader(path))


def test_corrupt_chunk_raises_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "flipped.mcap"
    write(path, [can.Message(timestamp=i, data=b"abc") for i in range(100)], decode=False)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[0]
    blob = bytearray(path.read_bytes())
    blob[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0xFF  # inside the payload
    path.write_bytes(bytes(blob))
    with pytest.raises(McapTraceError, match=re.escape(str(path))):
        list(McapReader(path))


@pytest.mark.skipif(
    not (mcap_entry_point("can.io.message_writer") and mcap_entry_point("can.io.message_reader")),
    reason="the .mcap entry points are not in the installed metadata yet (pip install -e .)",
)
def test_python_can_registries_resolve_mcap(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    messages = [can.Message(timestamp=1.5, arbitration_id=0x1ABCDEF, is_extended_id=True)]
    with can.Logger(path, decode=False) as logger:
        assert isinstance(logger, McapWriter)
        for msg in messages:
            logger.on_message_received(msg)
    with can.LogReader(path) as reader:
        assert isinstance(reader, McapReader)
        assert_same_frames(list(reader), messages)


@settings(max_examples=200, deadline=None)
@given(msg=frames())
def test_raw_json_is_frame_to_json(msg: can.Message) -> None:
    """The writer's fast raw encoder says exactly what the documented dict says."""
    stamp = timestamp_ns(msg.timestamp)
    assert json.loads(raw_json(msg, stamp)) == frame_to_json(msg)


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_batch_encoded_decoded_channel_equals_per_frame_encoding(
    matrix: Matrix, data: st.DataObject
) -> None:
    """Column-wise decode + template gives the per-frame cantools JSON, frame by frame."""
    plans = TracePlan.from_matrix(matrix).messages
    for spec, plan in zip(matrix.messages, plans, strict=True):
        encoder = DecodedEncoder(spec, plan)
        payloads = data.draw(
            st.lists(st.binary(min_size=spec.length, max_size=spec.length), max_size=20)
        )
        batch = encoder.encode(payloads)
        one_by_one = [encoder._one(p) for p in payloads]
        assert [None if b is None else json.loads(b) for b in batch] == [
            None if b is None else json.loads(b) for b in one_by_one
        ], spec.name


def test_multiplexed_signals_keep_the_per_frame_path() -> None:
    """Signals present only for some multiplexor values (an external DBC) are not batched."""
    abs_dbc = Matrix.load(REPO / "tests" / "files" / "abs_bosch_motorsport.dbc")
    plans = {p.name: p for p in TracePlan.from_matrix(abs_dbc).messages}
    encoder = DecodedEncoder(abs_dbc.get("BREMSE_52"), plans["BREMSE_52"])
    assert not encoder.vectorised
    version = bytes([1, 2, 3, 4, 5, 6, 7, 0])  # Mplx_SW_Info 1: software version
    (out,) = encoder.encode([version])
    assert out is not None
    assert json.loads(out) == {**abs_dbc.get("BREMSE_52").decode(version), "mux": 1}
    assert DecodedEncoder(abs_dbc.get("BREMSE_33"), plans["BREMSE_33"]).vectorised


def test_a_channel_recorded_beside_the_bus_joins_the_trace_in_time_order(tmp_path: Path) -> None:
    """bench.trace.mcap_io.add_json_channel: the cloud link's exchanges go into an MCAP
    trace after the run, every frame, channel and the writer's counts kept."""
    path = tmp_path / "run.mcap"
    sent = [
        can.Message(timestamp=10.0 + 0.01 * k, arbitration_id=0x110, data=bytes(8))
        for k in range(500)
    ]
    writer = McapWriter(path)
    for frame in sent:
        writer.on_message_received(frame)
    writer.stop()
    before = read_counts(path)
    added = add_json_channel(
        path, "/cloud/exchanges", {"type": "object"}, [(12.5, {"n": 2}), (10.25, {"n": 1})]
    )
    assert added == 2
    back = list(McapReader(path))
    assert [m.timestamp for m in back] == pytest.approx([f.timestamp for f in sent])
    assert read_counts(path) == before
    with path.open("rb") as file:
        reader = make_reader(file)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        assert {RAW_TOPIC, "/cloud/exchanges", DECODED_PREFIX + "PLANT_VehicleState"} <= topics
        cloud = [
            (m.log_time, json.loads(m.data))
            for _s, _c, m in reader.iter_messages(topics=["/cloud/exchanges"])
        ]
        times = [m.log_time for _s, _c, m in reader.iter_messages(log_time_order=False)]
    assert cloud == [(timestamp_ns(10.25), {"n": 1}), (timestamp_ns(12.5), {"n": 2})]
    assert times == sorted(times)  # merged in log-time order: chunks still follow each other
