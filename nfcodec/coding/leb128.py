"""Unsigned LEB128 integers, the stream's variable-length lengths, peaks and index entries."""

from __future__ import annotations

from ..errors import CorruptRecordError
from .checks import expect


def leb128(value: int) -> bytes:
    """``value`` (>= 0) as unsigned LEB128: 7 bits a byte, low bits first, high bit set on all but the last."""
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)


def read_leb128(data: bytes, offset: int, limit: int, where: str) -> tuple[int, int]:
    """The unsigned LEB128 of at most ``limit`` bytes at ``offset``, and the offset after it."""
    value = 0
    for i in range(limit):
        expect(offset + i < len(data), where, "a LEB128 integer, found the end of the data")
        byte = data[offset + i]
        value |= (byte & 0x7F) << (7 * i)
        if not byte & 0x80:
            return value, offset + i + 1
    raise CorruptRecordError(f"{where}: expected a LEB128 integer of at most {limit} bytes")
