"""``canloop diag ACTION``: UDS with one ECU on any bus, emulated or real.

    canloop diag read-did vin vehicle_speed --ecu MAB
    canloop diag write-did time_gap 1.8 --ecu MAB --unlock 1
    canloop diag read-dtc --snapshot --ecu MAB --bus socketcan:can0
    canloop diag read-did F190 --description my_ecu.toml --bus socketcan:can0

The tester is udsoncan's Client (canloop.diag.client), configured from the ECU's
diagnostic description (``--ecu`` one of the bench's, or ``--description`` a user's own);
what it prints comes from canloop.diag.display. ``--unlock LEVEL`` first enters the extended
session and unlocks LEVEL with the description's seed-to-key algorithm. Exit status: 0 done,
1 a negative (or unusable) response, 2 no answer, or a bad argument, bus or description.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from udsoncan.client import Client
from udsoncan.exceptions import (
    ConfigError,
    InvalidResponseException,
    NegativeResponseException,
    TimeoutException,
    UnexpectedResponseException,
)

from bench.cli.commands import add_command
from canloop.argtypes import positive_float
from canloop.busspec import DEFAULT_BUS_SPEC, BusSpecError, open_bus, parse_bus_spec
from canloop.diag import display
from canloop.diag.client import uds_client
from canloop.diag.description import (
    DESCRIPTION_DIR,
    SESSIONS,
    DiagDescription,
    DiagDescriptionError,
    j2012,
    load,
    read,
)
from canloop.diag.readout import FAILED_MASK
from canloop.held_logs import held_logs

ECUS = sorted(path.stem.upper() for path in DESCRIPTION_DIR.glob("*.toml"))
RESETS = {"hard": 0x01, "keyoff": 0x02, "soft": 0x03}
ROUTINE_CONTROLS = {"start": 0x01, "stop": 0x02, "result": 0x03}
DEFAULT_MASK = FAILED_MASK  # failed now, this cycle or since the clear, pending, confirmed, lamp
Result = tuple[list[str], dict[str, Any]]  # printed lines, --json
Request = Callable[[Client], Result]


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "diag")
    _common(parser, None)  # before the action, or after it
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    def action(name: str, summary: str, build: Callable[..., Request]) -> argparse.ArgumentParser:
        found: argparse.ArgumentParser = actions.add_parser(name, help=summary, description=summary)
        found.set_defaults(func=run, build=build)
        return found

    dtc = action("read-dtc", "ReadDTCInformation 0x02 by status mask", _read_dtc)
    dtc.add_argument(
        "--mask",
        type=_byte,
        default=DEFAULT_MASK,
        help="status mask, hex (default AF; FF: every DTC with any bit)",
    )
    dtc.add_argument("--snapshot", action="store_true", help="and each one's snapshot (0x04)")
    dtc.add_argument("--extended", action="store_true", help="and its extended data (0x06)")
    clear = action("clear-dtc", "ClearDiagnosticInformation 0x14", _clear_dtc)
    clear.add_argument("group", nargs="?", default="FFFFFF", help="DTC (U1001-87) or all: FFFFFF")
    did = action("read-did", "ReadDataByIdentifier 0x22", _read_did)
    did.add_argument("dids", nargs="+", metavar="DID", help="name or hex, e.g. vin or F190")
    write = action("write-did", "WriteDataByIdentifier 0x2E (in its session)", _write_did)
    write.add_argument("did", metavar="DID")
    write.add_argument("value", metavar="VALUE", help="physical value, in the DID's unit")
    reset = action("reset", "ECUReset 0x11", _reset)
    reset.add_argument("kind", nargs="?", choices=RESETS, default="hard")
    session = action("session", "DiagnosticSessionControl 0x10", _session)
    session.add_argument("session", choices=SESSIONS)
    action("unlock", "extended session, then SecurityAccess 0x27", _unlock).add_argument(
        "level", type=int
    )
    routine = action("routine", "RoutineControl 0x31 (in its session)", _routine)
    routine.add_argument("routine", metavar="ID", help="name or hex")
    routine.add_argument("control", choices=ROUTINE_CONTROLS)
    routine.add_argument("data", nargs="?", default="", help="hex option record")
    for subparser in actions.choices.values():
        _common(subparser, argparse.SUPPRESS)


def _common(parser: argparse.ArgumentParser, default: Any) -> None:
    """Options accepted before and after the action. The action's parser has no defaults
    (argparse.SUPPRESS): its own would overwrite what was given before the action."""

    def given(value: Any) -> Any:
        return default if default is argparse.SUPPRESS else value

    parser.add_argument(
        "--bus", default=given(DEFAULT_BUS_SPEC), help=f"bus spec (default {DEFAULT_BUS_SPEC})"
    )
    ecu = parser.add_mutually_exclusive_group()
    ecu.add_argument("--ecu", type=str.upper, choices=ECUS, default=given(None))
    ecu.add_argument(
        "--description",
        type=Path,
        default=given(None),
        metavar="FILE.toml",
        help="the diagnostic description of your own ECU",
    )
    parser.add_argument(
        "--timeout",
        type=positive_float,
        default=given(1.0),
        help="seconds to wait for an answer (default 1)",
    )
    parser.add_argument(
        "--unlock",
        type=int,
        default=given(None),
        metavar="LEVEL",
        help="first: extended session and SecurityAccess LEVEL",
    )
    parser.add_argument("--json", action="store_true", default=given(False))


def run(args: argparse.Namespace) -> int:
    try:
        description = _description(args)
        for level in (args.unlock, getattr(args, "level", None)):
            _security_level(description, level)
        request = args.build(description, args)  # every argument checked before the bus
        spec = parse_bus_spec(args.bus)
        bus = open_bus(spec, **({"client_name": "diag"} if spec.is_embedded else {}))
    except (DiagDescriptionError, display.DiagArgumentError, BusSpecError) as exc:
        return _fail(args, 2, f"{args.action}: {exc}")
    ecu = description.ecu
    config = {"p2_timeout": args.timeout, "request_timeout": args.timeout + description.p2_star_s}
    try:
        with held_logs("UdsClient"), uds_client(bus, description, **config) as client:
            if args.unlock is not None:
                client.change_session(SESSIONS["extended"])
                client.unlock_security_access(args.unlock)
            lines, data = request(client)
    except NegativeResponseException as exc:
        response = exc.response
        service = response.service.get_name() if response.service is not None else "request"
        code = response.code or 0
        name = response.code_name[:1].lower() + response.code_name[1:]
        return _fail(
            args,
            1,
            f"{ecu}: {service}: negative response 0x{code:02X} {name}",
            nrc=code,
            nrc_name=name,
        )
    except TimeoutException:
        return _fail(
            args,
            2,
            f"{ecu}: no answer within {args.timeout:g} s: requested on "
            f"0x{description.request_id:03X}, listened on 0x{description.response_id:03X}"
            f" ({spec})",
        )
    except (InvalidResponseException, UnexpectedResponseException, ConfigError) as exc:
        return _fail(args, 1, f"{ecu}: {exc}")
    finally:
        bus.shutdown()
    if args.json:
        print(json.dumps({"ecu": ecu, "action": args.action, **data}, indent=2))
    else:
        print("\n".join(f"{ecu}: {line}" if i == 0 else line for i, line in enumerate(lines)))
    return 0


def _description(args: argparse.Namespace) -> DiagDescription:
    if args.description is not None:
        return read(args.description)
    if args.ecu is None:
        raise display.DiagArgumentError(
            f"which ECU? give --ecu ({'|'.join(ECUS)}) or --description"
        )
    return load(args.ecu)


def _security_level(description: DiagDescription, level: int | None) -> None:
    if level is not None and level not in description.security:
        levels = ", ".join(map(str, description.security)) or "none"
        raise display.DiagArgumentError(
            f"LEVEL {level}: {description.ecu} has no such security level (levels: {levels})"
        )


def _fail(args: argparse.Namespace, status: int, line: str, **details: Any) -> int:
    print(f"canloop diag: {line}", file=sys.stderr)
    if args.json:
        print(json.dumps({"action": args.action, "error": line, **details}))
    return status


def _byte(text: str) -> int:
    value = display.parse_ident(text)
    if value is None or value > 0xFF:
        raise argparse.ArgumentTypeError(f"{text!r} is not a hex byte")
    return value


def _answer(response: Any) -> Any:
    """A positive response's decoded data (None only when a request suppresses it)."""
    assert response is not None
    return response.service_data


def _in_session(client: Client, sessions: frozenset[int], args: argparse.Namespace) -> None:
    """Enter the session a service needs (the extended one) unless ``--unlock`` did."""
    if SESSIONS["default"] not in sessions and args.unlock is None:
        client.change_session(
            SESSIONS["extended"] if SESSIONS["extended"] in sessions else min(sessions)
        )


# -- the actions: check their arguments, then return the requests -------------------------


def _read_dtc(description: DiagDescription, args: argparse.Namespace) -> Request:
    def request(client: Client) -> Result:
        found = _answer(client.get_dtc_by_status_mask(args.mask)).dtcs
        records = []
        for dtc in found:
            record = display.dtc_record(description, dtc.id, dtc.status.get_byte_as_int())
            if args.snapshot:
                reply = _answer(client.get_dtc_snapshot_by_dtc_number(dtc.id, 0xFF)).dtcs
                record["snapshot"] = [
                    {
                        "record": s.record_number,
                        **display.did_record(description.dids[s.did], s.data),
                    }
                    for s in (reply[0].snapshots if reply else [])
                    if s.did in description.dids
                ]
            if args.extended:
                reply = _answer(client.get_dtc_extended_data_by_dtc_number(dtc.id, 0xFF)).dtcs
                record["extended"] = [
                    display.extended_record(e.record_number, e.raw_data)
                    for e in (reply[0].extended_data if reply else [])
                ]
            records.append(record)
        lines = [f"{len(records)} DTC(s) with status mask 0x{args.mask:02X}"]
        for record in records:
            lines += display.format_dtc(record)
        return lines, {"mask": f"{args.mask:02X}", "dtcs": records}

    return request


def _clear_dtc(description: DiagDescription, args: argparse.Namespace) -> Request:
    group = display.parse_dtc(args.group)

    def request(client: Client) -> Result:
        client.clear_dtc(group)
        what = "all DTCs" if group == 0xFFFFFF else j2012(group)
        return [f"cleared {what}"], {"group": f"{group:06X}"}

    return request


def _read_did(description: DiagDescription, args: argparse.Namespace) -> Request:
    dids = [display.find_did(description, text) for text in args.dids]

    def request(client: Client) -> Result:
        records = []
        size = description.max_dids_per_request
        for start in range(0, len(dids), size):
            chunk = dids[start : start + size]
            values = _answer(client.read_data_by_identifier([d.ident for d in chunk])).values
            records += [display.did_record(d, values[d.ident]) for d in chunk]
        width = max(len(r["name"]) for r in records)
        lines = [f"{len(records)} DID(s)"]
        lines += [f"{r['did']}  {r['name']:<{width}}  {r['text']}" for r in records]
        return lines, {"dids": records}

    return request


def _write_did(description: DiagDescription, args: argparse.Namespace) -> Request:
    did = display.find_did(description, args.did)
    value = display.parse_value(did, args.value)

    def request(client: Client) -> Result:
        _in_session(client, did.write_sessions, args)
        client.write_data_by_identifier(did.ident, value)
        record = display.did_record(did, value)
        return [f"wrote {record['did']} {did.name} = {record['text']}"], record

    return request


def _reset(description: DiagDescription, args: argparse.Namespace) -> Request:
    def request(client: Client) -> Result:
        client.ecu_reset(RESETS[args.kind])
        return [f"{args.kind} reset accepted"], {"reset": args.kind}

    return request


def _session(description: DiagDescription, args: argparse.Namespace) -> Request:
    def request(client: Client) -> Result:
        if args.session == "programming":  # ECUs enter it from the extended session only
            client.change_session(SESSIONS["extended"])
        data = _answer(client.change_session(SESSIONS[args.session]))
        p2, p2_star = (
            round(t * 1e3) if t is not None else None
            for t in (data.p2_server_max, data.p2_star_server_max)
        )
        line = f"{args.session} session (P2 {p2} ms, P2* {p2_star} ms)"
        return [line], {"session": args.session, "p2_ms": p2, "p2_star_ms": p2_star}

    return request


def _unlock(description: DiagDescription, args: argparse.Namespace) -> Request:
    def request(client: Client) -> Result:
        if args.unlock != args.level:
            client.change_session(SESSIONS["extended"])
            client.unlock_security_access(args.level)
        return [f"security level {args.level} unlocked (extended session)"], {"level": args.level}

    return request


def _routine(description: DiagDescription, args: argparse.Namespace) -> Request:
    ident, name = display.find_routine(description, args.routine)
    data = display.parse_hex_data(args.data, "data") if args.data else None
    known = description.routines.get(ident)

    def request(client: Client) -> Result:
        if known is not None:
            _in_session(client, known.sessions, args)
        reply = _answer(client.routine_control(ident, ROUTINE_CONTROLS[args.control], data))
        status = reply.routine_status_record.hex()
        line = f"routine {ident:04X} {name or '?'} {args.control}: status record {status or '-'}"
        return [line], {
            "routine": f"{ident:04X}",
            "name": name,
            "control": args.control,
            "status_record": status,
        }

    return request
