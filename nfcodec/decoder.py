"""The decoder: rebuilds each frame's network from the stream and renders it.

The weights of frame k are its I-frame's weights plus, in chain order, the
update of every P-frame on the path from that I-frame to k (SPEC.md,
"Decoding"). Seeking to frame k reads and sums those factors; it renders
nothing but frame k. Front-to-back decoding takes the same sums one frame at
a time, so both give bit-identical frames.
"""

from __future__ import annotations

import io
import os
from fractions import Fraction
from typing import BinaryIO, Iterator

import av
import numpy as np
import torch

from .errors import FrameNotFoundError, MediaError, MissingFileError, SettingsError
from .field import LoRA, NeuralField, frame_extent, merge, resolve_device
from .format import Header, IFrame, IndexEntry, StreamReader
from .media import to_video_frame


class Stream:
    """An open .nfv stream: a sequence of frames, each a neural field.

    Use it like a PyAV container: as a context manager, ``len(stream)``,
    iteration, ``stream[k]`` for random access (negative k counts from the end).
    Frames are (H, W, 3) uint8 RGB numpy arrays.
    """

    def __init__(self, source: str | os.PathLike | BinaryIO, device: str = "auto") -> None:
        if isinstance(source, (str, os.PathLike)):
            self.name = os.fspath(source)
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
            self._reader = StreamReader(self._file, self.name)
        except BaseException:
            self.close()
            raise
        self.device = resolve_device(device)
        self._keyframes: dict[int, list[torch.Tensor]] = {}
        self._cached: tuple[int, list[torch.Tensor]] | None = None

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
    def size_bytes(self) -> int:
        """Bytes of the whole stream file."""
        return self._reader.size

    def __len__(self) -> int:
        return len(self._reader.entries)

    def __repr__(self) -> str:
        return (
            f"<nfcodec.Stream {self.name!r} {self.width}x{self.height} {len(self)} frames "
            f"at {float(self.fps):g} fps, {self.mode}>"
        )

    # -- networks ----------------------------------------------------------

    def _frame_number(self, k: int) -> int:
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool):
            raise TypeError(f"frame numbers are integers, got {type(k).__name__}")
        n = len(self)
        if not -n <= k < n:
            raise FrameNotFoundError(f"{self.name}: frame {k} out of range, the stream has {n} frames")
        return int(k) % n

    def _keyframe(self, k: int) -> list[torch.Tensor]:
        if k not in self._keyframes:
            record = self._reader.read_frame(k)
            self._keyframes[k] = [torch.from_numpy(w).to(self.device) for w in record.layers]
        return self._keyframes[k]

    def weights(self, k: int) -> list[torch.Tensor]:
        """Layer weights of frame k, each (out, in + 1) with the bias last.

        Follows references back from k to the nearest frame whose weights are
        known (the last frame decoded, when it is on k's chain, else the
        I-frame), then adds the updates forward in chain order (SPEC.md, section 4).
        """
        k = self._frame_number(k)
        entries = self._reader.entries
        pending = [k]
        while True:
            frame = pending[-1]
            if self._cached is not None and self._cached[0] == frame:
                weights = self._cached[1]
                break
            if entries[frame].kind == IFrame.type:
                weights = self._keyframe(frame)
                break
            pending.append(entries[frame].ref)
        for frame in reversed(pending[:-1]):
            record = self._reader.read_frame(frame)
            lora = LoRA(
                [torch.from_numpy(a).to(self.device) for a in record.lora_A],
                [torch.from_numpy(b).to(self.device) for b in record.lora_B],
                record.rank,
            )
            weights = merge(weights, lora, f"{self.name}: frame {frame}")
        self._cached = (k, weights)
        return weights

    def field(self, k: int) -> NeuralField:
        """Frame k as a neural field, to query at any (x, y); the frame spans
        ``stream.extent`` (its longer side [-1, 1])."""
        return NeuralField(self.header.architecture, self.weights(k), self.extent)

    # -- frames ------------------------------------------------------------

    def frame(self, k: int, size: tuple[int, int] | None = None) -> np.ndarray:
        """Frame k rendered at ``size`` = (width, height), by default the stream's."""
        width, height = self._size(size)
        return self.field(k).render(width, height)

    def _size(self, size: tuple[int, int] | None) -> tuple[int, int]:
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

    def frames(self, size: tuple[int, int] | None = None) -> Iterator[np.ndarray]:
        """Every frame front to back, rendered at ``size``."""
        for k in range(len(self)):
            yield self.frame(k, size)

    def av_frame(self, k: int, size: tuple[int, int] | None = None) -> av.VideoFrame:
        """Frame k as an ``av.VideoFrame`` (rgb24) with ``pts = k`` in a 1/fps time base."""
        return to_video_frame(self.frame(k, size), self._frame_number(k), self.fps)

    def av_frames(self, size: tuple[int, int] | None = None) -> Iterator[av.VideoFrame]:
        """Every frame front to back as ``av.VideoFrame``, for PyAV pipelines."""
        for k in range(len(self)):
            yield self.av_frame(k, size)

    # -- lifetime ------------------------------------------------------------

    def close(self) -> None:
        """Close the file if this stream opened it."""
        if self._owns_file and not self._file.closed:
            self._file.close()

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open(source: str | os.PathLike | BinaryIO, device: str = "auto") -> Stream:  # noqa: A001 - mirrors av.open
    """Open an .nfv stream from a path or a seekable binary file object."""
    return Stream(source, device)
