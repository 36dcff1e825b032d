"""Writing an .nfv stream: the header, then each frame's record as it is encoded, then the index."""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import BinaryIO

from ..errors import StreamError
from .framing import FOOTER, FOOTER_MAGIC, MAGIC, PREAMBLE, FrameRecord, pack_record
from .records import Header, Index, IndexEntry
from .versions import WRITTEN_VERSIONS, written_version


def _writable(header: Header) -> int:
    """The version a stream of ``header`` is written in; ValueError for one this writer does not write."""
    version = written_version(header)
    if version not in WRITTEN_VERSIONS:
        raise ValueError(f"this writer writes versions {' and '.join(map(str, WRITTEN_VERSIONS))} only; "
                         f"a header of version {version} (a coding, no step codes, or none for a residual) is read, "
                         "not written")
    return version


class StreamWriter:
    """Writes an .nfv stream progressively: each record is flushed when written.

    ``file`` is any binary file object, seekable or not; ``close()`` writes
    the index and footer (it does not close ``file``). With ``durable`` each
    record is also fsynced, so it survives a power cut, not only a crash.
    """

    def __init__(self, file: BinaryIO, header: Header, *, durable: bool = False) -> None:
        self._file = file
        self._durable = durable
        self.header = header
        self.entries: list[IndexEntry] = []
        self._offset = 0
        self.version = _writable(header)
        self._write(PREAMBLE.pack(MAGIC, self.version))
        self._write(pack_record(header.to_body()))

    @classmethod
    def continuing(cls, file: BinaryIO, header: Header, entries: Iterable[IndexEntry], *, durable: bool = False) -> StreamWriter:
        """A writer that appends to a partial stream already in ``file``.

        ``file`` must hold the header and the records of ``entries`` (at least
        one) and nothing after them; writing goes on at its current end.
        """
        writer = cls.__new__(cls)
        writer._file, writer._durable, writer.header = file, durable, header
        writer.version = _writable(header)
        writer.entries = list(entries)
        if not writer.entries:
            raise StreamError("a continued stream needs at least one frame already written")
        last = writer.entries[-1]
        writer._offset = last.offset + last.size
        return writer

    @property
    def size(self) -> int:
        """Bytes of the stream written so far."""
        return self._offset

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._file.flush()
        if self._durable:
            os.fsync(self._file.fileno())
        self._offset += len(data)

    def write_frame(self, record: FrameRecord) -> tuple[IndexEntry, FrameRecord]:
        """Append the next frame's record, stored with the header's coding.

        Returns its index entry and the record exactly as a reader will
        decode it (quantised values included), for the encoder's next reference.
        """
        expected = len(self.entries)
        if record.frame != expected:
            raise StreamError(f"frames must be written in order: expected frame {expected}, got {record.frame}")
        body = record.to_body(self.header)
        decoded = type(record).from_body(body, self.header, f"frame {record.frame} as written", self.version)
        data = pack_record(body)
        entry = IndexEntry.of(record, self._offset, len(data))
        self._write(data)
        self.entries.append(entry)
        return entry, decoded

    def close(self) -> None:
        """Write the index record and the footer that points at it."""
        offset = self._offset
        index = pack_record(Index(self.entries).to_body(self.version))
        self._write(index + FOOTER.pack(offset, FOOTER_MAGIC))
