"""An ECU's diagnostic description: the one source for its UDS server and for the tester.

One TOML file per ECU under ``dbc/diag/`` (beside the DBC: both describe the network as a
tester sees it). It names the ECU's ISO-TP addresses and timing, its data identifiers (DIDs)
with their codecs, its DTCs with their meaning and the supervision check behind each, its
routines and its security levels.

Why not ODX (``odxtools``): ODX is the exchange format diagnostic testers read, and
odxtools reads it well, but a PDX for three small ECUs is thousands of lines of XML
(DIAG-LAYER-CONTAINER, BASE-VARIANT, DOP, COMPU-METHOD, ...) that nobody here would review,
and odxtools pulls in its own stack at import. The server needs six tables; this file is
those six tables. ``canloop.diag.description.udsoncan_config`` gives the tester the same
DIDs and snapshot layout, so the two cannot drift apart.

A bad file raises :class:`DiagDescriptionError` with one line naming the file, the key and
what is wrong.
"""

from __future__ import annotations

import struct
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DESCRIPTION_DIR = Path(__file__).resolve().parents[2] / "dbc" / "diag"

SESSIONS = {"default": 0x01, "programming": 0x02, "extended": 0x03}
# ISO-TP's largest message on classic CAN with the 12-bit first-frame length (ISO 15765-2):
# a DID's reply (0x62, its 2-byte ID, the data) and a write (0x2E, ID, data) must fit it.
ISOTP_MAX_MESSAGE = 4095
MAX_DID_DATA = ISOTP_MAX_MESSAGE - 3
# struct formats of the numeric codecs (big-endian, as UDS puts data on the wire).
NUMERIC = {"u8": ">B", "u16": ">H", "u32": ">I", "i8": ">b", "i16": ">h", "i32": ">i"}


class DiagDescriptionError(ValueError):
    """A diagnostic description that cannot be used: file, key and what is wrong."""


@dataclass(frozen=True)
class Codec:
    """How a DID's physical value becomes bytes: ``raw = round((value - offset) / scale)``."""

    kind: str  # a NUMERIC key, "ascii" (fixed length, space padded) or "bytes" (opaque)
    scale: float = 1.0
    offset: float = 0.0
    length: int = 0  # ascii and bytes only
    unit: str = ""

    @property
    def size(self) -> int:
        if self.kind in ("ascii", "bytes"):
            return self.length
        return struct.calcsize(NUMERIC[self.kind])

    def encode(self, value: float | str | bytes) -> bytes:
        if self.kind == "bytes":
            if not isinstance(value, bytes | bytearray) or len(value) != self.length:
                raise ValueError(f"a bytes DID takes exactly {self.length} bytes")
            return bytes(value)
        if isinstance(value, bytes | bytearray):
            raise ValueError(f"a {self.kind} DID takes a value, not bytes")
        if self.kind == "ascii":
            text = str(value).encode("ascii")
            if len(text) > self.length:
                raise ValueError(f"{value!r} is longer than {self.length} characters")
            return text.ljust(self.length, b" ")
        fmt = NUMERIC[self.kind]
        raw = round((float(value) - self.offset) / self.scale)
        low, high = self.raw_range()
        return struct.pack(fmt, min(high, max(low, raw)))  # saturate, as a COM layer would

    def decode(self, data: bytes) -> float | str | bytes:
        if self.kind == "bytes":
            return bytes(data)
        if self.kind == "ascii":
            return data.decode("ascii", errors="replace").rstrip(" ")
        (raw,) = struct.unpack(NUMERIC[self.kind], data)
        return float(raw * self.scale + self.offset)

    def raw_range(self) -> tuple[int, int]:
        bits = self.size * 8
        if self.kind.startswith("i"):
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1


@dataclass(frozen=True)
class Did:
    """A data identifier: a constant (identification), a live value, a calibration, or a
    block (opaque bytes the ECU keeps, as in NVRAM, and the tester may write back)."""

    ident: int
    name: str
    codec: Codec
    value: float | str | None = None  # a constant
    source: str | None = None  # live: what the ECU's values() callback is asked for
    calibration: str | None = None  # writable: the ECU's calibration parameter
    block: str | None = None  # writable: a byte block the ECU stores (codec "bytes")
    minimum: float | None = None
    maximum: float | None = None
    read_sessions: frozenset[int] = frozenset(SESSIONS.values())
    write_sessions: frozenset[int] = frozenset({SESSIONS["extended"]})
    write_security: int = 1  # the security level a write needs

    @property
    def writable(self) -> bool:
        return self.calibration is not None or self.block is not None


@dataclass(frozen=True)
class Dtc:
    """A DTC: its 3-byte code (SAE J2012 two bytes + failure type byte) and what sets it."""

    code: int
    name: str
    meaning: str
    check: str  # the supervision check that reports it, e.g. "timeout:PLANT_VehicleState"
    warning_indicator: bool = False

    @property
    def display(self) -> str:
        """J2012 form, e.g. U3001-87."""
        return j2012(self.code)


def j2012(code: int) -> str:
    """A 3-byte DTC in SAE J2012 form: the letter and four digits of its two high bytes, the
    failure type byte after a dash (0xD00187 is U1001-87). Any ECU's DTC, described or not."""
    letters = "PCBU"
    high = code >> 8
    return f"{letters[high >> 14]}{(high >> 12) & 0x3}{high & 0xFFF:03X}-{code & 0xFF:02X}"


@dataclass(frozen=True)
class Routine:
    ident: int
    name: str
    duration_s: float = 0.0  # longer than P2: the server answers 0x78 first
    sessions: frozenset[int] = frozenset({SESSIONS["extended"]})
    security: int = 0  # 0: none needed


@dataclass(frozen=True)
class SecurityLevel:
    level: int  # requestSeed is sub-function 2*level-1, sendKey 2*level
    secret: bytes  # AES-128 key of the seed-to-key algorithm (canloop.diag.security)
    max_attempts: int = 3
    delay_s: float = 10.0


@dataclass(frozen=True)
class FaultMemoryConfig:
    """Debounce (counter based, ISO 14229-1 Annex D's fault detection counter), and how
    many operation cycles confirm a DTC and age a confirmed one out."""

    fail_step: int = 64  # +64 per failed report: testFailed on the 2nd in a row
    pass_step: int = 32  # -32 per passed report: testPassed after 4 in a row (jump to 0 first)
    confirm_cycles: int = 1  # failed in this many operation cycles: confirmedDTC
    aging_cycles: int = 3  # passed-only cycles that clear confirmedDTC
    snapshot_dids: tuple[int, ...] = ()


@dataclass(frozen=True)
class DiagDescription:
    ecu: str
    path: Path
    request_id: int
    response_id: int
    functional_id: int
    p2_s: float
    p2_star_s: float
    s3_s: float
    dids: Mapping[int, Did]
    dtcs: Mapping[int, Dtc]
    routines: Mapping[int, Routine]
    security: Mapping[int, SecurityLevel]
    fault_memory: FaultMemoryConfig = field(default_factory=FaultMemoryConfig)
    max_dids_per_request: int = 8

    def did_named(self, name: str) -> Did:
        for did in self.dids.values():
            if did.name == name:
                return did
        raise KeyError(f"{self.ecu}: no DID named {name!r}")

    def dtc_for(self, check: str) -> Dtc | None:
        return next((d for d in self.dtcs.values() if d.check == check), None)


def load(ecu: str, directory: Path = DESCRIPTION_DIR) -> DiagDescription:
    """The description of ``ecu`` (MAB, EPC, PLANT) from ``directory/<ecu>.toml``."""
    return read(directory / f"{ecu.lower()}.toml")


def read(path: Path) -> DiagDescription:
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise DiagDescriptionError(f"{path}: no such diagnostic description") from None
    except tomllib.TOMLDecodeError as exc:
        raise DiagDescriptionError(f"{path}: not TOML: {exc}") from None
    return _Parser(path).description(data)


class _Parser:
    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, what: str) -> DiagDescriptionError:
        return DiagDescriptionError(f"{self.path}: {key}: {what}")

    def get(
        self, table: Mapping[str, Any], key: str, where: str, kind: type, default: Any = ...
    ) -> Any:
        if key not in table:
            if default is ...:
                raise self.fail(f"{where}.{key}" if where else key, "missing")
            return default
        value = table[key]
        ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if not ok:
            raise self.fail(
                f"{where}.{key}" if where else key, f"expected {kind.__name__}, got {value!r}"
            )
        return value

    def can_id(self, table: Mapping[str, Any], key: str, where: str) -> int:
        value = self.get(table, key, where, int)
        if not 0 <= value <= 0x7FF:
            raise self.fail(f"{where}.{key}", f"0x{value:X} is not an 11-bit CAN ID")
        return int(value)

    def sessions(
        self, table: Mapping[str, Any], key: str, where: str, default: set[int]
    ) -> frozenset[int]:
        names = self.get(table, key, where, list, None)
        if names is None:
            return frozenset(default)
        unknown = [n for n in names if n not in SESSIONS]
        if unknown:
            raise self.fail(
                f"{where}.{key}", f"unknown session {unknown[0]!r} (one of {', '.join(SESSIONS)})"
            )
        return frozenset(SESSIONS[n] for n in names)

    def codec(self, table: Mapping[str, Any], where: str) -> Codec:
        kind = self.get(table, "type", where, str)
        if kind not in ("ascii", "bytes") and kind not in NUMERIC:
            raise self.fail(
                f"{where}.type", f"unknown codec {kind!r} (ascii, bytes, {', '.join(NUMERIC)})"
            )
        length = self.get(table, "length", where, int, 0)
        if kind in ("ascii", "bytes") and not 0 < length <= MAX_DID_DATA:
            raise self.fail(
                f"{where}.length",
                f"the {kind} codec needs a length of 1..{MAX_DID_DATA} (its reply and its write "
                f"must fit one {ISOTP_MAX_MESSAGE}-byte ISO-TP message), got {length}",
            )
        scale = self.get(table, "scale", where, float, 1.0)
        if scale == 0:
            raise self.fail(f"{where}.scale", "must not be 0")
        return Codec(kind, scale, self.get(table, "offset", where, float, 0.0), length,
                     self.get(table, "unit", where, str, ""))  # fmt: skip

    def description(self, data: Mapping[str, Any]) -> DiagDescription:
        ecu = self.get(data, "ecu", "", dict)
        dids: dict[int, Did] = {}
        for index, table in enumerate(self.get(data, "did", "", list, [])):
            did = self.did(table, f"did[{index}]")
            if did.ident in dids:
                raise self.fail(f"did[{index}].id", f"0x{did.ident:04X} is declared twice")
            dids[did.ident] = did
        dtcs: dict[int, Dtc] = {}
        for index, table in enumerate(self.get(data, "dtc", "", list, [])):
            where = f"dtc[{index}]"
            code = self.get(table, "code", where, int)
            if not 0 < code <= 0xFFFFFF:
                raise self.fail(f"{where}.code", f"0x{code:X} is not a 3-byte DTC")
            if code in dtcs:
                raise self.fail(f"{where}.code", f"0x{code:06X} is declared twice")
            dtcs[code] = Dtc(code, self.get(table, "name", where, str),
                             self.get(table, "meaning", where, str),
                             self.get(table, "check", where, str),
                             self.get(table, "warning_indicator", where, bool, False))  # fmt: skip
        routines: dict[int, Routine] = {}
        for index, table in enumerate(self.get(data, "routine", "", list, [])):
            where = f"routine[{index}]"
            ident = self.get(table, "id", where, int)
            routines[ident] = Routine(
                ident, self.get(table, "name", where, str),
                self.get(table, "duration_s", where, float, 0.0),
                self.sessions(table, "sessions", where, {SESSIONS["extended"]}),
                self.get(table, "security", where, int, 0),
            )  # fmt: skip
        security: dict[int, SecurityLevel] = {}
        for index, table in enumerate(self.get(data, "security", "", list, [])):
            where = f"security[{index}]"
            level = self.get(table, "level", where, int)
            if not 1 <= level <= 0x3F:
                raise self.fail(f"{where}.level", f"{level} is not a level 1..63")
            try:
                secret = bytes.fromhex(self.get(table, "secret", where, str))
            except ValueError:
                raise self.fail(f"{where}.secret", "not hex") from None
            if len(secret) != 16:
                raise self.fail(f"{where}.secret", f"{len(secret)} bytes, an AES-128 key is 16")
            security[level] = SecurityLevel(
                level,
                secret,
                self.get(table, "max_attempts", where, int, 3),
                self.get(table, "delay_s", where, float, 10.0),
            )
        for did in dids.values():
            if did.writable and did.write_security and did.write_security not in security:
                raise self.fail(
                    f"did 0x{did.ident:04X}", f"security level {did.write_security} is not declared"
                )
        fm = self.get(data, "fault_memory", "", dict, {})
        snapshot = tuple(self.get(fm, "snapshot_dids", "fault_memory", list, []))
        missing = [d for d in snapshot if d not in dids]
        if missing:
            raise self.fail(
                "fault_memory.snapshot_dids", f"0x{missing[0]:04X} is not a declared DID"
            )
        memory = FaultMemoryConfig(
            self.get(fm, "fail_step", "fault_memory", int, 64),
            self.get(fm, "pass_step", "fault_memory", int, 32),
            self.get(fm, "confirm_cycles", "fault_memory", int, 1),
            self.get(fm, "aging_cycles", "fault_memory", int, 3),
            snapshot,
        )
        for key in ("fail_step", "pass_step", "confirm_cycles", "aging_cycles"):
            if not 1 <= getattr(memory, key) <= 255:
                raise self.fail(f"fault_memory.{key}", "must be 1..255")
        return DiagDescription(
            ecu=self.get(ecu, "name", "ecu", str),
            path=self.path,
            request_id=self.can_id(ecu, "request_id", "ecu"),
            response_id=self.can_id(ecu, "response_id", "ecu"),
            functional_id=self.can_id(ecu, "functional_id", "ecu"),
            p2_s=self.get(ecu, "p2_ms", "ecu", int, 50) / 1e3,
            p2_star_s=self.get(ecu, "p2_star_ms", "ecu", int, 5000) / 1e3,
            s3_s=self.get(ecu, "s3_ms", "ecu", int, 5000) / 1e3,
            dids=dids,
            dtcs=dtcs,
            routines=routines,
            security=security,
            fault_memory=memory,
            max_dids_per_request=self.get(ecu, "max_dids_per_request", "ecu", int, 8),
        )

    def did(self, table: Mapping[str, Any], where: str) -> Did:
        ident = self.get(table, "id", where, int)
        if not 0 <= ident <= 0xFFFF:
            raise self.fail(f"{where}.id", f"0x{ident:X} is not a 2-byte DID")
        codec = self.codec(self.get(table, "codec", where, dict), f"{where}.codec")
        kinds = [k for k in ("value", "source", "calibration", "block") if k in table]
        if len(kinds) != 1:
            raise self.fail(where, "needs exactly one of value, source, calibration, block")
        if (codec.kind == "bytes") != (kinds[0] == "block"):
            raise self.fail(where, "a block has the bytes codec, and only a block has it")
        value = table.get("value")
        if value is not None:
            try:
                codec.encode(value)
            except (ValueError, TypeError) as exc:
                raise self.fail(f"{where}.value", str(exc)) from None
        return Did(
            ident,
            self.get(table, "name", where, str),
            codec,
            value=value,
            source=self.get(table, "source", where, str, None),
            calibration=self.get(table, "calibration", where, str, None),
            block=self.get(table, "block", where, str, None),
            minimum=self.get(table, "min", where, float, None),
            maximum=self.get(table, "max", where, float, None),
            read_sessions=self.sessions(table, "read_sessions", where, set(SESSIONS.values())),
            write_sessions=self.sessions(table, "write_sessions", where, {SESSIONS["extended"]}),
            write_security=self.get(table, "write_security", where, int, 1),
        )
