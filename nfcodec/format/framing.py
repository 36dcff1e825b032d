"""Framing of an .nfv file: the preamble, checksummed records and the footer.

Layout (SPEC.md, "File layout")::

    preamble   8-byte magic, u32 LE format version
    record*    b"NFRC", body length (LEB128 from version 3, u32 LE before), u32 LE CRC-32 of body, msgpack body
    footer     u64 LE offset of the index record, b"NFVINDEX"

The first record is the header, then one record per frame in frame order,
then the index. :mod:`.writer` writes records, :mod:`.reader` reads them.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import msgpack

from ..coding.leb128 import leb128, read_leb128
from ..errors import CorruptRecordError, StreamError
from .legacy import map_split
from .records import BFRAME_KIND, IFRAME_KIND, INDEX_KIND, PFRAME_KIND, BFrame, Header, IFrame, Index, PFrame
from .versions import features, written_version

MAGIC = b"\x89NFV\r\n\x1a\n"
PREAMBLE = struct.Struct("<8sI")
RECORD_SYNC = b"NFRC"
#: Version 1 and 2 record heads: sync, u32 length, u32 CRC-32.
RECORD_HEAD = struct.Struct("<4sII")
CRC = struct.Struct("<I")
#: Longest record head from version 3: sync, a LEB128 length of up to 4 bytes, CRC-32.
MAX_HEAD = len(RECORD_SYNC) + 4 + CRC.size
FOOTER_MAGIC = b"NFVINDEX"
FOOTER = struct.Struct("<Q8s")
#: Largest record body a reader accepts, whatever the length field says (4 LEB128 bytes hold less).
MAX_RECORD_BYTES = (1 << 28) - 1

FrameRecord = IFrame | PFrame  #: a BFrame is a PFrame


def pack_record(body: Any) -> bytes:
    """Frame one msgpack body as a record: sync, LEB128 length, CRC-32, body."""
    payload = msgpack.packb(body, use_bin_type=True)
    if len(payload) > MAX_RECORD_BYTES:
        raise StreamError(f"record of {len(payload)} bytes exceeds the cap of {MAX_RECORD_BYTES}")
    return RECORD_SYNC + leb128(len(payload)) + CRC.pack(zlib.crc32(payload)) + payload


def parse_head(head: bytes, version: int) -> tuple[int, int, int] | None:
    """(body length, CRC, head size) of the record head at the start of ``head``;
    None when ``head`` ends first. Raises :class:`CorruptRecordError` for a bad
    sync or length field (the caller adds where)."""
    if features(version).head == "u32":
        if len(head) < RECORD_HEAD.size:
            return None
        sync, length, crc = RECORD_HEAD.unpack_from(head)
        size = RECORD_HEAD.size
    else:
        if len(head) < len(RECORD_SYNC) + 1 + CRC.size:
            return None
        sync = head[: len(RECORD_SYNC)]
        try:
            length, end = read_leb128(head[: MAX_HEAD - CRC.size], len(RECORD_SYNC), 4, "length")
        except CorruptRecordError:
            if len(head) < MAX_HEAD and all(b & 0x80 for b in head[len(RECORD_SYNC):]):
                return None  # the length field itself is cut short
            raise CorruptRecordError("expected a length of at most 4 LEB128 bytes") from None
        if len(head) < end + CRC.size:
            return None
        crc, size = CRC.unpack_from(head, end)[0], end + CRC.size
    if sync != RECORD_SYNC:
        raise CorruptRecordError(f"expected record sync {RECORD_SYNC!r}")
    if length > MAX_RECORD_BYTES:
        raise CorruptRecordError(f"length {length} exceeds {MAX_RECORD_BYTES}")
    return length, crc, size


def head_size(version: int) -> int:
    """Bytes a reader asks for to hold any record head of format ``version``."""
    return RECORD_HEAD.size if features(version).head == "u32" else MAX_HEAD


def as_stored(record: FrameRecord, header: Header) -> FrameRecord:
    """``record`` exactly as a reader of a stream with ``header`` decodes it
    (quantised and rounded as its coding stores it), without writing it."""
    return stored_with_size(record, header)[0]


def stored_with_size(record: FrameRecord, header: Header) -> tuple[FrameRecord, int]:
    """:func:`as_stored` of ``record``, and the bytes its record takes in the stream (its head included)."""
    body = record.to_body(header)
    stored = type(record).from_body(body, header, f"frame {record.frame} as stored", written_version(header))
    return stored, len(pack_record(body))


def unpack_body(payload: bytes, where: str) -> Any:
    """Decode a msgpack body with plain types only (no extension hooks)."""
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        raise CorruptRecordError(f"{where}: body is not valid msgpack ({exc.__class__.__name__})") from None


def record_kind(body: Any, version: int) -> Any:
    """The kind a decoded body says it is: "iframe", "pframe", "bframe" (from version 13), "index",
    or what else it holds."""
    if features(version).body == "array":
        kind = body[0] if isinstance(body, list) and body else None
        kinds = {IFRAME_KIND: IFrame.type, PFRAME_KIND: PFrame.type, INDEX_KIND: Index.type}
        if features(version).bframes:
            kinds[BFRAME_KIND] = BFrame.type
        return kinds.get(kind, kind) if type(kind) is int else kind
    return body.get("type") if isinstance(body, dict) else None


def split_body(body: Any, version: int) -> tuple[int, int]:
    """(scale bytes, payload bytes) of a frame body: of an array body the priors and the coded
    data (a P-frame's peak and the rest of its data where its decay codes are coded; an I-frame's
    context model counts with its priors); of a map body the tensors' ``scale`` and ``data`` bins."""
    row = features(version)
    if row.body == "map":
        return map_split(body)
    if (row.modelled_grids and isinstance(body, list) and len(body) == 5 and body[0] == 0
            and all(isinstance(b, bytes) for b in body[2:])):
        return len(body[2]) + len(body[4]), len(body[3])
    coded_length = 6 if row.bframes and isinstance(body, list) and body and body[0] == BFRAME_KIND else 5
    if row.decay_codes and isinstance(body, list) and len(body) == coded_length and isinstance(body[-1], bytes):
        peak = next((k + 1 for k, byte in enumerate(body[-1]) if byte < 0x80), len(body[-1]))
        return peak, len(body[-1]) - peak
    coded = isinstance(body, list) and len(body) in (4, 6) and all(isinstance(b, bytes) for b in body[-2:])
    return (len(body[-2]), len(body[-1])) if coded else (0, 0)
