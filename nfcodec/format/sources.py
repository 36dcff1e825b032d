"""Byte access to a stream, whatever holds it: a file, a pipe, or a file still growing.

Each source offers ``read(offset, count)``: up to ``count`` bytes from
``offset``, fewer only where the data ends and will not grow any more.
The reader above it never needs to know which kind it has.
"""

from __future__ import annotations

import io
import os
import time
from typing import BinaryIO

from ..errors import StreamError

try:
    import fcntl
except ImportError:  # Windows: no advisory locks; following falls back to a growth timeout
    fcntl = None  # type: ignore[assignment]

#: How much a non-seekable source reads from its file at a time.
CHUNK = 1 << 16


def is_seekable(file: BinaryIO) -> bool:
    """Whether ``file`` supports random access (pipes, sockets and stdin usually do not)."""
    try:
        return bool(file.seekable())
    except (AttributeError, OSError, ValueError):
        return False


class FileSource:
    """A seekable file whose length does not change while it is read."""

    def __init__(self, file: BinaryIO) -> None:
        self._file = file
        file.seek(0, io.SEEK_END)
        self.size = file.tell()

    def read(self, offset: int, count: int) -> bytes:
        if offset >= self.size or count <= 0:
            return b""
        self._file.seek(offset)
        return self._file.read(min(count, self.size - offset))

    def forget(self, offset: int) -> None:
        """Bytes before ``offset`` will not be read again (nothing to free here)."""


class PipeSource:
    """A non-seekable file, read front to back through a buffer.

    Only bytes at or after the last :meth:`forget` point can be read, so a
    reader holds on to nothing but the record it is working on.
    """

    def __init__(self, file: BinaryIO, name: str) -> None:
        self._file = file
        self._name = name
        self._buffer = bytearray()
        self._base = 0
        self._eof = False

    @property
    def size(self) -> int:
        """Bytes read from the pipe so far."""
        return self._base + len(self._buffer)

    def read(self, offset: int, count: int) -> bytes:
        if offset < self._base:
            raise StreamError(
                f"{self._name}: cannot go back to byte {offset} of a non-seekable stream "
                f"(it has been read up to byte {self._base}); open a file to seek"
            )
        while not self._eof and self.size < offset + count:
            chunk = self._file.read(max(CHUNK, offset + count - self.size))
            if not chunk:
                self._eof = True
            self._buffer += chunk
        start = offset - self._base
        return bytes(self._buffer[start : start + count])

    def forget(self, offset: int) -> None:
        drop = min(max(offset - self._base, 0), len(self._buffer))
        del self._buffer[:drop]
        self._base += drop


class GrowingSource:
    """A file that an encoder may still be appending to (``play --follow``).

    A read past the end waits for the bytes to land for as long as a writer
    holds the file's lock (see :func:`hold_writer_lock`); once no writer is
    left, the data is final. Without lock support (Windows) the data is taken
    as final after ``idle_timeout`` seconds without growth.
    """

    def __init__(self, file: BinaryIO, poll: float = 0.05, idle_timeout: float = 60.0) -> None:
        self._file = file
        self._poll = poll
        self._idle_timeout = idle_timeout

    @property
    def size(self) -> int:
        return os.fstat(self._file.fileno()).st_size

    def read(self, offset: int, count: int) -> bytes:
        idle_since = time.monotonic()
        last_size = -1
        while True:
            size = self.size
            if size >= offset + count or not self._writer_may_append(size, last_size, idle_since):
                self._file.seek(offset)
                return self._file.read(max(min(count, size - offset), 0))
            if size != last_size:
                last_size, idle_since = size, time.monotonic()
            time.sleep(self._poll)

    def _writer_may_append(self, size: int, last_size: int, idle_since: float) -> bool:
        if fcntl is None:
            return size != last_size or time.monotonic() - idle_since < self._idle_timeout
        if writer_active(self._file):
            return True
        # The writer may have finished between our size check and the lock check.
        return self.size != size

    def forget(self, offset: int) -> None:
        """Nothing to free: the file stays readable."""


def _try_lock(file: BinaryIO, kind: int) -> bool:
    try:
        fcntl.flock(file.fileno(), kind | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def partial_path(output: str) -> str:
    """Where an encoder writes the stream ``output`` until it finishes: ``output + ".part"``
    (SPEC.md, section 5). A finished stream only ever appears under its final name,
    by an atomic rename, so a crash never leaves a broken file there."""
    return output + ".part"


def hold_writer_lock(file: BinaryIO) -> bool:
    """Take the exclusive advisory lock that marks ``file`` as being written.

    Held until ``file`` is closed (or its process dies). Returns False when
    another process holds it; True when taken or when locks are unsupported.
    """
    return fcntl is None or _try_lock(file, fcntl.LOCK_EX)


def writer_active(file: BinaryIO) -> bool:
    """Whether some other open file holds the writer lock of ``file``.

    Works on the reader's own descriptor, so it keeps working after the
    writer renames the file to its final name.
    """
    if fcntl is None:
        return False
    if not _try_lock(file, fcntl.LOCK_SH):
        return True
    fcntl.flock(file.fileno(), fcntl.LOCK_UN)
    return False
