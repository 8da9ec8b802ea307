"""Diagnostic figures from frames alone (a run's trace, or what a listening bus saw): UDS
response times, ISO-TP transfers, and DBC message periods with and without a tester.

Pure functions of python-can messages, so ``make bench`` (bench/perf/diag_suite.py) and the
tests share them. Frames are classic CAN, ISO-TP normal addressing (ISO 15765-2): the
first nibble of byte 0 is the frame type.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import can
import numpy as np

from bench.trace import decode, from_messages
from bench.trace.rates import timestamps_by_instance
from canloop.com.matrix import Matrix
from canloop.stats import median, percentile

SINGLE, FIRST, CONSECUTIVE, FLOW_CONTROL = 0, 1, 2, 3
FIRST_FRAME_DATA = 6  # a classic first frame: 2 PCI bytes (12-bit length), 6 data bytes
CONSECUTIVE_FRAME_DATA = 7


def frame_type(msg: can.Message) -> int | None:
    return msg.data[0] >> 4 if msg.data else None


def consecutive_frames_of(length: int) -> int:
    """Consecutive frames after the first frame for an ISO-TP message of ``length`` bytes
    (0 for a single frame)."""
    if length <= CONSECUTIVE_FRAME_DATA:
        return 0
    return math.ceil((length - FIRST_FRAME_DATA) / CONSECUTIVE_FRAME_DATA)


@dataclass(frozen=True)
class Exchange:
    """One request and its answer: from the request's last frame to the reply's first."""

    request_at: float  # s, bus time of the request's last frame
    reply_at: float  # s, bus time of the reply's first frame (single or first frame)
    sid: int  # the request's service ID

    @property
    def latency(self) -> float:
        return self.reply_at - self.request_at


def exchanges(frames: Iterable[can.Message], request_id: int, response_id: int) -> list[Exchange]:
    """Every answered request between a tester (``request_id``) and an ECU (``response_id``).

    A request's single or first frame opens it, its consecutive frames move its end; flow
    control frames (the tester's for a long reply, the ECU's for a long request) are the
    transport's, not an answer. The reply's first single or first frame closes it; what
    follows (the reply's consecutive frames, a final answer after 0x78) belongs to it."""
    out: list[Exchange] = []
    pending: tuple[float, int] | None = None
    for msg in frames:
        kind = frame_type(msg)
        if msg.arbitration_id == request_id:
            if kind == SINGLE and len(msg.data) > 1:
                pending = (msg.timestamp, msg.data[1])
            elif kind == FIRST and len(msg.data) > 2:
                pending = (msg.timestamp, msg.data[2])
            elif kind == CONSECUTIVE and pending is not None:
                pending = (msg.timestamp, pending[1])
        elif msg.arbitration_id == response_id and kind in (SINGLE, FIRST) and pending:
            out.append(Exchange(pending[0], msg.timestamp, pending[1]))
            pending = None
    return out


@dataclass(frozen=True)
class Transfer:
    """One complete multi-frame ISO-TP message on one CAN ID."""

    start: float  # s, its first frame
    end: float  # s, its last consecutive frame
    frames: int  # first frame + consecutive frames
    payload: tuple[bytes, ...]  # its data, frame by frame, cut to the declared length

    @property
    def duration(self) -> float:
        return self.end - self.start


def transfers(frames: Iterable[can.Message], can_id: int, length: int) -> list[Transfer]:
    """The complete ISO-TP messages of ``length`` bytes (> 7) sent on ``can_id``; one whose
    consecutive frames stop early, or skip a sequence number, is not counted."""
    need = consecutive_frames_of(length)
    out: list[Transfer] = []
    current: list[can.Message] = []
    for msg in frames:
        if msg.arbitration_id != can_id:
            continue
        kind = frame_type(msg)
        if kind == FIRST:
            declared = ((msg.data[0] & 0x0F) << 8) | msg.data[1]
            current = [msg] if declared == length else []
        elif kind == CONSECUTIVE and current:
            if msg.data[0] & 0x0F != len(current) % 16:
                current = []  # out of sequence: this transfer failed
                continue
            current.append(msg)
            if len(current) == 1 + need:
                chunks = [bytes(current[0].data[2:8])]
                chunks += [bytes(m.data[1:8]) for m in current[1:]]
                cut = length - FIRST_FRAME_DATA - CONSECUTIVE_FRAME_DATA * (need - 1)
                chunks[-1] = chunks[-1][:cut]
                out.append(
                    Transfer(current[0].timestamp, msg.timestamp, len(current), tuple(chunks))
                )
                current = []
    return out


@dataclass(frozen=True)
class Summary:
    count: int
    median_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, seconds: Sequence[float] | np.ndarray) -> Summary:
        ms = np.asarray(seconds, dtype=float) * 1e3
        worst = float(ms.max()) if ms.size else math.nan
        return cls(int(ms.size), median(ms), percentile(ms, 99), worst)


@dataclass(frozen=True)
class PeriodStats:
    """One message's periods (ms) in a window."""

    cycle_ms: float
    count: int  # periods
    median_ms: float
    p99_ms: float
    max_ms: float
    jitter_ms: float  # standard deviation of the periods

    @classmethod
    def of(cls, cycle_s: float, periods_ms: np.ndarray) -> PeriodStats | None:
        """None below 2 periods."""
        if len(periods_ms) < 2:
            return None
        p = np.asarray(periods_ms, dtype=float)
        return cls(cycle_s * 1e3, len(p), median(p), percentile(p, 99), float(p.max()),
                   float(p.std()))  # fmt: skip


Window = tuple[float, float]


def periods_in(stamps: np.ndarray, windows: Sequence[Window]) -> np.ndarray:
    """The periods (ms) between consecutive frames that both lie in one of ``windows``
    (``[start, end)``, bus time); a period across a window's edge is not counted."""
    t = np.sort(stamps)
    parts = [np.diff(t[(t >= start) & (t < end)]) * 1e3 for start, end in windows]
    return np.concatenate(parts) if parts else np.empty(0)


def period_stats(
    frames: Iterable[can.Message], matrix: Matrix, windows: Sequence[Window]
) -> dict[str, PeriodStats]:
    """Period statistics of every cyclic DBC message (and mux instance) in ``windows``."""
    decoded = decode(from_messages(frames), matrix)
    out: dict[str, PeriodStats] = {}
    for (name, mux), stamps in timestamps_by_instance(decoded, matrix).items():
        cycle = matrix.get(name).cycle_time
        if not cycle:
            continue
        stats = PeriodStats.of(cycle, periods_in(stamps, windows))
        if stats is not None:
            out[name if mux is None else f"{name}[{mux}]"] = stats
    return out


def values_in(
    frames: Iterable[can.Message], matrix: Matrix, message: str, signal: str,
    windows: Sequence[Window],
) -> np.ndarray:  # fmt: skip
    """The physical values of ``message.signal`` whose frames lie in one of ``windows``
    (``[start, end)``, bus time), in time order; empty if the trace has no such frame."""
    decoded = decode(from_messages(frames), matrix).messages.get(message)
    if decoded is None:
        return np.empty(0)
    t, values = decoded.t, np.asarray(decoded.signals[signal], dtype=np.float64)
    inside = np.zeros(t.shape, dtype=bool)
    for start, end in windows:
        inside |= (t >= start) & (t < end)
    return values[inside]


def bursts(found: Sequence[Exchange], gap: float) -> list[Window]:
    """The tester's bursts: runs of exchanges (by request time) with less than ``gap`` s
    between one reply and the next request; each from its first request to its last reply."""
    out: list[Window] = []
    for x in sorted(found, key=lambda x: x.request_at):
        if out and x.request_at - out[-1][1] < gap:
            out[-1] = (out[-1][0], max(out[-1][1], x.reply_at))
        else:
            out.append((x.request_at, x.reply_at))
    return out


def pauses(windows: Sequence[Window], margin: float) -> list[Window]:
    """The quiet windows between consecutive ``windows``, ``margin`` s clear of each."""
    return [
        (a[1] + margin, b[0] - margin)
        for a, b in itertools.pairwise(windows)
        if b[0] - a[1] > 2 * margin
    ]


@dataclass(frozen=True)
class RateDifference:
    """One message's periods without and with the tester's traffic (with minus without)."""

    label: str
    without: PeriodStats
    with_diag: PeriodStats

    @property
    def p99_ms(self) -> float:
        return self.with_diag.p99_ms - self.without.p99_ms

    @property
    def jitter_ms(self) -> float:
        return self.with_diag.jitter_ms - self.without.jitter_ms

    @property
    def median_ms(self) -> float:
        return self.with_diag.median_ms - self.without.median_ms


def compare_rates(
    without: Mapping[str, PeriodStats], with_diag: Mapping[str, PeriodStats]
) -> list[RateDifference]:
    """Per message present in both, worst p99 increase first. A message missing from one
    run is a failure to report, not a difference: see :func:`missing`."""
    both = sorted(set(without) & set(with_diag))
    diffs = [RateDifference(k, without[k], with_diag[k]) for k in both]
    return sorted(diffs, key=lambda d: d.p99_ms, reverse=True)


def missing(without: Mapping[str, PeriodStats], with_diag: Mapping[str, PeriodStats]) -> list[str]:
    """Messages one of the two runs does not have."""
    return sorted(set(without) ^ set(with_diag))


def sent_by(
    diffs: Sequence[RateDifference], matrix: Matrix, senders: set[str]
) -> list[RateDifference]:
    """The differences of messages one of ``senders`` sends (order kept)."""
    return [d for d in diffs if senders & set(matrix.get(d.label.split("[")[0]).senders)]
