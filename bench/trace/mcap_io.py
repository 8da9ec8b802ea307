"""MCAP traces for python-can: raw frames losslessly plus DBC-decoded signals for Foxglove.

``can.Logger("run.mcap")`` and ``can.LogReader("run.mcap")`` reach these classes through the
``can.io.message_writer`` / ``can.io.message_reader`` entry points (DESIGN.md §5), so the bench
records and analyses MCAP exactly like ``.log`` or ``.blf``.

Layout of a file:

- ``/can/raw``: every frame as JSON (integer-nanosecond timestamp, id, every flag, DLC,
  payload bytes, channel). It is the source of truth :class:`McapReader` reads back.
- ``/can/decoded/<Message>``: the physical values of the frames the DBC describes, one channel
  per DBC message with a JSON schema built from the DBC (unit and description per signal), so
  Foxglove can plot every signal without knowing the DBC.

Crash safety: frames are grouped in small MCAP chunks and a background thread encodes the
frames waiting for their batch, closes the open chunk and flushes the file every
``flush_interval`` seconds. A run killed with SIGKILL therefore loses at most the last
interval; :class:`McapReader` reads such an unfinished file record by record, yields every
complete chunk and stops at the torn tail with a warning.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, BinaryIO, Final, cast

import can
from can.io.generic import BinaryIOMessageReader, BinaryIOMessageWriter
from cantools.database.can import Signal
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as _McapFileWriter

from bench.trace.decode import TracePlan
from bench.trace.mcap_encode import DecodedEncoder, raw_json
from canloop.com.matrix import Matrix, MessageSpec

log = logging.getLogger(__name__)

RAW_TOPIC: Final = "/can/raw"
DECODED_PREFIX: Final = "/can/decoded/"
RAW_SCHEMA_NAME: Final = "canloop.RawCanFrame"
PROFILE: Final = "canloop-can"
# Small chunks bound what a crash can lose between two timed flushes; 128 KiB still
# compresses well (a few hundred frames per chunk).
DEFAULT_CHUNK_SIZE: Final = 128 * 1024
DEFAULT_FLUSH_INTERVAL: Final = 0.5  # seconds; the brief asks for at least once a second
# Frames encoded together; the flush timer also encodes whatever is waiting, so this bounds
# memory and batch latency on a busy bus, never what a crash loses.
DEFAULT_BATCH_FRAMES: Final = 2048
NS_PER_S: Final = 1_000_000_000

RAW_FRAME_SCHEMA: Final[dict[str, Any]] = {
    "title": RAW_SCHEMA_NAME,
    "description": "One CAN / CAN FD frame exactly as python-can saw it.",
    "type": "object",
    "properties": {
        "timestamp_ns": {"type": "integer", "description": "python-can timestamp, ns"},
        "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFF_FFFF},
        "is_extended_id": {"type": "boolean", "description": "29-bit identifier"},
        "is_fd": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "is_rx": {"type": "boolean", "description": "received (true) or sent (false)"},
        "bitrate_switch": {"type": "boolean", "description": "CAN FD BRS"},
        "error_state_indicator": {"type": "boolean", "description": "CAN FD ESI"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "bytes"},
        "data": {
            "type": "array",
            "items": {"type": "integer", "minimum": 0, "maximum": 255},
            "maxItems": 64,
            "description": "payload bytes (a list so Foxglove can plot data[i])",
        },
        "channel": {"type": ["string", "integer", "null"]},
    },
    "required": [
        "timestamp_ns",
        "arbitration_id",
        "is_extended_id",
        "is_fd",
        "is_remote_frame",
        "is_error_frame",
        "bitrate_switch",
        "error_state_indicator",
        "dlc",
        "data",
    ],
}


class McapTraceError(ValueError):
    """The file is not a readable canloop MCAP trace; the message names the file."""


class _TornTailError(Exception):
    """A read came back short: the writer died in the middle of this record."""


class _StrictFile:
    """A file view whose short reads raise, because mcap only notices reads of zero bytes.

    Without this a torn chunk is parsed from whatever bytes are left and fails later as a
    confusing decompression or CRC error instead of a clean end of the trace.
    """

    def __init__(self, file: IO[bytes]) -> None:
        self._file = file
        self.offset = 0

    def read(self, size: int = -1) -> bytes:
        data = self._file.read(size)
        if 0 <= size != len(data):
            self.offset += len(data)
            raise _TornTailError
        self.offset += len(data)
        return data


def timestamp_ns(timestamp: float) -> int:
    """python-can's float seconds as the integer nanoseconds MCAP stores."""
    return round(timestamp * NS_PER_S)


def frame_to_json(msg: can.Message) -> dict[str, Any]:
    """Every field of a frame, so that :func:`frame_from_json` rebuilds an equal one."""
    return {
        "timestamp_ns": timestamp_ns(msg.timestamp),
        "arbitration_id": msg.arbitration_id,
        "is_extended_id": msg.is_extended_id,
        "is_fd": msg.is_fd,
        "is_remote_frame": msg.is_remote_frame,
        "is_error_frame": msg.is_error_frame,
        "is_rx": msg.is_rx,
        "bitrate_switch": msg.bitrate_switch,
        "error_state_indicator": msg.error_state_indicator,
        "dlc": msg.dlc,
        "data": list(msg.data),
        "channel": msg.channel,
    }


def frame_from_json(frame: dict[str, Any]) -> can.Message:
    return can.Message(
        timestamp=frame["timestamp_ns"] / NS_PER_S,
        arbitration_id=frame["arbitration_id"],
        is_extended_id=frame["is_extended_id"],
        is_fd=frame["is_fd"],
        is_remote_frame=frame["is_remote_frame"],
        is_error_frame=frame["is_error_frame"],
        is_rx=frame.get("is_rx", True),
        bitrate_switch=frame["bitrate_switch"],
        error_state_indicator=frame["error_state_indicator"],
        dlc=frame["dlc"],
        data=bytes(frame["data"]),
        channel=frame.get("channel"),
        check=False,  # reproduce what was recorded, even frames python-can would reject
    )


def _signal_schema(signal: Signal, mux_signal: str | None) -> dict[str, Any]:
    parts = [signal.comment or signal.name]
    if signal.multiplexer_ids and mux_signal:
        ids = ", ".join(str(i) for i in signal.multiplexer_ids)
        parts.append(f"present when {mux_signal} in [{ids}]")
    prop: dict[str, Any] = {
        "type": ["number", "null"],  # null stands for a NaN/inf float signal (JSON has none)
        "description": "; ".join(parts),
    }
    if signal.unit:
        prop["unit"] = signal.unit
    if signal.minimum is not None:
        prop["x-dbc-minimum"] = signal.minimum
    if signal.maximum is not None:
        prop["x-dbc-maximum"] = signal.maximum
    return prop


def decoded_schema(spec: MessageSpec) -> dict[str, Any]:
    """JSON schema of one DBC message's decoded values: one number per signal.

    Multiplexed signals are optional (only the instance in the frame is present) and the
    multiplexor value is repeated as ``mux`` so a plot can be filtered by instance.
    """
    message = spec.message
    properties = {s.name: _signal_schema(s, spec.mux_signal) for s in message.signals}
    required = [s.name for s in message.signals if not s.multiplexer_ids]
    if spec.mux_signal:
        properties["mux"] = {
            "type": "integer",
            "description": f"value of the multiplexor {spec.mux_signal}",
        }
        required.append("mux")
    return {
        "title": f"canloop.decoded.{spec.name}",
        "description": (
            f"{spec.name} (id 0x{spec.frame_id:X}, {spec.length} bytes): "
            f"{message.comment or 'physical signal values decoded with the DBC'}"
        ),
        "type": "object",
        "properties": properties,
        "required": required,
    }


def _json_bytes(value: dict[str, Any]) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


@dataclass
class WriteCounts:
    """What a writer did, for the recorder's summary and for tests."""

    frames: int = 0
    decoded: int = 0
    raw_only: int = 0  # frames the DBC does not describe, or of the wrong length / kind


class McapWriter(BinaryIOMessageWriter):
    """A python-can writer (``can.Logger("x.mcap")``) producing an MCAP trace.

    :param file: path or binary file, as python-can's ``Logger`` passes it.
    :param matrix: DBC to decode with; else ``dbc``; else canloop's own DBC.
    :param dbc: path of a DBC file to decode with.
    :param decode: ``False`` writes only ``/can/raw`` (no DBC needed).
    :param chunk_size: bytes of an MCAP chunk before it is closed.
    :param flush_interval: seconds between timed flushes; bounds what a crash loses.
    :param compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
    :param batch_frames: frames encoded together (a flush also encodes what is waiting).
    """

    def __init__(
        self,
        file: str | os.PathLike[str] | BinaryIO,
        *,
        matrix: Matrix | None = None,
        dbc: str | os.PathLike[str] | None = None,
        decode: bool = True,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval: float = DEFAULT_FLUSH_INTERVAL,
        compression: str = "zstd",
        batch_frames: int = DEFAULT_BATCH_FRAMES,
        **kwargs: Any,
    ) -> None:
        if kwargs.pop("append", False):  # python-can passes it through; MCAP has no append
            raise ValueError(f"{file}: MCAP traces cannot be appended to")
        super().__init__(file, mode="wb")
        self.path = str(file) if isinstance(file, str | os.PathLike) else None
        if decode and matrix is None:
            matrix = Matrix.load(Path(dbc)) if dbc is not None else Matrix.load()
        self.matrix = matrix if decode else None
        self.counts = WriteCounts()
        self._lock = threading.Lock()
        self._dirty = False
        self._stopped = False
        self._mcap = _McapFileWriter(
            cast("IO[Any]", self.file),
            chunk_size=chunk_size,
            compression=CompressionType[compression.upper()],
        )
        self._mcap.start(profile=PROFILE, library="canloop")
        raw_schema = self._mcap.register_schema(
            RAW_SCHEMA_NAME, "jsonschema", _json_bytes(RAW_FRAME_SCHEMA)
        )
        self._raw_channel = self._mcap.register_channel(RAW_TOPIC, "json", raw_schema)
        self._pending: list[can.Message] = []
        self._batch_frames = batch_frames
        self._decoded_channels: dict[tuple[int, bool], tuple[int, DecodedEncoder]] = {}
        plans = TracePlan.from_matrix(self.matrix).messages if self.matrix else ()
        for spec, plan in zip(self.matrix.messages if self.matrix else (), plans, strict=True):
            schema_id = self._mcap.register_schema(
                f"canloop.decoded.{spec.name}", "jsonschema", _json_bytes(decoded_schema(spec))
            )
            channel_id = self._mcap.register_channel(DECODED_PREFIX + spec.name, "json", schema_id)
            encoder = DecodedEncoder(spec, plan)
            self._decoded_channels[spec.frame_id, spec.is_extended_id] = (channel_id, encoder)
        self.file.flush()  # the header is on disk even if no frame ever arrives
        self._flush_wakeup = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_periodically,
            args=(flush_interval,),
            name="mcap-flush",
            daemon=True,
        )
        self._flusher.start()

    def on_message_received(self, msg: can.Message) -> None:
        """Queue ``msg`` for its batch (kept by reference until then: do not reuse it)."""
        with self._lock:
            if self._stopped:
                raise RuntimeError(f"{self.path or 'MCAP writer'}: write after stop()")
            self._pending.append(msg)
            if len(self._pending) >= self._batch_frames:
                self._write_pending()

    def _write_pending(self) -> None:
        """Encode and add the frames received since the last call (the lock is held).

        Frames wait in a list until a batch is full or the flush timer fires, so that the
        decoded channels are encoded a message at a time (:mod:`.mcap_encode`); raw and
        decoded messages still go out frame by frame, in arrival order.
        """
        batch, self._pending = self._pending, []
        if not batch:
            return
        decoded = self._encode_decoded(batch)
        add = self._mcap.add_message
        counts = self.counts
        for msg, entry in zip(batch, decoded, strict=True):
            log_time = timestamp_ns(msg.timestamp)
            mcap_time = max(log_time, 0)  # MCAP times are unsigned; the JSON keeps the sign
            sequence = counts.frames & 0xFFFF_FFFF
            data = raw_json(msg, log_time)
            add(
                self._raw_channel,
                log_time=mcap_time,
                data=data,
                publish_time=mcap_time,
                sequence=sequence,
            )
            counts.frames += 1
            if entry is None:
                counts.raw_only += 1
            else:
                add(
                    entry[0],
                    log_time=mcap_time,
                    data=entry[1],
                    publish_time=mcap_time,
                    sequence=sequence,
                )
                counts.decoded += 1
        self._dirty = True

    def _encode_decoded(self, batch: list[can.Message]) -> list[tuple[int, bytes] | None]:
        """(channel, JSON) per frame the DBC describes; None sends a frame to raw only."""
        out: list[tuple[int, bytes] | None] = [None] * len(batch)
        if not self._decoded_channels:
            return out
        groups: dict[tuple[int, bool], list[int]] = {}
        for i, msg in enumerate(batch):
            if not (msg.is_error_frame or msg.is_remote_frame):
                groups.setdefault((msg.arbitration_id, msg.is_extended_id), []).append(i)
        for key, candidates in groups.items():
            entry = self._decoded_channels.get(key)
            if entry is None:
                continue
            channel_id, encoder = entry
            length = encoder.spec.length
            rows = [i for i in candidates if len(batch[i].data) == length]
            payloads = [bytes(batch[i].data) for i in rows]
            for i, data in zip(rows, encoder.encode(payloads), strict=True):
                if data is not None:
                    out[i] = (channel_id, data)
        return out

    def _flush_periodically(self, interval: float) -> None:
        """Close the open chunk and flush on a clock, not per frame: a quiet bus still gets
        its last frames onto disk, and a busy one is not slowed by a flush per frame."""
        while not self._flush_wakeup.wait(interval):
            with self._lock:
                if self._stopped:
                    return
                self._write_pending()
                if self._dirty:
                    self._mcap.flush()  # type: ignore[no-untyped-call]
                    self._dirty = False

    def stop(self) -> None:
        """Write the summary and footer and close the file; calling it twice is harmless."""
        with self._lock:
            if self._stopped:
                return
            self._write_pending()
            self._stopped = True
            self._flush_wakeup.set()
            counts = self.counts
            self._mcap.add_metadata(
                "canloop.counts",
                {
                    "frames": str(counts.frames),
                    "decoded": str(counts.decoded),
                    "raw_only": str(counts.raw_only),
                },
            )
            self._mcap.finish()  # type: ignore[no-untyped-call]
            super().stop()
        self._flusher.join()
        if counts.raw_only:
            log.info(
                "%s: %d of %d frames were not decoded (not in the DBC or wrong length)",
                self.path,
                counts.raw_only,
                counts.frames,
            )

    def file_size(self) -> int:
        with self._lock:
            return super().file_size()


class McapReader(BinaryIOMessageReader):
    """A python-can reader (``can.LogReader("x.mcap")``) yielding the ``/can/raw`` frames.

    Frames come in log-time order (ties in recording order). A file without a footer (a
    killed recorder) yields every frame of its complete chunks and logs what was cut off;
    anything that is not an MCAP trace raises :class:`McapTraceError` naming the file.

    :param file: path or seekable binary file.
    """

    def __init__(self, file: str | os.PathLike[str] | BinaryIO, **kwargs: Any) -> None:
        super().__init__(file, mode="rb")
        self.name = str(file) if isinstance(file, str | os.PathLike) else repr(file)
        self._start = self.file.tell()
        #: set after iteration: bytes of a torn tail not read (0 for a finished file)
        self.lost_bytes = 0
        self.finished = False

    def __iter__(self) -> Iterator[can.Message]:
        ordered = self._chunks_in_order()
        if ordered:  # the usual case: stream, holding only one chunk in memory
            for group in self._groups():
                group.sort(key=lambda entry: (entry[0], entry[1]))
                for _, _, frame in group:
                    yield frame_from_json(frame)
            return
        everything = [entry for group in self._groups() for entry in group]
        everything.sort(key=lambda entry: (entry[0], entry[1]))
        for _, _, frame in everything:
            yield frame_from_json(frame)

    def _records(self, *, report: bool = True) -> Iterator[Any]:
        """Top-level records (chunks not opened) from the start; stops at a torn tail."""
        self.file.seek(self._start)
        strict = _StrictFile(cast("IO[bytes]", self.file))
        reader = StreamReader(cast("IO[bytes]", strict), emit_chunks=True, validate_crcs=True)
        records = reader.records
        good_offset = 0
        seen_header = False
        while True:
            try:
                record = next(records)
            except StopIteration:
                self.finished = True
                return
            except _TornTailError:
                if not seen_header:
                    raise McapTraceError(f"{self.name}: truncated before the MCAP header") from None
                self.lost_bytes = strict.offset - good_offset + self._remaining()
                if report:
                    log.warning(
                        "%s: no footer (recording was cut off); %d trailing bytes of an "
                        "incomplete record ignored",
                        self.name,
                        self.lost_bytes,
                    )
                return
            except McapError as exc:
                raise McapTraceError(f"{self.name}: not a valid MCAP file: {exc}") from exc
            except (ValueError, KeyError, UnicodeDecodeError) as exc:  # malformed fields
                raise McapTraceError(f"{self.name}: corrupt MCAP record: {exc}") from exc
            if not seen_header and not isinstance(record, Header):
                raise McapTraceError(f"{self.name}: no MCAP header at the start")
            seen_header = True
            good_offset = strict.offset
            yield record
            if isinstance(record, Footer):
                self.finished = True

    def _remaining(self) -> int:
        here = self.file.tell()
        end = self.file.seek(0, os.SEEK_END)
        self.file.seek(here)
        return end - here

    def _chunks_in_order(self) -> bool:
        """Whether chunk time ranges follow each other, so sorting per chunk is enough."""
        latest = -1
        for record in self._records(report=False):
            if isinstance(record, Chunk):
                if record.message_start_time < latest:
                    return False
                latest = max(latest, record.message_end_time)
        return True

    def _groups(self) -> Iterator[list[tuple[int, int, dict[str, Any]]]]:
        """The raw frames of each chunk (or each loose message) as (log time, seq, JSON)."""
        raw_channels: set[int] = set()
        for record in self._records():
            inner = [record]
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # CRC mismatch or undecompressible: real corruption
                    raise McapTraceError(f"{self.name}: corrupt chunk: {exc}") from exc
            group: list[tuple[int, int, dict[str, Any]]] = []
            for item in inner:
                if isinstance(item, Channel) and item.topic == RAW_TOPIC:
                    if item.message_encoding != "json":
                        raise McapTraceError(
                            f"{self.name}: {RAW_TOPIC} has encoding {item.message_encoding!r}"
                        )
                    raw_channels.add(item.id)
                elif isinstance(item, Message) and item.channel_id in raw_channels:
                    try:
                        frame = json.loads(item.data)
                    except ValueError as exc:
                        raise McapTraceError(f"{self.name}: bad {RAW_TOPIC} frame: {exc}") from exc
                    group.append((item.log_time, item.sequence, frame))
            if group:
                yield group

    def stop(self) -> None:
        self.file.close()


def read_counts(path: str | Path) -> dict[str, int] | None:
    """The writer's counts from a finished file's metadata (None if it has none)."""
    with Path(path).open("rb") as file:
        strict = _StrictFile(file)
        try:
            for record in StreamReader(cast("IO[bytes]", strict), emit_chunks=True).records:
                if isinstance(record, Metadata) and record.name == "canloop.counts":
                    return {k: int(v) for k, v in record.metadata.items()}
        except (_TornTailError, McapError):
            return None
    return None


def add_json_channel(
    path: str | Path, topic: str, schema: dict[str, Any], messages: list[tuple[float, Any]]
) -> int:
    """Rewrite the finished MCAP trace ``path`` with one more JSON channel, ``topic``, whose
    ``messages`` are (bus time in s, JSON value): how records made beside the bus (the cloud
    link's exchanges) join the trace after the run. Every message of the file stays, merged in
    log-time order so that chunks still follow each other; schemas, channels and metadata are
    kept. Replaces the file only once the new one is complete. Returns the messages added."""
    import heapq  # noqa: PLC0415 (only this rewrite needs it)

    from mcap.reader import make_reader  # noqa: PLC0415

    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    with path.open("rb") as source, partial.open("wb") as target:
        reader = make_reader(source)
        header = reader.get_header()
        summary = reader.get_summary()
        writer = _McapFileWriter(target, chunk_size=DEFAULT_CHUNK_SIZE)
        writer.start(profile=header.profile, library=header.library)
        schemas = {
            sid: writer.register_schema(s.name, s.encoding, s.data)
            for sid, s in (summary.schemas.items() if summary else ())
        }
        channels = {
            cid: writer.register_channel(
                c.topic, c.message_encoding, schemas.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in (summary.channels.items() if summary else ())
        }
        extra = writer.register_channel(
            topic,
            "json",
            writer.register_schema(
                f"canloop{topic.replace('/', '.')}", "jsonschema", _json_bytes(schema)
            ),
        )
        ours = sorted((timestamp_ns(t), k, _json_bytes(v)) for k, (t, v) in enumerate(messages))
        theirs = ((m.log_time, -1, m) for _s, _c, m in reader.iter_messages(log_time_order=True))
        for log_time, key, item in heapq.merge(theirs, ours, key=lambda e: (e[0], e[1])):
            if isinstance(item, Message):
                writer.add_message(channels[item.channel_id], log_time, item.data,
                                   item.publish_time, item.sequence)  # fmt: skip
            else:
                writer.add_message(extra, log_time, cast("bytes", item), log_time, key)
        for metadata in reader.iter_metadata():
            writer.add_metadata(metadata.name, dict(metadata.metadata))
        writer.finish()  # type: ignore[no-untyped-call]
    partial.replace(path)
    return len(messages)
