"""Media I/O: reading clips and writing video through PyAV, YUV4MPEG2 to pipes,
and an OpenCV window. Frames are (H, W, 3) uint8 RGB numpy arrays throughout.
"""

from __future__ import annotations

import errno
import os
import re
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from typing import BinaryIO, cast

import av
import numpy as np
from av.video.frame import PictureType

from .errors import MediaError, MissingFileError, SettingsError


@dataclass(frozen=True)
class ClipInfo:
    """What a source clip is: native size, frame rate and (estimated) frame count."""

    width: int
    height: int
    fps: Fraction
    frames: int | None


def parse_size(text: str) -> tuple[int | None, int | None]:
    """``"WxH"``, ``"Wx"`` / ``"W"`` (width only) or ``"xH"`` (height only)."""
    match = re.fullmatch(r"\s*(\d*)\s*(?:[xX]\s*(\d*))?\s*", text)
    if not match or not (match.group(1) or match.group(2)):
        raise SettingsError(f"size {text!r}: expected WxH, W or xH in pixels, e.g. 128x72")
    width = int(match.group(1)) if match.group(1) else None
    height = int(match.group(2)) if match.group(2) else None
    for value in (width, height):
        if value is not None and not 1 <= value <= 1 << 15:
            raise SettingsError(f"size {text!r}: each side must be between 1 and 32768 pixels")
    return width, height


def fit_size(native: tuple[int, int], wanted: tuple[int | None, int | None]) -> tuple[int, int]:
    """The output size for ``wanted``; a missing side keeps the native aspect ratio."""
    width, height = wanted
    if width is not None and height is not None:
        return width, height
    if width is not None:
        return width, max(1, round(native[1] * width / native[0]))
    if height is not None:
        return max(1, round(native[0] * height / native[1])), height
    return native


def parse_start(text: str) -> int | float:
    """A start point: ``"12"`` is frame 12, ``"1.5s"`` is 1.5 seconds in."""
    match = re.fullmatch(r"\s*(\d+)\s*|\s*(\d+(?:\.\d*)?|\.\d+)\s*s\s*", text)
    if not match:
        raise SettingsError(f"start {text!r}: expected a frame number (12) or seconds (1.5s)")
    return int(match.group(1)) if match.group(1) else float(match.group(2))


class Clip:
    """A source clip opened once for reading: a path, or a binary file object
    such as stdin carrying YUV4MPEG2 (or any stream format FFmpeg detects).

    ``info`` says what it is; :meth:`frames` decodes it, once, front to back.
    """

    def __init__(self, source: str | BinaryIO) -> None:
        self.name = source if isinstance(source, str) else str(getattr(source, "name", "<stdin>"))
        if isinstance(source, str) and not os.path.exists(source):
            raise MissingFileError(f"{source}: no such file")
        try:
            self._container = av.open(source, "r")
        except (av.FFmpegError, OSError, ValueError) as exc:
            raise MediaError(f"{self.name}: not a video FFmpeg can read ({exc.__class__.__name__}: {exc})") from None
        if not self._container.streams.video:
            self._container.close()
            raise MediaError(f"{self.name}: has no video stream")
        self._stream = self._container.streams.video[0]
        self._stream.thread_type = "AUTO"
        self.info = self._describe()

    def _describe(self) -> ClipInfo:
        stream = self._stream
        fps = Fraction(stream.average_rate or stream.guessed_rate or Fraction(25))
        frames = stream.frames or None
        if frames is None and stream.duration and stream.time_base is not None:
            frames = round(float(stream.duration * stream.time_base * fps)) or None
        return ClipInfo(stream.codec_context.width, stream.codec_context.height, fps, frames)

    def frames(self, size: tuple[int, int] | None = None, start: int | float = 0,
               count: int | None = None) -> Iterator[np.ndarray]:
        """Decode frames as RGB, resized to ``size`` = (width, height) with area
        averaging. ``start`` is a frame number (int) or seconds (float);
        ``count`` limits how many frames are yielded."""
        if count is not None and count <= 0:
            return
        first = start if isinstance(start, int) else round(start * float(self.info.fps))
        yielded = 0
        try:
            for index, frame in enumerate(self._container.decode(self._stream)):
                if index < first:
                    continue
                if size is None:
                    yield frame.to_ndarray(format="rgb24")
                else:
                    yield frame.reformat(width=size[0], height=size[1], format="rgb24", interpolation="AREA").to_ndarray()
                yielded += 1
                if count is not None and yielded >= count:
                    return
        except av.FFmpegError as exc:
            raise MediaError(f"{self.name}: decoding failed after {yielded} frames ({exc})") from None

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> Clip:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def probe(path: str) -> ClipInfo:
    """Size, frame rate and frame count of the first video stream of ``path``."""
    with Clip(path) as clip:
        return clip.info


def read_frames(
    path: str,
    size: tuple[int, int] | None = None,
    start: int | float = 0,
    count: int | None = None,
) -> Iterator[np.ndarray]:
    """The frames of ``path`` (see :meth:`Clip.frames`)."""
    with Clip(path) as clip:
        yield from clip.frames(size, start, count)


def to_video_frame(image: np.ndarray, pts: int, fps: Fraction) -> av.VideoFrame:
    """An ``av.VideoFrame`` (rgb24) of ``image``, stamped ``pts`` in a 1/fps time base."""
    frame = av.VideoFrame.from_ndarray(image, format="rgb24")
    frame.pts = pts
    frame.time_base = 1 / Fraction(fps)
    return frame


def _video_codec() -> str:
    for name in ("libx264", "h264", "mpeg4"):
        if name in av.codecs_available:
            try:
                av.codec.Codec(name, "w")
                return name
            except av.FFmpegError:
                continue
    raise MediaError("this FFmpeg build has no H.264 or MPEG-4 encoder to write video with")


#: The formats ``play`` writes to a pipe or file, by name: YUV4MPEG2, NUT (raw
#: RGB frames with timestamps) and bare rgb24 bytes.
PIPE_FORMATS = ("y4m", "nut", "rawvideo")


def write_video(
    target: str | BinaryIO,
    frames: Iterable[np.ndarray],
    fps: Fraction,
    *,
    keyframe: Callable[[int], bool] = lambda k: False,
    container_format: str | None = None,
) -> int:
    """Write ``frames`` to a video file or a binary file object; return the count.

    By the file's name (or ``container_format``, as FFmpeg names muxers), it
    is H.264 in yuv420p where available; ``"nut"`` holds the RGB frames
    losslessly, as ``ffmpeg -i -`` reads them from a pipe. Frame k is coded as a
    key frame when ``keyframe(k)``, so that a player seeks to it (asked as each
    frame is written, so a stream still being encoded can answer).
    Odd frame sizes are padded by one edge pixel for 4:2:0.
    """
    name = target if isinstance(target, str) else "<stdout>"
    try:
        container = av.open(target, "w", format=container_format)
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise MediaError(f"{name}: cannot write a video here ({exc})") from None
    raw = container.format.name == "nut"
    count = 0
    try:
        with container:
            stream = None
            try:
                for image in frames:
                    if stream is None:
                        stream = _video_stream(container, image, fps, raw)
                    if not raw:
                        image = np.pad(image, ((0, image.shape[0] % 2), (0, image.shape[1] % 2), (0, 0)), mode="edge")
                    frame = to_video_frame(image, count, fps)
                    if keyframe(count):
                        frame.pict_type = PictureType.I
                    for packet in stream.encode(frame):
                        container.mux(packet)
                    count += 1
            finally:  # also when the frames stop on an error: keep what was written playable
                if stream is not None:
                    for packet in stream.encode():
                        container.mux(packet)
    except av.FFmpegError as exc:
        if _broken_pipe(exc):
            raise BrokenPipeError(errno.EPIPE, f"{name}: the reader closed the pipe") from None
        raise MediaError(f"{name}: writing the video failed after {count} frames ({exc})") from None
    return count


def _broken_pipe(exc: BaseException | None) -> bool:
    """Whether ``exc`` (PyAV wraps errors of the Python file it writes to) comes from a closed pipe."""
    while exc is not None:
        if isinstance(exc, BrokenPipeError) or getattr(exc, "errno", None) == errno.EPIPE:
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _video_stream(container: av.container.OutputContainer, image: np.ndarray, fps: Fraction,
                  raw: bool) -> av.video.stream.VideoStream:
    """The output stream for frames like ``image``: raw RGB, or H.264 4:2:0 at even sides."""
    if raw:
        stream = container.add_stream("rawvideo", rate=Fraction(fps))
        stream.width, stream.height = image.shape[1], image.shape[0]
        stream.pix_fmt = "rgb24"
        return stream
    stream = cast(av.video.stream.VideoStream, container.add_stream(_video_codec(), rate=Fraction(fps)))
    stream.width = image.shape[1] + image.shape[1] % 2
    stream.height = image.shape[0] + image.shape[0] % 2
    stream.pix_fmt = "yuv420p"
    if stream.codec_context.name == "libx264":
        stream.options = {"crf": "16", "preset": "medium"}
    return stream


def write_y4m(out: BinaryIO, frames: Iterable[np.ndarray], fps: Fraction) -> int:
    """Write ``frames`` as YUV4MPEG2 (4:4:4, BT.601 limited range) to ``out``; return the count.

    This is what ``ffplay -`` and ``ffmpeg -i -`` read from a pipe.
    """
    fps = Fraction(fps)
    count = 0
    for image in frames:
        if count == 0:
            h, w = image.shape[:2]
            out.write(f"YUV4MPEG2 W{w} H{h} F{fps.numerator}:{fps.denominator} Ip A1:1 C444 XCOLORRANGE=LIMITED\n".encode())
        planes = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format="yuv444p").to_ndarray()
        out.write(b"FRAME\n")
        out.write(np.ascontiguousarray(planes).tobytes())
        out.flush()
        count += 1
    return count


def write_raw(out: BinaryIO, frames: Iterable[np.ndarray]) -> int:
    """Write ``frames`` as bare rgb24 bytes, row after row, frame after frame; return the count.

    ``ffmpeg -f rawvideo -pix_fmt rgb24 -s WxH -r FPS -i -`` reads them.
    """
    count = 0
    for image in frames:
        out.write(np.ascontiguousarray(image).tobytes())
        out.flush()
        count += 1
    return count


def window_unavailable() -> str | None:
    """Why no OpenCV window can open here, or ``None`` when one can."""
    import cv2

    if os.name == "posix" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY is not set)"
    try:
        cv2.namedWindow("nfcodec", cv2.WINDOW_AUTOSIZE)
        cv2.destroyWindow("nfcodec")
    except cv2.error:
        return "the installed OpenCV has no GUI support (a -headless build)"
    return None


def show_in_window(frames: Iterable[np.ndarray], fps: Fraction, title: str) -> int:
    """Play ``frames`` in an OpenCV window at ``fps``; q or Esc stops. Returns frames shown."""
    import cv2

    period = 1.0 / float(fps)
    shown = 0
    deadline = time.perf_counter()
    try:
        for image in frames:
            cv2.imshow(title, np.ascontiguousarray(image[:, :, ::-1]))
            deadline += period
            wait = max(1, int((deadline - time.perf_counter()) * 1000))
            shown += 1
            if cv2.waitKey(wait) & 0xFF in (ord("q"), 27):
                break
    finally:
        cv2.destroyAllWindows()
    return shown
