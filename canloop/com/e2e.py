"""End-to-end protection: CRC-8 SAE J1850 over Data ID + payload, 4-bit alive counter.

Written by hand (ten lines) rather than pulling in a CRC package: the layout — which bytes,
the Data ID in front, the CRC byte left out — is ours to define anyway, and the table
version is as fast as any pure-Python library. Documented in the DBC's bus comment.
"""

from __future__ import annotations

import functools
from enum import Enum

_POLY = 0x1D


def _table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _table()


def crc8_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, final XOR 0xFF (check value 0x4B)."""
    table = CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def message_crc(frame_id: int, payload: bytes | bytearray, crc_byte: int) -> int:
    """The CRC of one frame: Data ID (ID as 2 bytes LE), then payload without the CRC byte."""
    # The Data ID part is the same for every frame of an ID: start from its register.
    return crc8_j1850(payload[:crc_byte] + payload[crc_byte + 1 :], _data_id_crc(frame_id))


@functools.lru_cache(maxsize=4096)
def _data_id_crc(frame_id: int) -> int:
    """The CRC register after the two Data ID bytes (before the final XOR)."""
    return crc8_j1850(frame_id.to_bytes(2, "little")) ^ 0xFF


class CounterStatus(Enum):
    INITIAL = "initial"  # first frame since start or since a timeout
    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"  # accepted, but frames were lost in between
    REPEATED = "repeated"  # same counter again: stuck sender or replayed frame
    WRONG_SEQUENCE = "wrong_sequence"  # jumped too far

    @property
    def accepted(self) -> bool:
        return self in (CounterStatus.INITIAL, CounterStatus.OK, CounterStatus.OK_SOME_LOST)


def check_counter(previous: int | None, current: int, modulo: int, max_delta: int) -> CounterStatus:
    """AUTOSAR E2E profile 1 style alive-counter check."""
    if previous is None:
        return CounterStatus.INITIAL
    delta = (current - previous) % modulo
    if delta == 0:
        return CounterStatus.REPEATED
    if delta == 1:
        return CounterStatus.OK
    if delta <= max_delta:
        return CounterStatus.OK_SOME_LOST
    return CounterStatus.WRONG_SEQUENCE
