"""The UDS server's rules that need exact bytes or exact times: ISO 14229-1's check order,
functional addressing, the S3 timeout, ResponsePending and the security delay, and 10 000
seeded fuzzed requests per ECU (what udsoncan's client would never send)."""

from __future__ import annotations

import itertools
import random

import pytest

from canloop.diag import description as diag_description
from canloop.diag import security
from canloop.diag.fault_memory import FaultMemory
from canloop.diag.uds_server import SILENT_WHEN_FUNCTIONAL, UdsServer

ECUS = ("MAB", "EPC", "PLANT")


def server_for(ecu: str = "MAB", seed: int = 0) -> UdsServer:
    from canloop.diag.uds_server import EcuAccess

    rng = random.Random(seed)
    description = diag_description.load(ecu)
    calibration = {d.calibration: d.minimum or 1.0 for d in description.dids.values()
                   if d.calibration}  # fmt: skip
    access = EcuAccess(
        calibration=calibration,  # type: ignore[arg-type]
        seed=lambda: bytes(rng.randrange(1, 256) for _ in range(4)),
    )
    return UdsServer(description, FaultMemory(description.dtcs, description.fault_memory), access)


def nrc(server: UdsServer, request: bytes, now: float = 0.0, **kw: bool) -> int | None:
    replies = server.handle(request, now, **kw)
    if not replies:
        return None
    assert replies[-1][0] == 0x7F and replies[-1][1] == request[0], replies
    return replies[-1][2]


@pytest.mark.parametrize(
    ("request_bytes", "expected"),
    [
        (b"\x28\x05", 0x7F),  # not in session is checked before the sub-function and length
        (b"\x10", 0x13),  # too short for a sub-function
        (b"\x10\x05", 0x12),  # sub-function not supported, before the length check
        (b"\x10\x03\x00", 0x13),  # sub-function fine, then the whole length
        (b"\x11\x03", 0x7E),  # soft reset exists, not in the default session
        (b"\x27\x01", 0x7F),  # SecurityAccess: no session for it yet
        (b"\x22\xf1", 0x13),  # half a DID
        (b"\x14\xff\xff", 0x13),
        (b"\x19\x02", 0x13),
        (b"\x3e\x00\x00", 0x13),
        (b"\x23\x00", 0x11),
    ],
)
def test_checks_run_in_the_standards_order(request_bytes: bytes, expected: int) -> None:
    assert nrc(server_for(), request_bytes) == expected


def test_functional_requests_suppress_the_nrcs_the_standard_names() -> None:
    server = server_for()
    assert nrc(server, b"\x23\x00", functional=True) is None  # 0x11: silent
    assert nrc(server, b"\x10\x05", functional=True) is None  # 0x12: silent
    assert nrc(server, b"\x22\x12\x34", functional=True) is None  # 0x31: silent
    assert nrc(server, b"\x28\x00\x01", functional=True) is None  # 0x7F: silent
    assert nrc(server, b"\x10", functional=True) == 0x13  # others are answered
    assert nrc(server, b"\x10\x02", functional=True) == 0x22
    assert server.handle(b"\x3e\x80", 0.0, functional=True) == []  # suppressed positive
    assert server.handle(b"\x3e\x00", 0.0, functional=True) == [b"\x7e\x00"]


def test_s3_returns_to_the_default_session_and_tester_present_holds_it() -> None:
    server = server_for()
    s3 = server.description.s3_s
    server.handle(b"\x10\x03", 0.0)
    server.handle(b"\x28\x01\x01", 0.1)  # communication: rx only
    for t in (1.0, 1.0 + 0.9 * s3, 1.0 + 1.8 * s3):
        assert server.handle(b"\x3e\x80", t) == []  # held by TesterPresent
        server.poll(t + 0.99 * s3)
        assert server.session == 0x03
    last = 1.0 + 1.8 * s3
    assert server.next_poll() == pytest.approx(last + s3)
    server.poll(last + s3)
    assert server.session == 0x01 and server.tx_enabled  # S3 ended it, and its effects


def test_response_pending_repeats_within_p2_star_and_blocks_other_requests() -> None:
    server = server_for()
    server.handle(b"\x10\x03", 0.0)
    level = server.description.security[1]
    seed = server.handle(b"\x27\x01", 0.0)[0][2:]
    assert server.handle(b"\x27\x02" + security.key_for(level.secret, 1, seed), 0.0) == [
        b"\x67\x02"
    ]
    routine = server.description.routines[0x0202]
    p2_star = server.description.p2_star_s
    # Stretch the routine past P2*: the server must say 0x78 again before P2* runs out.
    long = type(routine)(routine.ident, routine.name, 2.5 * p2_star, routine.sessions, 1)
    server.description.routines[0x0202] = long  # type: ignore[index]
    assert server.handle(b"\x31\x01\x02\x02", 10.0) == [b"\x7f\x31\x78"]
    assert nrc(server, b"\x22\xf1\x90", 10.1) == 0x21  # busy
    sent = [10.0]
    t = 10.0
    while t < 10.0 + 3 * p2_star:
        t += 0.01
        for reply in server.poll(t):
            sent.append(t)
            if reply != b"\x7f\x31\x78":
                assert reply[:4] == b"\x71\x01\x02\x02"
                assert t == pytest.approx(10.0 + long.duration_s, abs=0.011)
    gaps = [b - a for a, b in itertools.pairwise(sent)]
    assert len(sent) == 5 and max(gaps) < p2_star  # 0x78 at 0, 0.8, 1.6, 2.4 P2*; done at 2.5
    assert server.session == 0x03  # busy time does not count towards S3


def test_security_delay_expires() -> None:
    server = server_for()
    server.handle(b"\x10\x03", 0.0)
    spec = server.description.security[1]
    for attempt in range(spec.max_attempts):
        server.handle(b"\x27\x01", 1.0)
        code = nrc(server, b"\x27\x02\x00\x00\x00\x00", 1.0)
        assert code == (0x36 if attempt == spec.max_attempts - 1 else 0x35)
    assert nrc(server, b"\x27\x01", 1.0 + spec.delay_s - 0.01) == 0x37
    assert server.handle(b"\x27\x01", 1.0 + spec.delay_s)[0][:2] == b"\x67\x01"


def _valid(request: bytes, reply: bytes) -> bool:
    if reply[0] == 0x7F:
        return len(reply) == 3 and reply[1] == request[0] and 0x10 <= reply[2] <= 0x93
    return reply[0] == request[0] + 0x40


@pytest.mark.parametrize("ecu", ECUS)
def test_ten_thousand_fuzzed_requests_get_a_valid_answer_or_the_required_silence(ecu: str) -> None:
    rng = random.Random(f"uds-fuzz-{ecu}")
    server = server_for(ecu, seed=1)
    known = sorted(server.SERVICES)
    answered = silent = 0
    t = 0.0
    for _ in range(10_000):
        t += rng.uniform(0.0, 0.5)
        sid = rng.choice(known) if rng.random() < 0.8 else rng.randrange(256)
        body = bytes(rng.randrange(256) for _ in range(rng.choice((0, 1, 1, 2, 3, 5, 8, 20))))
        if rng.random() < 0.2 and body:  # often a sub-function the server has
            subs = server.subfunctions.get(sid)
            if subs:
                body = bytes([rng.choice(sorted(subs))]) + body[1:]
        request = bytes([sid]) + body
        functional = rng.random() < 0.2
        replies = server.handle(request, t, functional=functional) + server.poll(t + 1.0)
        if not replies:
            silent += 1
            suppress = len(request) > 1 and request[1] & 0x80
            assert functional or suppress, request.hex()
        for reply in replies:
            answered += 1
            assert _valid(request, reply), (request.hex(), reply.hex())
            if functional and reply[0] == 0x7F:
                assert reply[2] not in SILENT_WHEN_FUNCTIONAL
    print(f"{ecu}: 10000 fuzzed requests, {answered} answers, {silent} silent")
    assert answered > 5000


def test_the_calibration_block_is_isotps_largest_message_both_ways() -> None:
    """The MAB's 4092-byte block: its write and its reply are 4095 bytes each; written only in
    the extended session behind security, with exactly its length; read back as written.
    Two of it in one read would not fit one ISO-TP message: responseTooLong (0x14)."""
    server = server_for()
    block = server.description.did_named("calibration_block")
    ident = block.ident.to_bytes(2, "big")
    erased = server.handle(b"\x22" + ident, 0.0)[0]
    assert erased == b"\x62" + ident + b"\xff" * block.codec.size and len(erased) == 4095
    data = random.Random(16).randbytes(block.codec.size)
    assert nrc(server, b"\x2e" + ident + data) == 0x7F  # not in the default session
    server.handle(b"\x10\x03", 0.0)
    assert nrc(server, b"\x2e" + ident + data) == 0x33  # locked
    seed = server.handle(b"\x27\x01", 0.0)[0][2:]
    key = security.key_for(server.description.security[1].secret, 1, seed)
    assert server.handle(b"\x27\x02" + key, 0.0) == [b"\x67\x02"]
    assert nrc(server, b"\x2e" + ident + data[:-1]) == 0x13  # one byte short
    assert server.handle(b"\x2e" + ident + data, 0.0) == [b"\x6e" + ident]
    assert server.handle(b"\x22" + ident, 0.0) == [b"\x62" + ident + data]
    assert nrc(server, b"\x22" + ident + ident) == 0x14
