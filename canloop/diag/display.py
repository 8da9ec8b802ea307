"""What a tester shows of an ECU's diagnostics, and how it reads a user's arguments: pure
functions of a diagnostic description (``canloop diag`` prints with them; no bus here).

DIDs and routines are given by name (``time_gap``) or hex (``0100``, ``0x0100``); DTCs are
shown in SAE J2012 form with their status byte as ISO 14229-1 D.2's flag names.
"""

from __future__ import annotations

import math
from decimal import Decimal
from typing import Any

from canloop.diag.description import SESSIONS, DiagDescription, Did, j2012
from canloop.diag.fault_memory import EXTENDED_DATA_SIZE, status_flags
from canloop.diag.uds_server import EXTENDED_RECORD

SESSION_NAMES = {number: name for name, number in SESSIONS.items()}
ACTIVE_SESSION_DID = 0xF186
INDENT = " " * 10  # under the J2012 code


class DiagArgumentError(ValueError):
    """A DID, routine or value a description does not have or cannot carry (one line)."""


def parse_ident(text: str) -> int | None:
    """``F190``, ``0xF190`` as a 2-byte identifier; None if it is not such hex."""
    digits = text[2:] if text.lower().startswith("0x") else text
    try:
        value = int(digits, 16)
    except ValueError:
        return None
    return value if 0 <= value <= 0xFFFF and 0 < len(digits) <= 4 else None


def find_did(description: DiagDescription, text: str) -> Did:
    """The DID ``text`` names (a name first, then hex); it must be in the description, whose
    codec decodes it."""
    found = next((d for d in description.dids.values() if d.name == text), None)
    ident = parse_ident(text)
    found = found or (description.dids.get(ident) if ident is not None else None)
    if found is None:
        if ident is not None:
            what = f"{text}: {description.ecu} has no DID 0x{ident:04X}"
        else:
            what = f"{text!r}: {description.ecu} has no DID of that name"
        names = ", ".join(d.name for d in description.dids.values())
        raise DiagArgumentError(f"DID {what} ({description.path.name}: {names})")
    return found


def find_routine(description: DiagDescription, text: str) -> tuple[int, str]:
    """(identifier, name) of the routine ``text`` names; hex not in the description is sent
    as it is (name "")."""
    for routine in description.routines.values():
        if routine.name == text:
            return routine.ident, routine.name
    ident = parse_ident(text)
    if ident is None:
        names = ", ".join(r.name for r in description.routines.values())
        raise DiagArgumentError(
            f"routine {text}: not hex nor a routine of {description.ecu} "
            f"({description.path.name}: {names or 'none'})"
        )
    known = description.routines.get(ident)
    return ident, known.name if known is not None else ""


def parse_hex_data(text: str, what: str) -> bytes:
    try:
        return bytes.fromhex(text.removeprefix("0x"))
    except ValueError:
        raise DiagArgumentError(f"{what} {text}: not hex bytes (e.g. 01a0ff)") from None


def parse_value(did: Did, text: str) -> float | str:
    """``text`` as a value ``did``'s codec carries exactly as given (it would saturate what
    it cannot: refused here instead). The range (min, max) is the ECU's to judge."""
    codec = did.codec
    if codec.kind == "ascii":
        if not text.isascii() or len(text) > codec.length:
            raise DiagArgumentError(
                f"VALUE {text!r}: {did.name} takes up to {codec.length} ASCII characters"
            )
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    low, high = codec.raw_range()
    lowest, highest = sorted((low * codec.scale + codec.offset, high * codec.scale + codec.offset))
    if not lowest <= value <= highest:  # NaN too
        raise DiagArgumentError(
            f"VALUE {text!r}: {did.name} ({codec.kind}) takes a number in "
            f"{_number(lowest, did)} .. {_number(highest, did)}{_unit(did)}"
        )
    return value


def format_value(did: Did, value: Any) -> str:
    """A decoded value with its unit, as many decimals as its scale has; the active
    session's number with its name."""
    if did.ident == ACTIVE_SESSION_DID and isinstance(value, int | float):
        return f"{int(value)} ({SESSION_NAMES.get(int(value), 'unknown')})"
    if isinstance(value, str):
        return value
    return f"{_number(float(value), did)}{_unit(did)}"


def did_record(did: Did, value: Any) -> dict[str, Any]:
    """One DID's value for ``--json``."""
    return {
        "did": f"{did.ident:04X}",
        "name": did.name,
        "value": value,
        "unit": did.codec.unit,
        "text": format_value(did, value),
    }


def dtc_record(description: DiagDescription, code: int, status: int) -> dict[str, Any]:
    """One DTC for ``--json`` and for its printed line; DTCs the description lacks too."""
    known = description.dtcs.get(code)
    return {
        "dtc": j2012(code),
        "code": f"{code:06X}",
        "status": f"{status:02X}",
        "flags": status_flags(status),
        "name": known.name if known is not None else "",
        "meaning": known.meaning if known is not None else "not in the description",
    }


def format_dtc(record: dict[str, Any]) -> list[str]:
    """``U1001-87  0x2F  PLANT_VehicleState_missing: ...`` and its flags below."""
    name = f"{record['name']}: " if record["name"] else ""
    lines = [
        f"{record['dtc']}  0x{record['status']}  {name}{record['meaning']}",
        f"{INDENT}{' '.join(record['flags']) or 'no status bit set'}",
    ]
    if "snapshot" in record:
        values = ", ".join(f"{s['name']} {s['text']}" for s in record["snapshot"])
        lines.append(f"{INDENT}snapshot: {values or 'none taken'}")
    for extended in record.get("extended", []):
        fields = [
            f"{k.replace('_', ' ')} {v}" for k, v in extended.items() if k not in ("record", "raw")
        ]
        shown = ", ".join([*fields, f"raw {extended['raw'] or '-'}"])
        lines.append(f"{INDENT}extended data {extended['record']}: {shown}")
    return lines


def _decimals(did: Did) -> int:
    exponents = [
        Decimal(repr(x)).normalize().as_tuple().exponent
        for x in (did.codec.scale, did.codec.offset)
    ]
    return max(0, *(-e for e in exponents if isinstance(e, int)))


def _number(value: float, did: Did) -> str:
    return f"{value:.{_decimals(did)}f}"


def _unit(did: Did) -> str:
    return f" {did.codec.unit}" if did.codec.unit else ""


def parse_dtc(text: str) -> int:
    """A DTC as J2012 (``U1001-87``) or 3-byte hex (``D00187``, ``FFFFFF`` all)."""
    letters = "PCBU"
    head, dash, failure = text.upper().partition("-")
    try:
        if dash and len(head) == 5 and head[0] in letters and head[1] in "0123":
            high = letters.index(head[0]) << 14 | int(head[1]) << 12 | int(head[2:], 16)
            return high << 8 | _hex_byte(failure)
        if not dash and 1 <= len(text.removeprefix("0x")) <= 6:
            return int(text.removeprefix("0x"), 16)
    except ValueError:
        pass
    raise DiagArgumentError(f"DTC {text}: neither J2012 (U1001-87) nor 3-byte hex (D00187)")


def extended_record(number: int, raw: bytes) -> dict[str, Any]:
    """An extended data record; record 1 as canloop's ECUs fill it (fault_memory)."""
    record: dict[str, Any] = {"record": number, "raw": raw.hex()}
    if number == EXTENDED_RECORD and len(raw) == EXTENDED_DATA_SIZE:
        record.update(occurrence_counter=raw[0], aging_counter=raw[1])
    return record


def _hex_byte(text: str) -> int:
    if len(text) != 2:
        raise ValueError(text)
    return int(text, 16)
