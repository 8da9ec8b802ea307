"""Decode a whole trace per message with numpy: every signal of every frame of an id at once.

The DBC is compiled once into a :class:`TracePlan`: per signal, which 64-bit word of the
payload holds it, the right shift and mask that cut it out, its sign bit and its scaling. A
frame's payload is then read as a little-endian (Intel signals) or big-endian (Motorola
signals) ``uint64`` and each signal is two integer operations on the whole column. A signal
that no 8-byte window holds (an unaligned one of more than 57 bits in an FD frame) is built
byte by byte, still on whole columns. The bit numbering is cantools': Intel ``start`` is the
LSB, Motorola ``start`` is the MSB in the DBC's sawtooth numbering.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from cantools.database.can import Message, Signal

from bench.trace.frames import EXTENDED_FLAG, MAX_DATA, FrameArrays
from canloop.com.matrix import Matrix

WORD = 8  # bytes in the uint64 a fast-path signal is cut from
_U64 = npt.NDArray[np.uint64]
_FLOAT_VIEWS = {16: np.float16, 32: np.float32, 64: np.float64}


@dataclass(frozen=True)
class SignalPlan:
    """How to cut one signal out of a column of payloads, worked out once per DBC."""

    name: str
    window: int  # first byte of the 8-byte word; -1: build from single bytes
    big_endian: bool
    shift: int  # right shift of the word that puts the signal's LSB at bit 0
    byte_shifts: tuple[tuple[int, int], ...]  # (byte, left shift, negative = right) if window -1
    length: int
    signed: bool
    is_float: bool
    scale: float | int
    offset: float | int
    integer_out: bool  # cantools gives ints: keep an integer array so values stay exact
    mux_parent: str | None  # the multiplexor this signal depends on, if any
    mux_ids: frozenset[int] | None

    @property
    def mask(self) -> np.uint64:
        return np.uint64((1 << self.length) - 1)


@dataclass(frozen=True)
class MessagePlan:
    name: str
    key: int  # frame id, with EXTENDED_FLAG for 29-bit ids
    length: int
    signals: tuple[SignalPlan, ...]  # multiplexors before the signals they select
    mux: str | None  # the top-level multiplexor
    mux_children: Mapping[str, frozenset[int]]  # multiplexor -> ids cantools can decode


@dataclass(frozen=True)
class TracePlan:
    """A DBC compiled for :func:`decode`; build once and reuse across traces."""

    messages: tuple[MessagePlan, ...]
    #: the DBC's diagnostic (ISO-TP) frame IDs: known, counted, not decoded into signals
    diagnostic_ids: tuple[int, ...] = ()

    @classmethod
    def from_matrix(cls, matrix: Matrix) -> TracePlan:
        return cls(
            tuple(_message_plan(spec.message) for spec in matrix.messages),
            tuple(sorted(matrix.diagnostic_ids)),
        )


@dataclass(frozen=True)
class DecodedMessage:
    """One message's frames: ``t`` and, per signal, its physical values.

    A multiplexed signal exists only in frames whose multiplexor selects it; its array then
    holds only those frames and ``rows[name]`` gives their indices into ``t`` (use
    :meth:`times`). Signals in every frame have no ``rows`` entry and align with ``t``.
    """

    name: str
    t: npt.NDArray[np.float64]
    signals: dict[str, npt.NDArray[Any]]
    rows: dict[str, npt.NDArray[np.intp]] = field(default_factory=dict)
    mux: npt.NDArray[np.int64] | None = None  # top-level multiplexor value per frame

    def times(self, signal: str) -> npt.NDArray[np.float64]:
        rows = self.rows.get(signal)
        return self.t if rows is None else self.t[rows]


@dataclass(frozen=True)
class DecodedTrace:
    messages: dict[str, DecodedMessage]
    frames_total: int
    error_frames: int
    remote_frames: int
    unknown_ids: dict[int, int]  # id (EXTENDED_FLAG set for 29-bit) -> frames
    length_mismatch: dict[str, int]  # message -> frames whose length is not the DBC's
    unknown_mux: dict[str, int]  # message -> frames whose multiplexor value selects nothing
    diagnostic_frames: int = 0  # ISO-TP frames of the DBC's diagnostic messages (no signals)

    def __getitem__(self, name: str) -> DecodedMessage:
        return self.messages[name]


def decode(frames: FrameArrays, matrix: Matrix | TracePlan) -> DecodedTrace:
    """Physical values of every DBC signal in ``frames``, as cantools' ``decode`` gives them.

    ``decode_choices=False, scaling=True``. Error and remote frames are skipped and counted;
    frames of ids the DBC lacks, and frames whose length differs from the DBC's, are counted;
    so are the frames of its diagnostic messages, which carry ISO-TP, not signals.
    """
    plan = matrix if isinstance(matrix, TracePlan) else TracePlan.from_matrix(matrix)
    keys = frames.key
    usable = ~(frames.is_error | frames.is_remote)
    known = np.array([m.key for m in plan.messages], dtype=np.uint32)
    diagnostic = usable & np.isin(keys, np.array(plan.diagnostic_ids, dtype=np.uint32))
    unknown = usable & ~np.isin(keys, known) & ~diagnostic
    ids, counts = np.unique(keys[unknown], return_counts=True)
    decoded: dict[str, DecodedMessage] = {}
    mismatch: dict[str, int] = {}
    unknown_mux: dict[str, int] = {}
    for message in plan.messages:
        rows = np.flatnonzero(usable & (keys == message.key))
        right = frames.length[rows] == message.length
        if not right.all():
            mismatch[message.name] = int(np.count_nonzero(~right))
            rows = rows[right]
        decoded[message.name], lost = _decode_message(message, frames, rows)
        if lost:
            unknown_mux[message.name] = lost
    return DecodedTrace(
        messages=decoded,
        frames_total=len(frames),
        error_frames=int(np.count_nonzero(frames.is_error)),
        remote_frames=int(np.count_nonzero(frames.is_remote & ~frames.is_error)),
        unknown_ids={int(i): int(c) for i, c in zip(ids, counts, strict=True)},
        length_mismatch=mismatch,
        unknown_mux=unknown_mux,
        diagnostic_frames=int(np.count_nonzero(diagnostic)),
    )


def _decode_message(
    message: MessagePlan, frames: FrameArrays, rows: npt.NDArray[np.intp]
) -> tuple[DecodedMessage, int]:
    """All signals of one message's frames; also how many frames had an unknown mux value.

    cantools refuses such a frame outright; here its common signals still decode, and no
    multiplexed signal can be present in it since none is defined for that value.
    """
    payload = frames.data[rows, : max(message.length, WORD)]
    words: dict[tuple[int, bool], _U64] = {}
    values: dict[str, npt.NDArray[Any]] = {}
    present: dict[str, npt.NDArray[np.bool_]] = {}  # only for signals not in every frame
    muxes: dict[str, npt.NDArray[np.int64]] = {}
    lost = np.zeros(len(rows), dtype=np.bool_)
    for sig in message.signals:
        raw = _raw(sig, payload, words)
        here: npt.NDArray[np.bool_] | None = None
        if sig.mux_parent is not None and sig.mux_ids is not None:
            parent = muxes[sig.mux_parent]
            here = np.isin(parent, np.array(sorted(sig.mux_ids), dtype=np.int64))
            if sig.mux_parent in present:
                here &= present[sig.mux_parent]
            present[sig.name] = here
        value = _scaled(sig, raw)
        if sig.name in message.mux_children:
            mux = value.astype(np.int64)
            muxes[sig.name] = mux
            selects = np.isin(mux, np.array(sorted(message.mux_children[sig.name])))
            lost |= ~selects if here is None else here & ~selects
        values[sig.name] = value if here is None else value[here]
    signal_rows = {name: np.flatnonzero(mask) for name, mask in present.items()}
    result = DecodedMessage(
        name=message.name,
        t=frames.timestamp[rows],
        signals=values,
        rows=signal_rows,
        mux=muxes.get(message.mux) if message.mux else None,
    )
    return result, int(np.count_nonzero(lost))


def _raw(
    sig: SignalPlan, payload: npt.NDArray[np.uint8], words: dict[tuple[int, bool], _U64]
) -> _U64:
    """The signal's raw bits, right-aligned in a uint64 per frame."""
    if sig.window < 0:
        raw = np.zeros(len(payload), dtype=np.uint64)
        for byte, left in sig.byte_shifts:
            column = payload[:, byte].astype(np.uint64)
            raw |= column << np.uint64(left) if left >= 0 else column >> np.uint64(-left)
        return raw & sig.mask
    key = (sig.window, sig.big_endian)
    word = words.get(key)
    if word is None:
        block = np.ascontiguousarray(payload[:, sig.window : sig.window + WORD])
        word = block.view("<u8").reshape(-1)
        if sig.big_endian:
            word = word.byteswap()
        words[key] = word
    return (word >> np.uint64(sig.shift)) & sig.mask


def _scaled(sig: SignalPlan, raw: _U64) -> npt.NDArray[Any]:
    """Raw bits to cantools' physical value: float bits, two's complement, scale and offset."""
    number: npt.NDArray[Any]
    if sig.is_float:
        width = _FLOAT_VIEWS[sig.length]
        # A signalling NaN in the payload is data: widening it quietly gives cantools' NaN
        # (numpy would warn "invalid value encountered in cast").
        with np.errstate(invalid="ignore"):
            number = raw.astype(f"<u{sig.length // 8}").view(width).astype(np.float64)
    elif sig.signed:
        sign = np.uint64(1 << (sig.length - 1))
        number = ((raw ^ sign) - sign).view(np.int64)
    else:
        number = raw
    if sig.scale == 1 and sig.offset == 0:
        return number
    if sig.integer_out:
        return number.astype(np.int64) * np.int64(sig.scale) + np.int64(sig.offset)
    return number.astype(np.float64) * sig.scale + sig.offset


def _message_plan(message: Message) -> MessagePlan:
    key = int(message.frame_id) | (EXTENDED_FLAG if message.is_extended_frame else 0)
    length = int(message.length)
    children: dict[str, set[int]] = {}
    for s in message.signals:
        if s.multiplexer_signal is not None and s.multiplexer_ids:
            children.setdefault(s.multiplexer_signal, set()).update(s.multiplexer_ids)
    for s in message.signals:  # a multiplexor whose value table names ids: those decode too
        if s.is_multiplexer and s.conversion.choices:
            children.setdefault(s.name, set()).update(int(k) for k in s.conversion.choices)
    ordered = _parents_first(list(message.signals))
    top = next((s.name for s in ordered if s.is_multiplexer and s.multiplexer_signal is None), None)
    return MessagePlan(
        name=str(message.name),
        key=key,
        length=length,
        signals=tuple(_signal_plan(s, length) for s in ordered),
        mux=top,
        mux_children={name: frozenset(ids) for name, ids in children.items()},
    )


def _parents_first(signals: list[Signal]) -> list[Signal]:
    """Signals ordered so that every multiplexor comes before the signals it selects."""
    done: list[Signal] = []
    names: set[str] = set()
    pending = signals
    while pending:
        ready = [
            s for s in pending if s.multiplexer_signal is None or s.multiplexer_signal in names
        ]
        if not ready:
            raise ValueError(f"signals {[s.name for s in pending]} name a missing multiplexor")
        done += ready
        names |= {s.name for s in ready}
        pending = [s for s in pending if s not in ready]
    return done


def _signal_plan(signal: Signal, message_length: int) -> SignalPlan:
    length = int(signal.length)
    big = signal.byte_order == "big_endian"
    start = int(signal.start)
    # First bit in "network" numbering: Intel counts from byte 0's LSB up, Motorola from byte
    # 0's MSB down (cantools' sawtooth_to_network_bitnum).
    first = 8 * (start // 8) + (7 - start % 8) if big else start
    window, shift, byte_shifts = _placement(first, length, big, max(message_length, WORD))
    conversion = signal.conversion
    is_float = bool(conversion.is_float)
    if is_float and length not in _FLOAT_VIEWS:
        raise ValueError(f"{signal.name}: float signals must be 16, 32 or 64 bits")
    scale, offset = conversion.scale, conversion.offset
    integer = not is_float and isinstance(scale, int) and isinstance(offset, int)
    if integer:  # cantools keeps Python ints; int64 holds them unless the range is too wide
        top = ((1 << length) - 1) * abs(scale) + abs(offset)
        integer = top < (1 << 63)
    return SignalPlan(
        name=str(signal.name),
        window=window,
        big_endian=big,
        shift=shift,
        byte_shifts=byte_shifts,
        length=length,
        signed=bool(signal.is_signed),
        is_float=is_float,
        scale=scale,
        offset=offset,
        integer_out=integer,
        mux_parent=signal.multiplexer_signal,
        mux_ids=None if signal.multiplexer_ids is None else frozenset(signal.multiplexer_ids),
    )


def _placement(
    first: int, length: int, big: bool, width: int
) -> tuple[int, int, tuple[tuple[int, int], ...]]:
    """(window, shift, byte shifts) that cut bits [first, first + length) out of a payload.

    ``first`` counts from the LSB of byte 0 up for Intel, from the MSB of byte 0 down for
    Motorola. Prefer the word at byte 0 (shared by every signal of a classic frame), else the
    word starting at the signal's first byte, else single bytes.
    """
    if first < 0 or first + length > 8 * width or not 1 <= length <= 64:
        raise ValueError(f"bits {first}..{first + length - 1} are outside a {width}-byte frame")
    for window in (0, min(first // 8, min(width, MAX_DATA) - WORD)):
        lo = first - 8 * window
        if lo >= 0 and lo + length <= 64:
            return window, (64 - lo - length) if big else lo, ()
    low, high = first // 8, (first + length - 1) // 8
    if big:  # byte `high` holds the LSB; each byte above it sits 8 bits higher
        drop = 8 * (high + 1) - (first + length)
        return -1, 0, tuple((b, 8 * (high - b) - drop) for b in range(low, high + 1))
    drop = first % 8
    return -1, 0, tuple((b, 8 * (b - low) - drop) for b in range(low, high + 1))
