"""Reading an .nfv stream: preamble, header, the index or a scan of the records, and frame records.

Layout (SPEC.md, "File layout")::

    preamble   8-byte magic, u32 LE format version
    record*    b"NFRC", body length (LEB128 from version 3, u32 LE before), u32 LE CRC-32 of body, msgpack body
    footer     u64 LE offset of the index record, b"NFVINDEX"

The first record is the header, then one record per frame in frame order,
then the index. A stream that is still being written (or whose writer died)
has no index and no footer; the reader then scans the records front to back,
stepping over damaged records by searching for the next intact one.
"""

from __future__ import annotations

import collections
import zlib
from typing import Any, BinaryIO

from ..errors import CorruptRecordError, NotAStreamError, StreamError, TruncatedStreamError, UnsupportedVersionError
from .framing import (
    FOOTER,
    FOOTER_MAGIC,
    MAGIC,
    PREAMBLE,
    RECORD_SYNC,
    FrameRecord,
    head_size,
    parse_head,
    record_kind,
    split_body,
    unpack_body,
)
from .records import MAX_BFRAME_DISTANCE, BFrame, Header, IFrame, Index, IndexEntry, PFrame
from .sources import CHUNK, FileSource, GrowingSource, PipeSource, is_seekable
from .versions import READABLE_VERSIONS, features

#: Index kind of a frame whose record was lost to damage (never written to a stream).
DAMAGED = "damaged"
#: Bytes (heads and claimed bodies) one reader may checksum while resynchronising, over all resyncs.
RESYNC_BUDGET = 1 << 30


class StreamReader:
    """Reads the header, the index (or a scan of the records) and frame records.

    ``file`` is a binary file object. A seekable one is read through its
    index when it has a usable one, else scanned front to back at once; a
    non-seekable one (pipe, socket) is scanned lazily, record by record, as
    frames are asked for. With ``follow`` the file is one an encoder may still
    be writing: reads wait for its bytes while the writer lives.

    ``entries`` holds one entry per frame found so far; frames lost to damage
    have kind :data:`DAMAGED` and their reason in ``damage``. ``complete``
    tells whether the stream's index has been reached.
    """

    def __init__(self, file: BinaryIO, name: str, *, follow: bool = False) -> None:
        self.name = name
        seekable = is_seekable(file)
        if follow and not seekable:
            raise StreamError(f"{name}: only a file can be followed, not a pipe")
        self._source = GrowingSource(file) if follow else FileSource(file) if seekable else PipeSource(file, name)
        self.seekable = seekable
        self.entries: list[IndexEntry] = []
        self.damage: dict[int, str] = {}
        self.complete = False
        self.ended = False
        #: Why the index was not used, or where reading stopped early; None when all is well.
        self.note: str | None = None
        #: The records scanned last, which a non-seekable stream can still give: as many as a
        #: B-frame's later reference lies ahead of it, and one more.
        self._recent: collections.OrderedDict[int, FrameRecord] = collections.OrderedDict()
        self._resync_budget = RESYNC_BUDGET
        self._read_preamble()
        body, self._scan_offset = self._read_record(PREAMBLE.size, "header")
        self._records_start = self._scan_offset
        self.header = Header.from_body(body, self._where(PREAMBLE.size, "header"), self.version)
        if isinstance(self._source, FileSource):
            self._load_index()
            while self.scan_next():
                pass

    @property
    def size(self) -> int:
        """Bytes of the stream seen so far (the whole file, for a file)."""
        return self._source.size

    def _add_note(self, text: str) -> None:
        self.note = text if self.note is None else f"{self.note}; {text}"

    def _where(self, offset: int, what: str) -> str:
        return f"{self.name}: {what} at byte {offset}"

    def _read_preamble(self) -> None:
        data = self._source.read(0, PREAMBLE.size)
        if not data or not (data.startswith(MAGIC) or MAGIC.startswith(data)):
            raise NotAStreamError(f"{self.name}: not an .nfv stream (bad magic bytes)")
        if len(data) < PREAMBLE.size:
            raise TruncatedStreamError(f"{self.name}: stream ends inside its preamble")
        version = PREAMBLE.unpack(data)[1]
        self.version = version
        if version not in READABLE_VERSIONS:
            raise UnsupportedVersionError(
                f"{self.name}: format version {version}, this decoder reads versions {', '.join(map(str, READABLE_VERSIONS))}"
            )

    def _read_record(self, offset: int, what: str) -> tuple[Any, int]:
        """Read, check and decode the record at ``offset``; return (body, end offset)."""
        payload, head = self._read_payload(offset, what)
        return unpack_body(payload, self._where(offset, what)), offset + head + len(payload)

    def _read_payload(self, offset: int, what: str) -> tuple[bytes, int]:
        """The checked body bytes of the record at ``offset``, and the size of its head.

        The length field is checked against the cap and the bytes present
        before the body is read, and the CRC before it is returned.
        """
        head = self._source.read(offset, head_size(self.version))
        try:
            parsed = parse_head(head, self.version)
        except CorruptRecordError as exc:
            raise CorruptRecordError(f"{self._where(offset, what)}: {exc}") from None
        if parsed is None:
            raise TruncatedStreamError(f"{self._where(offset, what)}: the stream ends inside the record head")
        length, crc, size = parsed
        payload = self._source.read(offset + size, length)
        if len(payload) < length:
            raise TruncatedStreamError(
                f"{self._where(offset, what)}: needs {length} body bytes, the stream has {len(payload)}"
            )
        if zlib.crc32(payload) != crc:
            raise CorruptRecordError(f"{self._where(offset, what)}: checksum mismatch")
        return payload, size

    def _load_index(self) -> None:
        """Take the entries from the index the footer points at, when it is intact."""
        size = self._source.size
        if size < self._scan_offset + FOOTER.size:
            return
        offset, magic = FOOTER.unpack(self._source.read(size - FOOTER.size, FOOTER.size))
        if magic != FOOTER_MAGIC:
            return
        try:
            if not self._scan_offset <= offset < size - FOOTER.size:
                raise CorruptRecordError(f"{self.name}: footer points at byte {offset}, outside the records")
            body, end = self._read_record(offset, "index")
            if end != size - FOOTER.size:
                raise CorruptRecordError(f"{self._where(offset, 'index')}: index does not end at the footer")
            entries = Index.from_body(body, self._where(offset, "index"), self.version, self._records_start).entries
            listed_end = entries[-1].offset + entries[-1].size if entries else self._records_start
            if features(self.version).index in ("sizes", "folded") and listed_end != offset:
                raise CorruptRecordError(f"{self._where(offset, 'index')}: its records end at byte {listed_end}, "
                                         f"not where the index starts")
            for entry in entries:
                if not (self._scan_offset <= entry.offset and entry.offset + entry.size <= offset):
                    raise CorruptRecordError(f"{self._where(offset, 'index')}: frame {entry.frame} lies outside the records")
        except StreamError as exc:
            self._add_note(f"index unusable, frames found by scanning ({exc})")
            return
        self.entries, self.complete, self.ended = entries, True, True

    # -- scanning ------------------------------------------------------------

    def ensure(self, frame: int) -> bool:
        """Scan until ``frame`` is known; False when the stream ends before it."""
        while len(self.entries) <= frame and self.scan_next():
            pass
        return len(self.entries) > frame

    def scan_next(self) -> bool:
        """Find the next frame record; False when no more frames will come.

        A record that is cut short, fails its checksum or does not parse is
        stepped over: the scan goes on at the next intact record, and the
        frames before it that were not found (their records damaged or
        missing) are entered as :data:`DAMAGED`.
        """
        damaged_from: int | None = None
        reason = ""
        while not self.ended:
            offset = self._scan_offset
            frame = len(self.entries)
            try:
                body, end = self._read_record(offset, f"frame {frame}")
            except StreamError as exc:
                resumed = self._resync(offset + 1)
                if resumed is None:
                    self.ended = True
                    if damaged_from is not None or not isinstance(exc, TruncatedStreamError):
                        self._add_note(f"reading stopped at damage: {reason or exc}")
                    return False
                damaged_from = offset if damaged_from is None else damaged_from
                reason = reason or str(exc)
                self._scan_offset = resumed
                continue
            self._scan_offset = end
            self._source.forget(end)
            if Index.is_index(body, self.version):
                self._enter_unlisted(body, offset, damaged_from, reason)
                self.complete = self.ended = True
                return False
            try:
                record = self._parse(body, offset, None)
                self._place(record, offset, end, damaged_from, reason)
            except CorruptRecordError as exc:
                damaged_from = offset if damaged_from is None else damaged_from
                reason = reason or str(exc)
                continue
            return True
        return False

    def _place(self, record: FrameRecord, offset: int, end: int, damaged_from: int | None, reason: str) -> None:
        """Enter ``record`` after the frames between the last one found and it,
        whose records were damaged or are missing (SPEC.md, section 6).

        Frame numbers never go back, and frame n starts at byte 32 n (8 n from
        version 3) or later (:data:`MIN_FRAME_RECORD`), so hostile frame numbers
        cannot make the entries outgrow the bytes read; a record breaking either
        rule is damaged.
        """
        frame = len(self.entries)
        spacing = features(self.version).min_frame_record
        if record.frame < frame:
            raise CorruptRecordError(
                f"{self._where(offset, 'record')}: says frame {record.frame}, expected frame {frame} or later"
            )
        if record.frame > offset // spacing:
            raise CorruptRecordError(
                f"{self._where(offset, 'record')}: says frame {record.frame}, but at most "
                f"{offset // spacing} frames fit before byte {offset}"
            )
        after = f"frame {frame - 1}" if frame else "the header"
        missing = f"frame {record.frame} follows {after} at byte {offset}"
        self._enter_lost(record.frame, damaged_from, offset, reason, missing)
        self.entries.append(IndexEntry.of(record, offset, end - offset))
        self._recent[record.frame] = record
        if len(self._recent) > MAX_BFRAME_DISTANCE + 1:
            self._recent.popitem(last=False)

    def _enter_lost(self, stop: int, damaged_from: int | None, offset: int, reason: str, missing: str) -> None:
        """Enter the frames before ``stop`` not yet found as :data:`DAMAGED`: lost in
        the damaged run from ``damaged_from`` to ``offset`` (for ``reason``), or, with
        no damaged run, missing from the file (as ``missing`` tells)."""
        start = offset if damaged_from is None else damaged_from
        for lost in range(len(self.entries), stop):
            self.entries.append(IndexEntry(lost, start, DAMAGED, None, offset - start))
            self.damage[lost] = (f"{self.name}: frame {lost} is missing: {missing}" if damaged_from is None
                                 else f"{self.name}: frame {lost} is damaged ({reason})")

    def _enter_unlisted(self, body: Any, offset: int, damaged_from: int | None, reason: str) -> None:
        """At the index the scan found, enter the frames it did not find as damaged.

        The index says how many frames there are when it parses and agrees
        with the frames found (kind, reference and size); else a damaged run
        before it held, as far as can be told, one frame: the last one.
        So a damaged or missing last frame is reported, not silently dropped.
        """
        found = self.entries
        try:
            listed = Index.from_body(body, self._where(offset, "index"), self.version, self._records_start).entries
        except CorruptRecordError:
            listed = None
        agrees = (
            listed is not None
            and len(found) <= len(listed) <= offset // features(self.version).min_frame_record + 1
            and all(e.kind == DAMAGED or (e.kind, e.ref, e.forward, e.size) == (i.kind, i.ref, i.forward, i.size)
                    for e, i in zip(found, listed))
        )
        if agrees and listed is not None:
            stop = len(listed)
        else:
            stop = len(found) + (damaged_from is not None)
        missing = f"the index at byte {offset} lists {stop} frames, the scan found {len(found)}"
        self._enter_lost(stop, damaged_from, offset, reason, missing)

    def _resync(self, start: int) -> int | None:
        """Offset of the first intact record at or after ``start``; None if there is none."""
        position = start
        while self._resync_budget > 0:
            data = self._source.read(position, CHUNK)
            found = data.find(RECORD_SYNC)
            if found < 0:
                if len(data) < CHUNK:
                    return None
                position += len(data) - len(RECORD_SYNC) + 1
                self._source.forget(position)
                continue
            candidate = position + found
            if self._intact(candidate):
                return candidate
            position = candidate + 1
        self._add_note("gave up searching for intact records after damage (search budget spent)")
        return None

    def _intact(self, offset: int) -> bool:
        """Whether a record with a valid length and checksum starts at ``offset``."""
        try:
            parsed = parse_head(self._source.read(offset, head_size(self.version)), self.version)
        except CorruptRecordError:
            return False
        if parsed is None:
            return False
        length, crc, size = parsed
        self._resync_budget -= length + size
        payload = self._source.read(offset + size, length)
        return len(payload) == length and zlib.crc32(payload) == crc

    def record_bytes(self, frame: int) -> dict[str, int]:
        """Where frame ``frame``'s record bytes go: framing (the record head), metadata,
        scales (quantisation steps and priors, or scale tables) and payload (tensor data)."""
        offset = self.entries[frame].offset
        payload, head = self._read_payload(offset, f"frame {frame}")
        scales, data = split_body(unpack_body(payload, self._where(offset, f"frame {frame}")), self.version)
        return {"framing": head, "metadata": len(payload) - scales - data, "scales": scales, "payload": data}

    # -- frames ----------------------------------------------------------------

    def _parse(self, body: Any, offset: int, frame: int | None) -> FrameRecord:
        where = self._where(offset, f"frame {frame}" if frame is not None else "frame record")
        kind = record_kind(body, self.version)
        if kind == IFrame.type:
            record: FrameRecord = IFrame.from_body(body, self.header, where, self.version)
        elif kind in (PFrame.type, BFrame.type):
            record = (PFrame if kind == PFrame.type else BFrame).from_body(body, self.header, where, self.version)
        else:
            raise CorruptRecordError(f"{where}: expected an iframe, pframe or bframe record, got {kind!r}")
        if frame is not None and record.frame != frame:
            raise CorruptRecordError(f"{where}: record says frame {record.frame}")
        return record

    def read_frame(self, frame: int) -> FrameRecord:
        """Read and validate the record of ``frame`` (0-based).

        Raises :class:`CorruptRecordError` for a damaged frame, and remembers
        it; on a non-seekable stream only the frames scanned last can be read (:attr:`_recent`).
        A record the index places inside the file that cannot be read whole
        (its length field damaged) is damaged too, not a truncated stream.
        """
        if frame in self.damage:
            raise CorruptRecordError(self.damage[frame])
        if frame in self._recent:
            return self._recent[frame]
        if not self.seekable:
            raise StreamError(
                f"{self.name}: frame {frame} has gone by in this non-seekable stream; "
                "read it front to back, or open a file to seek"
            )
        entry = self.entries[frame]
        try:
            body, end = self._read_record(entry.offset, f"frame {frame}")
            record = self._parse(body, entry.offset, frame)
            found = IndexEntry.of(record, entry.offset, end - entry.offset)
            if (found.kind, found.ref, found.forward, found.size) != (entry.kind, entry.ref, entry.forward, entry.size):
                raise CorruptRecordError(f"{self._where(entry.offset, f'frame {frame}')}: record disagrees with the index")
        except StreamError as exc:
            self.damage[frame] = str(exc)
            if isinstance(exc, CorruptRecordError):
                raise
            raise CorruptRecordError(str(exc)) from None
        return record
