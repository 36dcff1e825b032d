"""Framing of an .nfv file: preamble, checksummed records, index and footer.

Layout (SPEC.md, "File layout")::

    preamble   8-byte magic, u32 LE format version
    record*    b"NFRC", u32 LE body length, u32 LE CRC-32 of body, msgpack body
    footer     u64 LE offset of the index record, b"NFVINDEX"

The first record is the header, then one record per frame in frame order,
then the index. A stream that is still being written (or whose writer died)
has no index and no footer; the reader then scans the records front to back.
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import Any, BinaryIO

import msgpack

from ..errors import (
    CorruptRecordError,
    NotAStreamError,
    StreamError,
    TruncatedStreamError,
    UnsupportedVersionError,
)
from .records import Header, IFrame, Index, IndexEntry, PFrame

MAGIC = b"\x89NFV\r\n\x1a\n"
VERSION = 1
PREAMBLE = struct.Struct("<8sI")
RECORD_SYNC = b"NFRC"
RECORD_HEAD = struct.Struct("<4sII")
FOOTER_MAGIC = b"NFVINDEX"
FOOTER = struct.Struct("<Q8s")
#: Largest record body a reader accepts, whatever the length field says.
MAX_RECORD_BYTES = 1 << 28

FrameRecord = IFrame | PFrame


def pack_record(body: dict[str, Any]) -> bytes:
    """Frame one msgpack body as a record: sync, length, CRC-32, body."""
    payload = msgpack.packb(body, use_bin_type=True)
    if len(payload) > MAX_RECORD_BYTES:
        raise StreamError(f"record of {len(payload)} bytes exceeds the cap of {MAX_RECORD_BYTES}")
    return RECORD_HEAD.pack(RECORD_SYNC, len(payload), zlib.crc32(payload)) + payload


def unpack_body(payload: bytes, where: str) -> Any:
    """Decode a msgpack body with plain types only (no extension hooks)."""
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        raise CorruptRecordError(f"{where}: body is not valid msgpack ({exc.__class__.__name__})") from None


class StreamWriter:
    """Writes an .nfv stream progressively: each record is flushed when written.

    ``file`` is any binary file object, seekable or not; ``close()`` writes
    the index and footer (it does not close ``file``).
    """

    def __init__(self, file: BinaryIO, header: Header) -> None:
        self._file = file
        self.header = header
        self.entries: list[IndexEntry] = []
        self._offset = 0
        self._write(PREAMBLE.pack(MAGIC, VERSION))
        self._write(pack_record(header.to_body()))

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._file.flush()
        self._offset += len(data)

    def write_frame(self, record: FrameRecord) -> IndexEntry:
        """Append the next frame's record and return its index entry."""
        expected = len(self.entries)
        if record.frame != expected:
            raise StreamError(f"frames must be written in order: expected frame {expected}, got {record.frame}")
        data = pack_record(record.to_body(self.header.dtype))
        ref = record.ref if isinstance(record, PFrame) else None
        entry = IndexEntry(record.frame, self._offset, record.type, ref, len(data))
        self._write(data)
        self.entries.append(entry)
        return entry

    def close(self) -> None:
        """Write the index record and the footer that points at it."""
        offset = self._offset
        self._write(pack_record(Index(self.entries).to_body()))
        self._write(FOOTER.pack(offset, FOOTER_MAGIC))


class StreamReader:
    """Reads the header, the index (or a scan of the records) and frame records.

    ``file`` must be a seekable binary file object; ``name`` labels errors.
    ``complete`` tells whether the stream ended with an index and footer.
    """

    def __init__(self, file: BinaryIO, name: str) -> None:
        self._file = file
        self.name = name
        file.seek(0, io.SEEK_END)
        self.size = file.tell()
        self._read_preamble()
        body, self._frames_start = self._read_body(PREAMBLE.size)
        self.header = Header.from_body(body, self._where(PREAMBLE.size, "header"))
        index = self._read_index()
        self.complete = index is not None
        self.entries: list[IndexEntry] = index if index is not None else self._scan()

    def _where(self, offset: int, what: str) -> str:
        return f"{self.name}: {what} at byte {offset}"

    def _read_exact(self, offset: int, count: int, what: str) -> bytes:
        if offset + count > self.size:
            raise TruncatedStreamError(
                f"{self._where(offset, what)}: needs {count} bytes, the file has {max(self.size - offset, 0)}"
            )
        self._file.seek(offset)
        data = self._file.read(count)
        if len(data) != count:
            raise TruncatedStreamError(f"{self._where(offset, what)}: short read")
        return data

    def _read_preamble(self) -> None:
        if self.size < PREAMBLE.size:
            head = self._read_exact(0, min(self.size, len(MAGIC)), "magic")
            if not MAGIC.startswith(head) or not head:
                raise NotAStreamError(f"{self.name}: not an .nfv stream (bad magic bytes)")
            raise TruncatedStreamError(f"{self.name}: stream ends inside its preamble")
        magic, version = PREAMBLE.unpack(self._read_exact(0, PREAMBLE.size, "preamble"))
        if magic != MAGIC:
            raise NotAStreamError(f"{self.name}: not an .nfv stream (bad magic bytes)")
        if version != VERSION:
            raise UnsupportedVersionError(f"{self.name}: format version {version}, this decoder reads {VERSION}")

    def _read_body(self, offset: int, what: str = "record") -> tuple[Any, int]:
        """Read, check and decode the record at ``offset``; return (body, end offset)."""
        sync, length, crc = RECORD_HEAD.unpack(self._read_exact(offset, RECORD_HEAD.size, what))
        if sync != RECORD_SYNC:
            raise CorruptRecordError(f"{self._where(offset, what)}: expected record sync {RECORD_SYNC!r}")
        if length > MAX_RECORD_BYTES:
            raise CorruptRecordError(f"{self._where(offset, what)}: length {length} exceeds {MAX_RECORD_BYTES}")
        payload = self._read_exact(offset + RECORD_HEAD.size, length, what)
        if zlib.crc32(payload) != crc:
            raise CorruptRecordError(f"{self._where(offset, what)}: checksum mismatch")
        return unpack_body(payload, self._where(offset, what)), offset + RECORD_HEAD.size + length

    def _read_index(self) -> list[IndexEntry] | None:
        """Follow the footer to the index; ``None`` when the stream has no footer."""
        if self.size < self._frames_start + FOOTER.size:
            return None
        offset, magic = FOOTER.unpack(self._read_exact(self.size - FOOTER.size, FOOTER.size, "footer"))
        if magic != FOOTER_MAGIC:
            return None
        if not self._frames_start <= offset < self.size - FOOTER.size:
            raise CorruptRecordError(f"{self.name}: footer points at byte {offset}, outside the records")
        body, end = self._read_body(offset, "index")
        if end != self.size - FOOTER.size:
            raise CorruptRecordError(f"{self._where(offset, 'index')}: index does not end at the footer")
        entries = Index.from_body(body, self._where(offset, "index")).entries
        for entry in entries:
            if not (self._frames_start <= entry.offset and entry.offset + entry.size <= offset):
                raise CorruptRecordError(f"{self._where(offset, 'index')}: frame {entry.frame} lies outside the records")
        return entries

    def _scan(self) -> list[IndexEntry]:
        """Rebuild the index by reading every frame record front to back.

        Stops cleanly at the end of the file or at a record cut short by it,
        so a stream still being written yields the frames complete so far.
        """
        entries: list[IndexEntry] = []
        offset = self._frames_start
        while offset < self.size:
            try:
                body, end = self._read_body(offset, f"frame {len(entries)}")
            except TruncatedStreamError:
                break
            if isinstance(body, dict) and body.get("type") == Index.type:
                break
            record = self._parse(body, offset, len(entries))
            ref = record.ref if isinstance(record, PFrame) else None
            entries.append(IndexEntry(record.frame, offset, record.type, ref, end - offset))
            offset = end
        return entries

    def _parse(self, body: Any, offset: int, frame: int) -> FrameRecord:
        where = self._where(offset, f"frame {frame}")
        kind = body.get("type") if isinstance(body, dict) else None
        if kind == IFrame.type:
            record: FrameRecord = IFrame.from_body(body, self.header, where)
        elif kind == PFrame.type:
            record = PFrame.from_body(body, self.header, where)
        else:
            raise CorruptRecordError(f"{where}: expected an iframe or pframe record, got {kind!r}")
        if record.frame != frame:
            raise CorruptRecordError(f"{where}: record says frame {record.frame}")
        return record

    def read_frame(self, frame: int) -> FrameRecord:
        """Read and validate the record of ``frame`` (0-based)."""
        entry = self.entries[frame]
        body, end = self._read_body(entry.offset, f"frame {frame}")
        record = self._parse(body, entry.offset, frame)
        ref = record.ref if isinstance(record, PFrame) else None
        if record.type != entry.kind or ref != entry.ref or end - entry.offset != entry.size:
            raise CorruptRecordError(f"{self._where(entry.offset, f'frame {frame}')}: record disagrees with the index")
        return record
