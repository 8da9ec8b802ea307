"""The communication matrix: a checked view of the DBC that the COM layer runs from.

Conventions read from the DBC (documented in its bus comment):
- a message with signals named ``Counter`` and ``CRC`` is E2E protected, in the profile its
  ``E2EProfile`` attribute names (default ``canloop``; ``P01``, ``P02``, ``P05``: AUTOSAR),
  with ``E2EDataID``, ``E2EDataIDMode`` and ``E2EDataIDList`` as the profile needs
  (:mod:`canloop.com.e2e`, ``docs/e2e.md``); each profile fixes where ``CRC`` and ``Counter``
  may sit (canloop: ``CRC`` one whole byte);
- a message with a signal named ``MAC`` is authenticated (SecOC, :mod:`canloop.com.secoc`):
  it needs a ``Counter`` (the truncated freshness value) and a cycle time (one freshness step);
  the MAC is an unsigned Intel-order raw field;
- a multiplexed message's multiplexor range ``[0|max]`` gives its instances, all sent once
  per cycle;
- ``GenMsgCycleTime`` (ms) and ``GenMsgSendType`` give timing; ``GenSigStartValue`` initial
  values;
- a message with ``DiagRequest`` or ``DiagResponse`` ``Yes`` is a diagnostic one (UDS on
  ISO-TP, canloop.diag): no signals, event driven, ``DiagEcu`` naming the ECU a physical
  request addresses. It is not a COM message: :attr:`Matrix.diagnostic` lists it, apart from
  :attr:`Matrix.messages`, so nothing that encodes, decodes or schedules signals sees it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import cantools
from can.typechecking import CanFilter
from cantools.database.can import Message, Signal

from canloop import DEFAULT_DBC
from canloop.com import e2e
from canloop.com.codec import MessageCodec, compile_codec, compile_range_check
from canloop.com.secoc import MAC_SIGNAL, SecOCLayout
from canloop.held_logs import held_logs

COUNTER_SIGNAL = "Counter"
CRC_SIGNAL = "CRC"
_MAC_BITS = (8, 128)
# Message attributes that mark the diagnostic channel's messages (module docstring).
DIAG_REQUEST_ATTRIBUTE = "DiagRequest"
DIAG_RESPONSE_ATTRIBUTE = "DiagResponse"
DIAG_ECU_ATTRIBUTE = "DiagEcu"
# Message attributes that configure E2E protection (docs/e2e.md).
E2E_PROFILE_ATTRIBUTE = "E2EProfile"
E2E_DATA_ID_ATTRIBUTE = "E2EDataID"
E2E_DATA_ID_MODE_ATTRIBUTE = "E2EDataIDMode"
E2E_DATA_ID_LIST_ATTRIBUTE = "E2EDataIDList"

AttributeDefinitions = Mapping[str, Any]  # cantools' AttributeDefinition by name


class MatrixError(ValueError):
    """The DBC cannot be used: malformed, or it breaks one of the conventions above."""


@dataclass(frozen=True)
class MessageSpec:
    message: Message
    cycle_time: float | None  # seconds
    crc_byte: int | None
    counter_modulo: int | None  # set when the message has an alive counter
    mux_signal: str | None
    mux_values: tuple[int, ...]
    ranges: Mapping[str, tuple[float, float]]
    start_values: Mapping[str, float]
    app_signals: tuple[str, ...]  # what the application sets (no counter, CRC, MAC, multiplexor)
    secoc: SecOCLayout | None = None  # set when the message is authenticated
    # Set when E2E protected: the profile that seals (tx) and checks (rx) its CRC.
    protection: e2e.Protection | None = field(default=None, compare=False)
    # Read on every frame: plain attributes, not properties over cantools' (set below).
    name: str = field(init=False, compare=False)
    frame_id: int = field(init=False, compare=False)
    length: int = field(init=False, compare=False)
    is_extended_id: bool = field(init=False, compare=False)
    is_fd: bool = field(init=False, compare=False)
    codec: MessageCodec | None = field(init=False, compare=False, repr=False)
    in_range: Callable[[Mapping[str, float]], bool] = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", str(self.message.name))
        object.__setattr__(self, "frame_id", int(self.message.frame_id))
        object.__setattr__(self, "length", int(self.message.length))
        object.__setattr__(self, "is_extended_id", bool(self.message.is_extended_frame))
        object.__setattr__(self, "is_fd", bool(self.message.is_fd))
        object.__setattr__(self, "codec", compile_codec(self.message))
        in_range = compile_range_check(self.ranges, every_signal=self.codec is not None)
        object.__setattr__(self, "in_range", in_range)

    @property
    def senders(self) -> tuple[str, ...]:
        return tuple(self.message.senders)

    @property
    def receivers(self) -> frozenset[str]:
        return frozenset(self.message.receivers)

    @property
    def e2e(self) -> bool:
        return self.crc_byte is not None

    @property
    def frames_per_cycle(self) -> int:
        return len(self.mux_values) if self.mux_signal else 1

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Physical values of every signal (numbers, not value-table names)."""
        if self.codec is not None:
            return self.codec.decode(data)
        decoded = self.message.decode(bytes(data), decode_choices=False, scaling=True)
        return cast("dict[str, float]", decoded)

    def encode(self, values: Mapping[str, float]) -> bytes:
        """The payload for physical ``values`` (cantools' ``encode(strict=False)``)."""
        if self.codec is not None:
            return self.codec.encode(values)
        return bytes(self.message.encode(values, scaling=True, strict=False))


@dataclass(frozen=True)
class DiagnosticMessage:
    """A message of the diagnostic channel: its frames are ISO-TP segments of UDS requests
    or responses, sent when a tester talks, never cyclically."""

    name: str
    frame_id: int
    sender: str
    request: bool  # False: a response
    ecu: str | None  # the ECU whose diagnostics these are; None: the functional request


@dataclass(frozen=True)
class Matrix:
    db: cantools.database.can.Database
    path: Path | None
    messages: tuple[MessageSpec, ...]
    bitrate: int
    by_name: Mapping[str, MessageSpec] = field(repr=False)
    by_id: Mapping[int, MessageSpec] = field(repr=False)
    diagnostic: tuple[DiagnosticMessage, ...] = ()

    @classmethod
    def load(cls, path: str | Path = DEFAULT_DBC) -> Matrix:
        path = Path(path)
        if path.is_dir():
            raise MatrixError(f"{path}: is a folder, not a DBC file")
        if path.exists() and path.stat().st_size == 0:
            raise MatrixError(f"{path}: empty file, not a DBC")
        try:
            with held_logs("cantools"):
                db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
                if not isinstance(db, cantools.database.can.Database):
                    raise MatrixError(f"{path}: not a CAN database")
                return cls.from_database(db, path)  # our checks: they say it in one line
        except MatrixError:
            raise
        except FileNotFoundError as exc:
            raise MatrixError(f"{path}: no such DBC file") from exc
        except Exception as exc:  # cantools raises many kinds; all mean "unusable file"
            raise MatrixError(f"{path}: not a valid DBC: {_one_line(exc)}") from exc

    @classmethod
    def from_database(cls, db: cantools.database.can.Database, path: Path | None = None) -> Matrix:
        where = str(path) if path else "DBC"
        definitions = getattr(db.dbc, "attribute_definitions", None) or {}
        diagnostic = tuple(
            d for d in (_diagnostic(m, definitions, where) for m in db.messages) if d is not None
        )
        diagnostic_names = {d.name for d in diagnostic}
        specs = tuple(
            _spec(message, where, definitions)
            for message in db.messages
            if message.name not in diagnostic_names
        )
        _check_unique(specs, where)
        _check_diagnostic_ids(specs, diagnostic, where)
        bitrate = 500_000
        attrs = getattr(db.dbc, "attributes", None) or {}
        if "Baudrate" in attrs:
            bitrate = int(attrs["Baudrate"].value)
        return cls(
            db=db,
            path=path,
            messages=specs,
            bitrate=bitrate,
            by_name={s.name: s for s in specs},
            by_id={s.frame_id: s for s in specs},
            diagnostic=diagnostic,
        )

    @property
    def diagnostic_ids(self) -> frozenset[int]:
        return frozenset(d.frame_id for d in self.diagnostic)

    def diagnostic_of(self, ecu: str) -> tuple[DiagnosticMessage, DiagnosticMessage]:
        """The physical request and response messages of ``ecu``."""
        request = next((d for d in self.diagnostic if d.request and d.ecu == ecu), None)
        response = next((d for d in self.diagnostic if not d.request and d.ecu == ecu), None)
        if request is None or response is None:
            raise KeyError(f"{self.path or 'DBC'}: no diagnostic request and response for {ecu}")
        return request, response

    @property
    def nodes(self) -> tuple[str, ...]:
        return tuple(node.name for node in self.db.nodes)

    def get(self, name: str) -> MessageSpec:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"message {name!r} is not in {self.path or 'the DBC'}") from None

    def sent_by(self, nodes: str | Iterable[str]) -> list[MessageSpec]:
        wanted = {nodes} if isinstance(nodes, str) else set(nodes)
        return [s for s in self.messages if wanted & set(s.senders)]

    def received_by(self, node: str) -> list[MessageSpec]:
        return [s for s in self.messages if node in s.receivers and node not in s.senders]

    def heartbeat_of(self, node: str) -> MessageSpec | None:
        return self.by_name.get(f"{node}_Heartbeat")


def acceptance_filters(specs: Iterable[MessageSpec]) -> list[CanFilter]:
    """python-can filters passing exactly the frames of ``specs``: a node's CAN controller
    acceptance filter (the embedded hub and SocketCAN apply them before the node sees a
    frame, so a node pays nothing for traffic it does not receive)."""
    return [
        {
            "can_id": spec.frame_id,
            "can_mask": 0x1FFFFFFF if spec.is_extended_id else 0x7FF,
            "extended": spec.is_extended_id,
        }
        for spec in specs
    ]


def _one_line(exc: Exception) -> str:
    """cantools' message without its "DBC: " wrapper, control bytes or a second line."""
    text = str(exc).removeprefix("DBC: ").strip('"')
    text = "".join(c if c.isprintable() and c.isascii() else "?" for c in text.replace("\n", " "))
    return text if len(text) <= 120 else text[:120] + "..."


def _check_unique(specs: Iterable[MessageSpec], where: str) -> None:
    """cantools keeps the last of two messages with one ID (a warning only): refuse it."""
    by_id: dict[tuple[int, bool], str] = {}
    names: set[str] = set()
    for spec in specs:
        key = (spec.frame_id, spec.is_extended_id)
        if key in by_id:
            raise MatrixError(
                f"{where}: {by_id[key]} and {spec.name} have the same frame ID 0x{spec.frame_id:X}"
            )
        if spec.name in names:
            raise MatrixError(f"{where}: two messages are named {spec.name}")
        by_id[key] = spec.name
        names.add(spec.name)


def _diagnostic(
    message: Message, definitions: AttributeDefinitions, where: str
) -> DiagnosticMessage | None:
    request = _attribute(message, DIAG_REQUEST_ATTRIBUTE, definitions, where) == "Yes"
    response = _attribute(message, DIAG_RESPONSE_ATTRIBUTE, definitions, where) == "Yes"
    if not request and not response:
        return None
    name = message.name
    if request and response:
        raise MatrixError(f"{where}: {name} is marked both DiagRequest and DiagResponse")
    if message.signals:
        raise MatrixError(
            f"{where}: diagnostic message {name} has signals ({message.signals[0].name}, ...): "
            "its frames are ISO-TP segments, with no DBC signals"
        )
    if message.is_extended_frame or message.length != 8:
        raise MatrixError(
            f"{where}: diagnostic message {name} must be an 8-byte frame with an 11-bit ID"
        )
    if len(message.senders) != 1:
        raise MatrixError(f"{where}: diagnostic message {name} needs exactly one sender")
    sender = message.senders[0]
    ecu = str(_attribute(message, DIAG_ECU_ATTRIBUTE, definitions, where) or "") or None
    return DiagnosticMessage(name, message.frame_id, sender, request, ecu if request else sender)


def _check_diagnostic_ids(
    specs: Iterable[MessageSpec], diagnostic: Iterable[DiagnosticMessage], where: str
) -> None:
    taken = {s.frame_id: s.name for s in specs if not s.is_extended_id}
    for d in diagnostic:
        if d.frame_id in taken:
            raise MatrixError(
                f"{where}: {taken[d.frame_id]} and {d.name} have the same frame ID 0x{d.frame_id:X}"
            )
        taken[d.frame_id] = d.name


def _spec(message: Message, where: str, definitions: AttributeDefinitions) -> MessageSpec:
    name = message.name
    signals = {s.name: s for s in message.signals}
    crc_byte = counter_modulo = None
    protection = None
    if CRC_SIGNAL in signals:
        if COUNTER_SIGNAL not in signals:
            raise MatrixError(f"{where}: {name} has a {CRC_SIGNAL} but no {COUNTER_SIGNAL}")
        protection = _protection(message, signals, definitions, where)
        crc_byte, counter_modulo = protection.crc_byte, protection.counter_modulo
    else:
        _check_unprotected(message, definitions, where)
        if COUNTER_SIGNAL in signals:  # an alive counter may come without a CRC (heartbeats)
            counter_modulo = 1 << signals[COUNTER_SIGNAL].length
    cycle = message.cycle_time
    mux_signal = next((s.name for s in message.signals if s.is_multiplexer), None)
    mux_values: tuple[int, ...] = ()
    if mux_signal:
        mux = signals[mux_signal]
        top = mux.maximum if mux.maximum is not None else (1 << mux.length) - 1
        mux_values = tuple(range(int(top) + 1))
    ranges = {s.name: _range(s) for s in message.signals}
    start_values = {s.name: _start_value(s, ranges[s.name]) for s in message.signals}
    secoc = _secoc_layout(message, signals, crc_byte, where) if MAC_SIGNAL in signals else None
    if secoc is not None and protection is not None and protection.profile != e2e.CANLOOP:
        raise MatrixError(
            f"{where}: {name}: an authenticated message uses the {e2e.CANLOOP} E2E profile "
            f"(its counter is the truncated freshness value), not {protection.profile}"
        )
    skip = {mux_signal, MAC_SIGNAL}
    if counter_modulo:
        skip |= {COUNTER_SIGNAL, CRC_SIGNAL}
    if protection is not None:
        skip |= set(protection.fixed_signals)
    return MessageSpec(
        message=message,
        cycle_time=cycle / 1000.0 if cycle else None,
        crc_byte=crc_byte,
        counter_modulo=counter_modulo,
        mux_signal=mux_signal,
        mux_values=mux_values,
        ranges=ranges,
        start_values=start_values,
        app_signals=tuple(s.name for s in message.signals if s.name not in skip),
        secoc=secoc,
        protection=protection,
    )


# -- E2E protection, from the message's signals and attributes --------------------------------


def _attribute(
    message: Message, name: str, definitions: AttributeDefinitions, where: str, inherit: bool = True
) -> Any:
    """Message attribute ``name``: set on the message, else (``inherit``) its definition's
    default, else None. An enum's value comes as its choice's name."""
    attribute = (message.dbc.attributes if message.dbc is not None else {}).get(name)
    if attribute is not None:
        value, definition = attribute.value, attribute.definition
    elif inherit and name in definitions:
        definition = definitions[name]
        value = definition.default_value
    else:
        return None
    if definition is not None and definition.type_name == "ENUM" and isinstance(value, int):
        choices = list(definition.choices or ())
        if not 0 <= value < len(choices):
            raise MatrixError(f"{where}: {message.name}: {name} {value} is not one of {choices}")
        value = choices[value]
    return value


def _explicit(message: Message, name: str) -> bool:
    return message.dbc is not None and name in message.dbc.attributes


def _check_unprotected(message: Message, definitions: AttributeDefinitions, where: str) -> None:
    """E2E attributes on a message without a CRC are a mistake, not something to ignore."""
    profile = _attribute(message, E2E_PROFILE_ATTRIBUTE, definitions, where, inherit=False)
    named = [n for n in _E2E_OPTIONS if _explicit(message, n)]
    if profile not in (None, "", e2e.CANLOOP):
        named.insert(0, f"{E2E_PROFILE_ATTRIBUTE} {profile}")
    if named:
        raise MatrixError(
            f"{where}: {message.name} sets {', '.join(named)} but has no {CRC_SIGNAL} signal "
            f"(E2E protection needs {COUNTER_SIGNAL} and {CRC_SIGNAL})"
        )


_E2E_OPTIONS = (E2E_DATA_ID_ATTRIBUTE, E2E_DATA_ID_MODE_ATTRIBUTE, E2E_DATA_ID_LIST_ATTRIBUTE)


def _protection(
    message: Message, signals: Mapping[str, Signal], definitions: AttributeDefinitions, where: str
) -> e2e.Protection:
    name = message.name
    value = _attribute(message, E2E_PROFILE_ATTRIBUTE, definitions, where)
    profile = e2e.CANLOOP if value in (None, "") else str(value)
    if profile not in e2e.PROFILES:
        raise MatrixError(
            f"{where}: {name}: {E2E_PROFILE_ATTRIBUTE} {profile!r} is not one of "
            f"{', '.join(e2e.PROFILES)}"
        )

    def bad(what: str) -> MatrixError:
        return MatrixError(f"{where}: {name} ({E2E_PROFILE_ATTRIBUTE} {profile}): {what}")

    crc, counter = signals[CRC_SIGNAL], signals[COUNTER_SIGNAL]
    nibble = signals.get(e2e.DATA_ID_NIBBLE_SIGNAL)
    data_id = _data_id(message, where)
    mode = None
    if profile == e2e.P01:
        mode = str(_attribute(message, E2E_DATA_ID_MODE_ATTRIBUTE, definitions, where) or "BOTH")
        if mode not in e2e.DATA_ID_MODES:
            raise bad(f"{E2E_DATA_ID_MODE_ATTRIBUTE} {mode!r} is not one of {e2e.DATA_ID_MODES}")
    for option, used in (
        (E2E_DATA_ID_MODE_ATTRIBUTE, e2e.P01),
        (E2E_DATA_ID_LIST_ATTRIBUTE, e2e.P02),
    ):
        if profile != used and _explicit(message, option):
            raise bad(f"{option} applies to {used} only")
    if (nibble is not None) != (mode == "NIBBLE"):
        raise bad(
            f"a {e2e.DATA_ID_NIBBLE_SIGNAL} signal goes with P01 Data ID mode NIBBLE, and only"
        )

    if profile == e2e.CANLOOP:
        if crc.length != 8 or crc.start % 8 or crc.byte_order != "little_endian":
            raise MatrixError(f"{where}: {name}.CRC must be one whole byte (8 bits, byte aligned)")
        if data_id is not None:
            raise bad(f"its Data ID is the frame ID; {E2E_DATA_ID_ATTRIBUTE} is for P01 and P05")
        return e2e.CanloopProfile(int(message.frame_id), crc.start // 8, 1 << counter.length)
    fields = (crc, counter) if nibble is None else (crc, counter, nibble)
    if not all(_raw_field(s) for s in fields):
        raise bad("its E2E signals must be unsigned Intel-order raw fields (scale 1, offset 0)")
    if profile == e2e.P01:
        if crc.length != 8 or crc.start % 8:
            raise bad("CRC must be one whole byte (8 bits, byte aligned)")
        for signal in fields[1:]:
            if signal.length != 4 or signal.start % 4:
                raise bad(f"{signal.name} must be 4 bits at a multiple of 4 (one nibble)")
        limit = 0xFFF if mode == "NIBBLE" else 0xFFFF
        data_id = _checked_data_id(message, data_id, limit, where)
        assert mode is not None
        nibble_bit = nibble.start if nibble is not None else None
        return e2e.Profile01(data_id, mode, crc.start // 8, counter.start, nibble_bit)
    if profile == e2e.P02:
        if (crc.start, crc.length, counter.start, counter.length) != (0, 8, 8, 4):
            raise bad("CRC must be byte 0 and Counter the low nibble of byte 1 (bits 8..11)")
        if data_id is not None:
            raise bad(
                f"takes 16 Data IDs in {E2E_DATA_ID_LIST_ATTRIBUTE}, not {E2E_DATA_ID_ATTRIBUTE}"
            )
        return e2e.Profile02(_data_id_list(message, definitions, where))
    if crc.length != 16 or crc.start % 8 or (counter.start, counter.length) != (crc.start + 16, 8):
        raise bad("CRC must be 16 bits, byte aligned, and Counter the 8 bits right after it")
    data_id = _checked_data_id(message, data_id, 0xFFFF, where)
    return e2e.Profile05(data_id, crc.start // 8)


def _raw_field(signal: Signal) -> bool:
    return (
        signal.byte_order == "little_endian"
        and not signal.is_signed
        and not signal.is_float
        and signal.scale == 1
        and signal.offset == 0
    )


def _data_id(message: Message, where: str) -> int | None:
    """``E2EDataID`` when set on the message (its definition's default is not used: one Data ID
    for every message would defeat its purpose)."""
    if not _explicit(message, E2E_DATA_ID_ATTRIBUTE):
        return None
    value = message.dbc.attributes[E2E_DATA_ID_ATTRIBUTE].value  # type: ignore[union-attr]
    try:
        return value if isinstance(value, int) else int(str(value).strip(), 0)
    except ValueError:
        raise MatrixError(
            f"{where}: {message.name}: {E2E_DATA_ID_ATTRIBUTE} {value!r} is not a number"
        ) from None


def _checked_data_id(message: Message, data_id: int | None, limit: int, where: str) -> int:
    """The Data ID, by default the frame ID, within the profile's ``limit``."""
    value = int(message.frame_id) if data_id is None else data_id
    if not 0 <= value <= limit:
        origin = "the frame ID" if data_id is None else E2E_DATA_ID_ATTRIBUTE
        raise MatrixError(
            f"{where}: {message.name}: Data ID 0x{value:X} ({origin}) is outside 0..0x{limit:X}"
            + (f"; set {E2E_DATA_ID_ATTRIBUTE}" if data_id is None else "")
        )
    return value


def _data_id_list(
    message: Message, definitions: AttributeDefinitions, where: str
) -> tuple[int, ...]:
    text = str(_attribute(message, E2E_DATA_ID_LIST_ATTRIBUTE, definitions, where) or "")
    try:
        ids = tuple(int(item, 0) for item in re.split(r"[\s,]+", text.strip()) if item)
    except ValueError:
        ids = ()
    if len(ids) != 16 or not all(0 <= i <= 0xFF for i in ids):
        raise MatrixError(
            f"{where}: {message.name}: profile P02 needs {E2E_DATA_ID_LIST_ATTRIBUTE}: 16 Data IDs "
            f"of 0..255 (decimal or 0x hex) separated by spaces or commas, got {text!r}"
        )
    return ids


def _secoc_layout(
    message: Message, signals: Mapping[str, Signal], crc_byte: int | None, where: str
) -> SecOCLayout:
    name = message.name
    mac = signals[MAC_SIGNAL]
    if COUNTER_SIGNAL not in signals:
        raise MatrixError(f"{where}: {name} has a {MAC_SIGNAL} but no {COUNTER_SIGNAL} (freshness)")
    if not message.cycle_time:
        raise MatrixError(f"{where}: {name} has a {MAC_SIGNAL} but no GenMsgCycleTime (freshness)")
    if any(s.is_multiplexer or s.multiplexer_ids for s in message.signals):
        raise MatrixError(f"{where}: {name}: an authenticated message cannot be multiplexed")
    if (
        mac.byte_order != "little_endian"
        or mac.is_signed
        or mac.is_float
        or mac.scale != 1
        or mac.offset != 0
        or not _MAC_BITS[0] <= mac.length <= _MAC_BITS[1]
    ):
        raise MatrixError(
            f"{where}: {name}.{MAC_SIGNAL} must be an unsigned Intel-order raw field "
            f"(scale 1, offset 0) of {_MAC_BITS[0]} to {_MAC_BITS[1]} bits"
        )
    return SecOCLayout(
        mac_start=mac.start,
        mac_length=mac.length,
        freshness_bits=signals[COUNTER_SIGNAL].length,
        tick_us=round(message.cycle_time * 1000),
        crc_byte=crc_byte,
    )


def _range(signal: Signal) -> tuple[float, float]:
    """Physical range: the DBC's [min|max], or what the raw bits can hold."""
    if signal.is_signed:
        raw_lo, raw_hi = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << signal.length) - 1
    ends = sorted((raw_lo * signal.scale + signal.offset, raw_hi * signal.scale + signal.offset))
    lo = signal.minimum if signal.minimum is not None else ends[0]
    hi = signal.maximum if signal.maximum is not None else ends[1]
    if lo == hi == 0:  # an unset [0|0] range in a DBC means "no range given"
        lo, hi = ends
    return float(lo), float(hi)


def _start_value(signal: Signal, bounds: tuple[float, float]) -> float:
    value = float(signal.initial) if isinstance(signal.initial, int | float) else 0.0
    lo, hi = bounds
    return min(max(value, lo), hi)


def frame_bits_worst_case(data_bytes: int, extended: bool = False) -> int:
    """Bits on the wire for a classic CAN frame with worst-case bit stuffing, incl. 3-bit IFS.

    Davis et al., "Controller Area Network (CAN) schedulability analysis", Real-Time
    Systems 35 (2007), eq. (2): ``g + 8n + 13 + floor((g + 8n - 1) / 4)`` with g = 34 (11-bit)
    or 54 (29-bit). 135 bits for an 8-byte standard frame.
    """
    g = 54 if extended else 34
    return g + 8 * data_bytes + 13 + math.floor((g + 8 * data_bytes - 1) / 4)


@dataclass(frozen=True)
class LoadRow:
    name: str
    frame_id: int
    cycle_ms: float
    frames_per_s: float
    bits_per_frame: int
    bits_per_s: float
    load_percent: float


def nominal_bus_load(matrix: Matrix) -> tuple[list[LoadRow], float]:
    """Per-message and total bus load at DBC cycle times with worst-case stuffing."""
    rows = []
    for spec in matrix.messages:
        if not spec.cycle_time:
            continue
        fps = spec.frames_per_cycle / spec.cycle_time
        bits = frame_bits_worst_case(spec.length, spec.is_extended_id)
        rows.append(
            LoadRow(
                spec.name,
                spec.frame_id,
                spec.cycle_time * 1e3,
                fps,
                bits,
                fps * bits,
                100.0 * fps * bits / matrix.bitrate,
            )
        )
    return rows, sum(r.load_percent for r in rows)
