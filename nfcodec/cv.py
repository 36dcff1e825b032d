"""OpenCV's ``VideoCapture``, for .nfv streams: BGR frames, exact seeking.

    >>> import cv2
    >>> from nfcodec.cv import VideoCapture
    >>> cap = VideoCapture("clip.nfv")
    >>> cap.set(cv2.CAP_PROP_POS_FRAMES, 10)   # exact: the next read is frame 10
    >>> ok, frame = cap.read()                  # (H, W, 3) uint8 BGR

OpenCV cannot load a codec from Python, so this class answers the calls of
``cv2.VideoCapture`` by name, with the properties and return values OpenCV's
FFmpeg backend gives for a video file (the tests hold the two side by side):
``CAP_PROP_POS_FRAMES`` is the number of the next frame ``read`` returns,
``CAP_PROP_POS_MSEC`` the time of the last frame read. Setting
``CAP_PROP_FRAME_WIDTH`` / ``HEIGHT`` renders the fields at that size, which
a file capture in OpenCV refuses. A stream that cannot be opened leaves
``isOpened()`` False with a warning, as OpenCV does; :attr:`error` says why.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any

import cv2
import numpy as np

from .decoder import Stream
from .errors import CorruptRecordError, MediaError, NfcodecError

__all__ = ["FOURCC", "VideoCapture"]

#: What ``get(cv2.CAP_PROP_FOURCC)`` answers: the four characters "NFV ".
FOURCC = float(cv2.VideoWriter.fourcc(*"NFV "))
#: OpenCV's answer for a property this capture does not have, or when closed.
_UNKNOWN = -1.0


class VideoCapture:
    """An .nfv stream read as ``cv2.VideoCapture`` reads a video file."""

    def __init__(self, filename: str | os.PathLike | None = None, apiPreference: int = cv2.CAP_ANY,  # noqa: N803
                 params: Any = None) -> None:
        self._stream: Stream | None = None
        self.error: str | None = None
        if filename is not None:
            self._open(filename, stacklevel=3)

    def open(self, filename: str | os.PathLike, apiPreference: int = cv2.CAP_ANY, params: Any = None) -> bool:  # noqa: N803
        """Open ``filename`` (closing what was open); False, with a warning, when it cannot be read."""
        return self._open(filename, stacklevel=3)

    def _open(self, filename: str | os.PathLike, stacklevel: int) -> bool:
        """Open ``filename``; on failure keep the reason in :attr:`error` and warn."""
        self.release()
        try:
            if not isinstance(filename, (str, os.PathLike)):
                raise MediaError(f"{filename!r}: nfcodec.cv reads .nfv files by name; cameras are OpenCV's")
            self._stream = Stream(filename, device="auto")
        except NfcodecError as exc:
            self.error = str(exc)
            warnings.warn(f"nfcodec.cv.VideoCapture: {exc}", RuntimeWarning, stacklevel=stacklevel)
            return False
        self.error = None
        self._next = 0
        self._ended = False  # a grab ran past the last frame: OpenCV then reports time 0
        self._grabbed: int | None = None
        self._retrieved: tuple[int, np.ndarray] | None = None
        self._size = (self._stream.width, self._stream.height)
        return True

    def isOpened(self) -> bool:  # noqa: N802
        """Whether a stream is open."""
        return self._stream is not None

    def release(self) -> None:
        """Close the stream; later reads fail and ``get`` answers -1, as in OpenCV."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def getBackendName(self) -> str:  # noqa: N802
        """What OpenCV calls the backend: here, nfcodec."""
        return "NFCODEC"

    # -- frames ------------------------------------------------------------

    def grab(self) -> bool:
        """Step to the next frame without rendering it; False past the last."""
        if self._stream is None or self._next >= len(self._stream):
            self._grabbed = None
            self._ended = self._stream is not None
            return False
        self._ended = False
        self._grabbed = self._next
        self._next += 1
        return True

    def retrieve(self, image: np.ndarray | None = None, flag: int = 0) -> tuple[bool, np.ndarray | None]:
        """The grabbed frame as (H, W, 3) uint8 BGR; ``(False, None)`` when none was
        grabbed, or its record is damaged (:attr:`error` says how)."""
        if self._stream is None or self._grabbed is None:
            return False, None
        if self._retrieved is None or self._retrieved[0] != self._grabbed:
            try:
                rgb = self._stream.frame(self._grabbed, self._size)
            except CorruptRecordError as exc:
                self.error = str(exc)
                return False, None
            self._retrieved = (self._grabbed, np.ascontiguousarray(rgb[:, :, ::-1]))
        frame = self._retrieved[1]
        if image is not None and image.shape == frame.shape and image.dtype == frame.dtype:
            image[...] = frame
            return True, image
        return True, frame.copy()

    def read(self, image: np.ndarray | None = None) -> tuple[bool, np.ndarray | None]:
        """``grab()`` then ``retrieve()``: the next frame, or ``(False, None)`` at the end."""
        if not self.grab():
            return False, None
        return self.retrieve(image)

    # -- properties ----------------------------------------------------------

    def get(self, prop_id: int) -> float:
        """A property as OpenCV answers it for a file (-1 for one it does not have)."""
        stream = self._stream
        if stream is None:
            return _UNKNOWN
        fps = float(stream.fps)
        count = len(stream)
        answers = {
            cv2.CAP_PROP_FRAME_COUNT: float(count),
            cv2.CAP_PROP_FPS: fps,
            cv2.CAP_PROP_FRAME_WIDTH: float(self._size[0]),
            cv2.CAP_PROP_FRAME_HEIGHT: float(self._size[1]),
            cv2.CAP_PROP_POS_FRAMES: float(self._next),
            cv2.CAP_PROP_POS_MSEC: 0.0 if self._ended else max(self._next - 1, 0) * 1000.0 / fps,
            cv2.CAP_PROP_POS_AVI_RATIO: self._next / count if count else 0.0,
            cv2.CAP_PROP_FOURCC: FOURCC,
        }
        return answers.get(prop_id, _UNKNOWN)

    def set(self, prop_id: int, value: float) -> bool:
        """Seek (``POS_FRAMES``, ``POS_MSEC``, ``POS_AVI_RATIO``) or change the render
        size (``FRAME_WIDTH`` / ``FRAME_HEIGHT``); False for anything else."""
        stream = self._stream
        if stream is None or not math.isfinite(value):
            return False
        count = len(stream)
        if prop_id == cv2.CAP_PROP_POS_FRAMES:
            frame = round(value)
        elif prop_id == cv2.CAP_PROP_POS_MSEC:
            frame = round(value * float(stream.fps) / 1000.0)
        elif prop_id == cv2.CAP_PROP_POS_AVI_RATIO:
            frame = round(value * count)
        elif prop_id in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return self._resize(prop_id, round(value))
        else:
            return False
        self._next = min(max(frame, 0), count)
        self._grabbed = None
        self._ended = False
        return True

    def _resize(self, prop_id: int, pixels: int) -> bool:
        """Render at ``pixels`` wide or high (by ``prop_id``) from now on."""
        width, height = self._size
        size = (pixels, height) if prop_id == cv2.CAP_PROP_FRAME_WIDTH else (width, pixels)
        if not 0 < pixels <= 1 << 15:
            return False
        self._size = size
        return True

    def __enter__(self) -> VideoCapture:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()
