"""The decoder: rebuilds each frame's network from the stream and renders it.

The weights of frame k are its I-frame's weights plus, in chain order, the
update of every P-frame on the path from that I-frame to k (SPEC.md,
"Decoding"). Seeking to frame k reads and sums those factors; it renders
nothing but frame k. Front-to-back decoding takes the same sums one frame at
a time, so both give bit-identical frames.

A damaged frame fails alone with :class:`CorruptRecordError`, and so does
every frame whose chain passes through it, up to the next I-frame. Streams
read from a pipe, or followed while an encoder writes them, are read front to
back as their records arrive.
"""

from __future__ import annotations

import collections
import io
import math
import os
import time
from collections.abc import Callable, Iterator
from fractions import Fraction
from typing import Any, BinaryIO

import av
import numpy as np
import torch

from .errors import (
    CorruptRecordError,
    FrameNotFoundError,
    MediaError,
    MissingFileError,
    NfcodecError,
    NonFiniteWeightsError,
    SettingsError,
    StreamError,
)
from .field import Field, field_of, frame_extent, keep_freed_memory, rebuild, resolve_device
from .format import DAMAGED, BFrame, Header, IFrame, IndexEntry, StreamReader, parameter_count, partial_path
from .media import to_video_frame

#: How many decoded frames' weights a stream keeps: a B-frame's two references and the B-frame.
RECENT = 3


class _Damage(Exception):
    """Frame ``frame`` cannot be decoded, for ``error``: raised inside :meth:`Stream.weights`."""

    def __init__(self, frame: int, error: CorruptRecordError) -> None:
        super().__init__(frame, error)
        self.frame, self.error = frame, error


class Stream:
    """An open .nfv stream: a sequence of frames, each a neural field.

    Use it like a PyAV container: as a context manager, ``len(stream)``,
    iteration, ``stream[k]`` for random access (negative k counts from the end).
    Frames are (H, W, 3) uint8 RGB numpy arrays.

    ``source`` is a path or a binary file object; a non-seekable one (a pipe)
    is read front to back. With ``follow`` the file may still be growing: its
    frames are read as they land, and iteration ends when the encoder has
    finished it (or stopped). For such live streams ``len()`` counts the
    frames read so far. A followed path that does not exist yet is looked
    for, with its encoder's partial file (``NAME.part``), for ``wait`` seconds.
    """

    def __init__(self, source: str | os.PathLike | BinaryIO, device: str = "auto", *, follow: bool = False,
                 wait: float = 0.0) -> None:
        if isinstance(source, (str, os.PathLike)):
            self.name = _followed_path(os.fspath(source), wait) if follow else os.fspath(source)
            try:
                self._file: BinaryIO = io.open(self.name, "rb")
            except FileNotFoundError:
                raise MissingFileError(f"{self.name}: no such file") from None
            except IsADirectoryError:
                raise MissingFileError(f"{self.name}: is a directory, not a stream file") from None
            except OSError as exc:
                raise MediaError(f"{self.name}: cannot open ({exc.strerror})") from None
            self._owns_file = True
        else:
            self.name = getattr(source, "name", "<stream>")
            self._file = source
            self._owns_file = False
        try:
            self._reader = StreamReader(self._file, self.name, follow=follow)
        except BaseException:
            self.close()
            raise
        self.device = resolve_device(device)
        keep_freed_memory()
        self._keyframe_cache: tuple[int, list[torch.Tensor]] | None = None
        #: The weights of the frames decoded last, the latest last (:meth:`_remember`).
        self._recent: collections.OrderedDict[int, list[torch.Tensor]] = collections.OrderedDict()

    # -- what the stream is ------------------------------------------------

    @property
    def header(self) -> Header:
        """The stream's header record."""
        return self._reader.header

    @property
    def index(self) -> list[IndexEntry]:
        """One entry per frame: byte offset, size, kind and reference."""
        return list(self._reader.entries)

    @property
    def complete(self) -> bool:
        """Whether the stream ends with its index (False while still being written)."""
        return self._reader.complete

    @property
    def version(self) -> int:
        """The stream's format version (SPEC.md, section 8)."""
        return self._reader.version

    @property
    def damaged(self) -> dict[int, str]:
        """Frames found damaged so far, each with the reason (frames that only
        depend on a damaged one are not listed)."""
        return dict(self._reader.damage)

    @property
    def note(self) -> str | None:
        """Why the index was not used or reading stopped early, if it was."""
        return self._reader.note

    @property
    def width(self) -> int:
        return self.header.width

    @property
    def height(self) -> int:
        return self.header.height

    @property
    def fps(self) -> Fraction:
        """Frame rate as an exact fraction, like PyAV's ``average_rate``."""
        return Fraction(*self.header.fps)

    @property
    def mode(self) -> str:
        return self.header.mode

    @property
    def extent(self) -> tuple[float, float]:
        """Half-extent (x, y) of the frame in field coordinates."""
        return frame_extent(self.width, self.height)

    @property
    def duration(self) -> float:
        """Length in seconds."""
        return len(self) / float(self.fps)

    @property
    def keyframes(self) -> list[int]:
        """The I-frames' numbers, where decoding can start without earlier frames."""
        return [entry.frame for entry in self._reader.entries if entry.kind == IFrame.type]

    def is_keyframe(self, k: int) -> bool:
        """Whether frame ``k`` (read so far) is an I-frame."""
        return self._reader.entries[self.frame_number(k)].kind == IFrame.type

    @property
    def size_bytes(self) -> int:
        """Bytes of the whole stream file."""
        return self._reader.size

    def __len__(self) -> int:
        return len(self._reader.entries)

    def has_frame(self, k: int) -> bool:
        """Whether frame k (>= 0) exists; on a live stream, waits until it has
        arrived or the stream has ended."""
        return self._reader.ensure(k)

    def check(self) -> dict[int, str]:
        """Read and verify every frame record (checksums, shapes, values) without
        rendering; return the damaged frames with their reasons."""
        for k in self.frame_numbers():
            try:
                self._reader.read_frame(k)
            except CorruptRecordError:
                pass
        return self.damaged

    def __repr__(self) -> str:
        return (
            f"<nfcodec.Stream {self.name!r} {self.width}x{self.height} {len(self)} frames "
            f"at {float(self.fps):g} fps, {self.mode}>"
        )

    # -- networks ----------------------------------------------------------

    def frame_number(self, k: int) -> int:
        """Frame ``k`` as a number from 0 (negative counts from the end); one outside
        the stream is a :class:`FrameNotFoundError`, a non-integer a ``TypeError``."""
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool):
            raise TypeError(f"frame numbers are integers, got {type(k).__name__}")
        k = int(k)
        if k < 0:
            while self._reader.scan_next():
                pass
        elif self.has_frame(k):
            return k
        n = len(self)
        if not -n <= k < n:
            raise FrameNotFoundError(f"{self.name}: frame {k} out of range, the stream has {n} frames")
        return k % n

    def _keyframe(self, k: int) -> list[torch.Tensor]:
        """Weights of I-frame k; the last one read is kept, as most frames need it again."""
        if self._keyframe_cache is None or self._keyframe_cache[0] != k:
            self._keyframe_cache = (k, rebuild(self._reader.read_frame(k), None, self.device))
        return self._keyframe_cache[1]

    def weights(self, k: int) -> list[torch.Tensor]:
        """Layer weights of frame k, each (out, in + 1) with the bias last.

        Follows references back from k to the nearest frame whose weights are
        known (one of the last few decoded, when it is on k's chain, else the
        I-frame), then adds the updates forward in chain order; a B-frame's update
        is added to the blend of its two references (SPEC.md, section 4).
        """
        k = self.frame_number(k)
        try:
            weights = self._decoded(k)
        except _Damage as damage:
            if damage.frame == k:
                raise damage.error from None
            raise CorruptRecordError(f"{self.name}: frame {k} depends on damaged frame {damage.frame}: "
                                     f"{damage.error}") from None
        self._remember(k, weights)
        return weights

    def _remember(self, k: int, weights: list[torch.Tensor]) -> None:
        """Keep frame k's weights among the :data:`RECENT` last decoded."""
        self._recent[k] = weights
        self._recent.move_to_end(k)
        while len(self._recent) > RECENT:
            self._recent.popitem(last=False)

    def _decoded(self, k: int) -> list[torch.Tensor]:
        """The weights of frame k; a B-frame's references are decoded first (and kept)."""
        if k in self._recent:
            return self._recent[k]
        entry = self._entry(k)
        if entry.kind != BFrame.type:
            return self._chain(k)
        assert entry.ref is not None and entry.forward is not None, "a B-frame's entry has both references"
        references = []
        for ref in (entry.ref, entry.forward):
            if not self._reader.ensure(ref):
                raise _Damage(k, CorruptRecordError(f"{self.name}: frame {k} is a B-frame on frame {ref}, "
                                                    f"which the stream does not have"))
            if self._entry(ref).kind == BFrame.type:
                raise _Damage(k, CorruptRecordError(f"{self.name}: frame {k} refers to frame {ref}, "
                                                    f"expected an I- or P-frame, found a B-frame"))
            references.append(self._chain(ref))
            self._remember(ref, references[-1])
        return self._built(k, references[0], references[1])

    def _chain(self, k: int) -> list[torch.Tensor]:
        """The weights of I- or P-frame k: its chain of P-frames back to a known frame, added forward."""
        pending = [k]
        frame = k
        while True:
            entry = self._entry(frame)
            if entry.kind == BFrame.type:  # checked before the cache, which may hold the B-frame
                raise _Damage(pending[-2], CorruptRecordError(
                    f"{self.name}: frame {pending[-2]} refers to frame {frame}, expected an I- or P-frame, found a B-frame"))
            if frame in self._recent:
                weights = self._recent[frame]
                break
            if entry.kind == IFrame.type:
                try:
                    weights = self._keyframe(frame)
                except CorruptRecordError as exc:
                    raise _Damage(frame, exc) from None
                break
            assert entry.ref is not None, "only an I-frame's entry has no reference"
            frame = entry.ref
            pending.append(frame)
        for frame in reversed(pending[:-1]):
            weights = self._built(frame, weights)
        return weights

    def _entry(self, k: int) -> IndexEntry:
        """Frame k's index entry; a damaged frame's raises its reason."""
        entry = self._reader.entries[k]
        if entry.kind == DAMAGED:
            try:
                self._reader.read_frame(k)  # raises with the reason
            except CorruptRecordError as exc:
                raise _Damage(k, exc) from None
        return entry

    def _built(self, k: int, reference: list[torch.Tensor], forward: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """Frame k's record added to the weights of its reference (and of its later one, for a B-frame)."""
        try:
            record = self._reader.read_frame(k)
            try:
                return rebuild(record, reference, self.device, f"{self.name}: frame {k}", self._reader.header, forward)
            except NonFiniteWeightsError as exc:
                self._reader.damage[k] = str(exc)
                raise CorruptRecordError(str(exc)) from None
        except CorruptRecordError as exc:
            raise _Damage(k, exc) from None

    def field(self, k: int) -> Field:
        """Frame k as a neural field, to query at any (x, y); the frame spans
        ``stream.extent`` (its longer side [-1, 1])."""
        return field_of(self.header.architecture, self.weights(k), self.extent)

    # -- frames ------------------------------------------------------------

    def frame(self, k: int, size: tuple[int, int] | None = None) -> np.ndarray:
        """Frame k rendered at ``size`` = (width, height), by default the stream's."""
        return self.frame_tensor(k, size).cpu().numpy()

    def frame_tensor(self, k: int, size: tuple[int, int] | None = None) -> torch.Tensor:
        """:meth:`frame` as an (H, W, 3) uint8 tensor left on the stream's device
        (a GPU tensor when decoding on CUDA), for torch pipelines."""
        width, height = self.render_size(size)
        return self.field(k).render_tensor(width, height)

    def render_size(self, size: tuple[int, int] | None) -> tuple[int, int]:
        """The (width, height) frames render at for ``size``: the stream's when None;
        a size that is not two integers from 1 to 32768 is a :class:`SettingsError`."""
        if size is None:
            return self.width, self.height
        width, height = size
        if not (isinstance(width, int) and isinstance(height, int) and 0 < width <= 1 << 15 and 0 < height <= 1 << 15):
            raise SettingsError(f"size must be (width, height) of positive integers up to 32768, got {size!r}")
        return width, height

    def __getitem__(self, k: int) -> np.ndarray:
        return self.frame(k)

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.frames()

    def frames(
        self,
        size: tuple[int, int] | None = None,
        *,
        conceal: bool = False,
        on_damage: Callable[[int, CorruptRecordError], None] | None = None,
    ) -> Iterator[np.ndarray]:
        """Every frame front to back, rendered at ``size``.

        A damaged frame raises :class:`CorruptRecordError`, unless ``conceal``:
        then the last good frame (black before any) stands in for it, as a
        player shows it, and ``on_damage(k, error)`` hears of it. Whether frame
        k's own record is bad or it only depends on a damaged frame,
        :attr:`damaged` tells.
        """
        last = None
        for k in self.frame_numbers():
            try:
                last = self.frame(k, size)
            except CorruptRecordError as exc:
                if not conceal:
                    raise
                if on_damage is not None:
                    on_damage(k, exc)
                if last is None:
                    width, height = self.render_size(size)
                    last = np.zeros((height, width, 3), np.uint8)
            yield last

    def frame_numbers(self) -> Iterator[int]:
        """0, 1, 2, ... for as long as the stream has frames; on a live stream,
        waits for each to arrive."""
        k = 0
        while self.has_frame(k):
            yield k
            k += 1

    def av_frame(self, k: int, size: tuple[int, int] | None = None) -> av.VideoFrame:
        """Frame k as an ``av.VideoFrame`` (rgb24) with ``pts = k`` in a 1/fps time base."""
        return to_video_frame(self.frame(k, size), self.frame_number(k), self.fps)

    def av_frames(self, size: tuple[int, int] | None = None) -> Iterator[av.VideoFrame]:
        """Every frame front to back as ``av.VideoFrame``, for PyAV pipelines."""
        for k in self.frame_numbers():
            yield self.av_frame(k, size)

    # -- statistics ------------------------------------------------------------

    def describe(self) -> dict[str, Any]:
        """What ``nfcodec info`` reports: header, frames, bytes per record kind,
        bitrate, keyframes and damage, as plain JSON-ready values."""
        header = self.header
        records: dict[str, dict[str, int]] = {}
        for entry in self.index:
            kind = records.setdefault(entry.kind, {"count": 0, "bytes": 0})
            kind["count"] += 1
            kind["bytes"] += entry.size
            for part, size in self._record_bytes(entry).items():
                kind[part] = kind.get(part, 0) + size
        arch = header.architecture
        bitrate = self.size_bytes * 8 / self.duration if len(self) else math.nan
        return {
            "file": self.name,
            "format_version": self.version,
            "encoder": header.encoder,
            "complete": self.complete,
            "width": header.width,
            "height": header.height,
            "fps": f"{header.fps[0]}/{header.fps[1]}",
            "frames": len(self),
            "duration_s": round(self.duration, 6),
            "mode": header.mode,
            "rank": header.rank,
            "coding": f"entropy-coded (version {self.version})" if header.coding is None else header.coding.to_body(),
            "architecture": {**arch.to_body(), "parameters": parameter_count(arch, header.width, header.height)},
            "bytes": self.size_bytes,
            "records": records,
            "overhead_bytes": self.size_bytes - sum(kind["bytes"] for kind in records.values()),
            "bitrate_bps": round(bitrate, 1),
            "bits_per_pixel": round(self.size_bytes * 8 / max(len(self) * header.width * header.height, 1), 4),
            "keyframes": self.keyframes,
            "damaged_frames": sorted(self.damaged),
            "note": self.note,
        }

    def _record_bytes(self, entry: IndexEntry) -> dict[str, int]:
        """The byte split of ``entry``'s record; none for a damaged record, or on a pipe."""
        if entry.kind == DAMAGED or not self._reader.seekable:
            return {}
        try:
            return self._reader.record_bytes(entry.frame)
        except StreamError:
            return {}

    # -- lifetime ------------------------------------------------------------

    def close(self) -> None:
        """Close the file if this stream opened it."""
        if self._owns_file and not self._file.closed:
            self._file.close()

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open(source: str | os.PathLike | BinaryIO, device: str = "auto", *, follow: bool = False,  # noqa: A001
         wait: float = 0.0) -> Stream:
    """Open an .nfv stream from a path or a binary file object (seekable or not);
    ``follow`` reads a file that an encoder is still writing, waiting up to
    ``wait`` seconds for it to appear (see :class:`Stream`)."""
    return Stream(source, device, follow=follow, wait=wait)


def _followed_path(path: str, wait: float) -> str:
    """The file to follow for ``path``: the stream itself once finished, else its
    encoder's partial file; looked for until ``wait`` seconds have passed."""
    deadline = time.monotonic() + wait
    while True:
        for candidate in (path, partial_path(path)):
            if os.path.exists(candidate):
                return candidate
        if time.monotonic() >= deadline:
            within = f", and no encode of it appeared within {wait:g} s" if wait > 0 else ", nor its partial file"
            raise MissingFileError(f"{path}: no such file{within}")
        time.sleep(0.1)


def count_frames(path: str | os.PathLike) -> int:
    """How many complete frames the stream file at ``path`` holds (0 when none, or unreadable)."""
    try:
        with Stream(path, device="cpu") as stream:
            return len(stream)
    except NfcodecError:
        return 0
