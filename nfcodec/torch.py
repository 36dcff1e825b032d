"""torchcodec's decoder, for .nfv streams: uint8 tensors, exact seeking, batches.

    >>> from nfcodec.torch import VideoDecoder
    >>> decoder = VideoDecoder("clip.nfv")             # NCHW uint8, like torchcodec
    >>> decoder[0].shape, decoder.metadata.average_fps
    >>> batch = decoder.get_frames_at([0, 10, 20])      # FrameBatch: data, pts_seconds, duration_seconds

:class:`VideoDecoder` answers torchcodec's ``VideoDecoder`` calls by name, so
code written for torchcodec, its samplers included, reads .nfv streams
unchanged. Frame k is played from k / fps for 1 / fps seconds; every frame
is exact (a field is rendered, nothing is approximated), and ``size``
renders at any resolution while decoding. A batch renders each distinct
frame once, in stream order, so frames on one chain share the weights
accumulated for the frame before them.
"""

from __future__ import annotations

import dataclasses
import io
import math
import numbers
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, BinaryIO, overload

import torch

from .decoder import Stream
from .errors import FrameNotFoundError, SettingsError

__all__ = ["DIMENSION_ORDERS", "Frame", "FrameBatch", "VideoDecoder", "VideoStreamMetadata"]

#: The layouts of ``data``: channels first (torchvision's) or last (numpy's).
DIMENSION_ORDERS = ("NCHW", "NHWC")
#: Frames of slack when converting seconds to frame numbers, for rounding in k / fps.
_TOLERANCE = 1e-9


@dataclass
class Frame:
    """One frame: ``data`` (C, H, W) or (H, W, C) uint8, and when it is played."""

    data: torch.Tensor
    pts_seconds: float
    duration_seconds: float

    def __iter__(self) -> Iterator[Any]:
        return (getattr(self, field.name) for field in dataclasses.fields(self))


@dataclass
class FrameBatch:
    """Frames stacked along the first axis of ``data``, with one pts and duration each."""

    data: torch.Tensor
    pts_seconds: torch.Tensor
    duration_seconds: torch.Tensor

    def __iter__(self) -> Iterator[Any]:
        return (getattr(self, field.name) for field in dataclasses.fields(self))

    def __len__(self) -> int:
        return len(self.data)

    @overload
    def __getitem__(self, key: int) -> Frame: ...

    @overload
    def __getitem__(self, key: slice) -> FrameBatch: ...

    def __getitem__(self, key: int | slice) -> Frame | FrameBatch:
        """Frame ``key`` of the batch, or the frames of a slice as a batch."""
        if isinstance(key, numbers.Integral):
            return Frame(self.data[key], float(self.pts_seconds[key]), float(self.duration_seconds[key]))
        return FrameBatch(self.data[key], self.pts_seconds[key], self.duration_seconds[key])


@dataclass(frozen=True)
class VideoStreamMetadata:
    """torchcodec's stream metadata fields, read from the stream's header and index
    (which are exact: header and content agree)."""

    num_frames: int
    average_fps: float
    width: int
    height: int
    duration_seconds: float
    begin_stream_seconds: float
    end_stream_seconds: float
    bit_rate: float
    key_frame_indices: tuple[int, ...]
    codec: str = "nfv"
    stream_index: int = 0

    @property
    def num_frames_from_header(self) -> int:
        return self.num_frames

    @property
    def num_frames_from_content(self) -> int:
        return self.num_frames

    @property
    def average_fps_from_header(self) -> float:
        return self.average_fps

    @property
    def duration_seconds_from_header(self) -> float:
        return self.duration_seconds

    @property
    def begin_stream_seconds_from_content(self) -> float:
        return self.begin_stream_seconds

    @property
    def end_stream_seconds_from_content(self) -> float:
        return self.end_stream_seconds


class VideoDecoder:
    """An .nfv stream read as torchcodec reads a video.

    ``source`` is a path, the stream's bytes (``bytes`` or a uint8 tensor) or
    a binary file object (one that cannot seek is read whole first).
    ``dimension_order`` is ``"NCHW"`` or ``"NHWC"``; ``device`` is where the
    fields are rendered and the tensors live (``"cuda"`` renders on the GPU);
    ``size`` = (width, height) renders every frame at that size instead of
    the stream's. Indices may be negative, counting from the end.
    """

    def __init__(self, source: str | os.PathLike | bytes | torch.Tensor | BinaryIO, *, dimension_order: str = "NCHW",
                 device: str | torch.device = "cpu", size: tuple[int, int] | None = None) -> None:
        if dimension_order not in DIMENSION_ORDERS:
            raise SettingsError(f"dimension_order must be one of {', '.join(DIMENSION_ORDERS)}, got {dimension_order!r}")
        self._device = torch.device(device)
        self._stream = Stream(_readable(source), device="cuda" if self._device.type == "cuda" else "cpu")
        width, height = self._stream.render_size(size)
        self._size = size
        self._channels_first = dimension_order == "NCHW"
        self._fps = Fraction(self._stream.fps)
        self._num_frames = len(self._stream)
        self.metadata = VideoStreamMetadata(
            num_frames=self._num_frames,
            average_fps=float(self._fps),
            width=width,
            height=height,
            duration_seconds=self._num_frames / float(self._fps),
            begin_stream_seconds=0.0,
            end_stream_seconds=self._num_frames / float(self._fps),
            bit_rate=self._stream.size_bytes * 8 * float(self._fps) / max(self._num_frames, 1),
            key_frame_indices=tuple(self._stream.keyframes),
        )

    @property
    def stream(self) -> Stream:
        """The :class:`nfcodec.Stream` underneath (its fields, header and damage report)."""
        return self._stream

    def __len__(self) -> int:
        return self._num_frames

    def __getitem__(self, key: numbers.Integral | slice) -> torch.Tensor:
        """Frame ``key`` as a tensor, or the frames of a slice stacked."""
        if isinstance(key, numbers.Integral) and not isinstance(key, bool):
            return self._render([self._index(key)])[0]
        if isinstance(key, slice):
            return self._render(list(range(*key.indices(self._num_frames))))
        raise TypeError(f"Unsupported key type: {type(key)}. Supported types are int and slice.")

    def _get_key_frame_indices(self) -> list[int]:
        """torchcodec's (private) name for :attr:`VideoStreamMetadata.key_frame_indices`."""
        return list(self.metadata.key_frame_indices)

    # -- by index ------------------------------------------------------------

    def get_frame_at(self, index: int) -> Frame:
        """Frame ``index`` with its pts and duration."""
        return self.get_frames_at([index])[0]

    def get_frames_at(self, indices: Sequence[int] | torch.Tensor) -> FrameBatch:
        """The frames at ``indices``, in the order asked, repeats allowed."""
        return self._batch([self._index(k) for k in _as_list(indices)])

    def get_frames_in_range(self, start: int, stop: int, step: int = 1) -> FrameBatch:
        """Frames ``start`` to ``stop`` (excluded) every ``step``, with slice semantics."""
        if step <= 0:
            raise SettingsError(f"Invalid step: {step}. It must be strictly positive.")
        return self._batch(list(range(*slice(start, stop, step).indices(self._num_frames))))

    # -- by time ---------------------------------------------------------------

    def get_frame_played_at(self, seconds: float) -> Frame:
        """The frame on screen at ``seconds``."""
        return self.get_frames_played_at([seconds])[0]

    def get_frames_played_at(self, seconds: Sequence[float] | torch.Tensor) -> FrameBatch:
        """The frames on screen at each of ``seconds``."""
        return self._batch([self._played_at(t) for t in _as_list(seconds)])

    def get_frames_played_in_range(self, start_seconds: float, stop_seconds: float,
                                   fps: float | None = None) -> FrameBatch:
        """Frames on screen during [start_seconds, stop_seconds); with ``fps``, the
        frames on screen at that rate's ticks from ``start_seconds`` instead."""
        end = self.metadata.end_stream_seconds
        if not start_seconds <= stop_seconds:
            raise SettingsError(f"Invalid start seconds: {start_seconds}. It must be less than or equal to stop seconds "
                                f"({stop_seconds}).")
        if start_seconds == stop_seconds == end:  # an empty range at the end, as of an empty stream
            return self._batch([])
        if not 0 <= start_seconds < end:
            raise SettingsError(f"Invalid start seconds: {start_seconds}. It must be greater than or equal to 0.0 "
                                f"and less than {end}.")
        if not stop_seconds <= end:
            raise SettingsError(f"Invalid stop seconds: {stop_seconds}. It must be less than or equal to {end}.")
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise SettingsError(f"Invalid fps: {fps}. It must be a positive number.")
        if fps is not None:
            ticks = math.ceil((stop_seconds - start_seconds) * fps - 1e-9)
            return self._batch([self._played_at(start_seconds + i / fps) for i in range(ticks)])
        first = _frame_at(start_seconds, self.metadata.average_fps)
        last = math.ceil(stop_seconds * self.metadata.average_fps - _TOLERANCE) if stop_seconds > start_seconds else first
        return self._batch(list(range(first, min(last, self._num_frames))))

    def get_all_frames(self, fps: float | None = None) -> FrameBatch:
        """Every frame (or, with ``fps``, every tick of that rate)."""
        return self.get_frames_played_in_range(0.0, self.metadata.end_stream_seconds, fps)

    # -- rendering -------------------------------------------------------------

    def _index(self, k: Any) -> int:
        """Frame ``k`` as a number from 0: a :class:`FrameNotFoundError` (an ``IndexError``) outside."""
        return self._stream.frame_number(k)

    def _played_at(self, seconds: float) -> int:
        """The number of the frame on screen at ``seconds``."""
        end = self.metadata.end_stream_seconds
        if not 0 <= seconds < end:
            raise FrameNotFoundError(f"Invalid pts in seconds: {seconds}. It must be greater than or equal to 0.0 "
                                     f"and less than {end}.")
        return min(_frame_at(seconds, self.metadata.average_fps), self._num_frames - 1)

    def _render(self, indices: list[int]) -> torch.Tensor:
        """Frames ``indices`` stacked, each distinct frame rendered once, in stream order."""
        rendered = {k: self._stream.frame_tensor(k, self._size).to(self._device) for k in sorted(set(indices))}
        width, height = self.metadata.width, self.metadata.height
        data = torch.stack([rendered[k] for k in indices]) if indices else \
            torch.empty(0, height, width, 3, dtype=torch.uint8, device=self._device)
        return data.permute(0, 3, 1, 2) if self._channels_first else data

    def _batch(self, indices: list[int]) -> FrameBatch:
        """A :class:`FrameBatch` of frames ``indices``, with their times."""
        period = 1 / float(self._fps)
        pts = torch.tensor([k / float(self._fps) for k in indices], dtype=torch.float64)
        return FrameBatch(self._render(indices), pts, torch.full((len(indices),), period, dtype=torch.float64))

    def close(self) -> None:
        """Close the stream file (if this decoder opened it)."""
        self._stream.close()

    def __enter__(self) -> VideoDecoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        m = self.metadata
        return f"<nfcodec.torch.VideoDecoder {self._stream.name!r} {m.num_frames} frames {m.width}x{m.height}>"


def _readable(source: Any) -> Any:
    """A path or a seekable binary file for :class:`~nfcodec.Stream`."""
    if isinstance(source, torch.Tensor):
        return io.BytesIO(source.detach().cpu().contiguous().numpy().tobytes())
    if isinstance(source, (bytes, bytearray, memoryview)):
        return io.BytesIO(bytes(source))
    if hasattr(source, "read") and not (hasattr(source, "seekable") and source.seekable()):
        return io.BytesIO(source.read())
    return source


def _frame_at(seconds: float, fps: float) -> int:
    """The frame on screen at ``seconds``; a pts computed as k / fps lands on frame k."""
    return math.floor(seconds * fps + _TOLERANCE)


def _as_list(values: Sequence[Any] | torch.Tensor) -> list[Any]:
    """Indices or times given as a list, a tuple or a tensor, as a list."""
    return values.tolist() if isinstance(values, torch.Tensor) else list(values)
