"""An imageio v3 plugin for .nfv streams, registered by ``import nfcodec``.

    >>> import imageio.v3 as iio
    >>> import nfcodec                                  # registers the plugin
    >>> frames = iio.imread("clip.nfv")                  # (N, H, W, 3) uint8
    >>> tenth = iio.imread("clip.nfv", index=10)        # (H, W, 3)
    >>> iio.immeta("clip.nfv")["fps"]
    >>> iio.imwrite("out.nfv", frames, fps=25, preset="draft")

imageio finds plugins through its own tables (it has no entry points), so
:func:`register` adds this one to them: as the first choice for the
``.nfv`` extension, and by name as ``plugin="nfcodec"``. Paths, bytes and
file objects are read; a resource that does not start with the .nfv magic
bytes is declined with :class:`~imageio.core.request.InitializationError`,
so imageio tries its other plugins. Writing encodes the frames with
:class:`~nfcodec.Encoder`; keyword arguments other than ``fps`` are
:class:`~nfcodec.EncodeSettings` fields.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterator
from fractions import Fraction
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from imageio.config import FileExtension, PluginConfig, known_extensions, known_plugins
from imageio.core.request import URI_BYTES, InitializationError, IOMode, Request
from imageio.core.v3_plugin_api import ImageProperties, PluginV3
from numpy.typing import ArrayLike

from .errors import SettingsError
from .format.framing import MAGIC

if TYPE_CHECKING:  # the decoder and encoder load torch: imported where a plugin first reads or writes
    from .decoder import Stream
    from .encoder import Encoder

__all__ = ["PLUGIN_NAME", "NfvPlugin", "register"]

#: The name to pass as ``plugin=`` to imageio.
PLUGIN_NAME = "nfcodec"


class NfvPlugin(PluginV3):
    """Reads and writes .nfv streams for imageio's v3 API (``imread``, ``imiter``,
    ``improps``, ``immeta``, ``imwrite``)."""

    def __init__(self, request: Request, *, device: str = "auto") -> None:
        super().__init__(request)
        self._stream: Stream | None = None
        self._encoder: Encoder | None = None
        self._finished = False
        if request.mode.io_mode == IOMode.read:
            if not request.firstbytes.startswith(MAGIC):
                raise InitializationError(f"{request.raw_uri if isinstance(request.raw_uri, str) else '<bytes>'}: "
                                          "not an .nfv stream (no nfcodec magic bytes)")
            from .decoder import Stream

            self._stream = Stream(request.get_file(), device=device)
        elif request.extension != ".nfv" and request.format_hint != ".nfv":
            raise InitializationError(f"nfcodec writes .nfv streams, not {request.extension or 'this resource'}")

    # -- reading -------------------------------------------------------------

    def read(self, *, index: int | Any = ..., size: tuple[int, int] | None = None) -> np.ndarray:
        """Frame ``index`` as (H, W, 3) uint8 RGB, or with ``index=...`` every frame
        stacked (N, H, W, 3); ``size`` = (width, height) renders at that size."""
        stream = self._reading()
        if index is Ellipsis:
            width, height = stream.render_size(size)
            frames = list(stream.frames(size))
            return np.stack(frames) if frames else np.empty((0, height, width, 3), np.uint8)
        return stream.frame(index, size)

    def iter(self, *, size: tuple[int, int] | None = None) -> Iterator[np.ndarray]:
        """Every frame front to back, one (H, W, 3) array at a time."""
        yield from self._reading().frames(size)

    def properties(self, index: int | Any = ..., *, size: tuple[int, int] | None = None) -> ImageProperties:
        """Shape and dtype of what :meth:`read` returns for ``index``, without decoding."""
        stream = self._reading()
        width, height = stream.render_size(size)
        if index is Ellipsis:
            return ImageProperties(shape=(len(stream), height, width, 3), dtype=np.dtype(np.uint8),
                                   n_images=len(stream), is_batch=True)
        stream.frame_number(index)  # an index out of range raises here, as read would
        return ImageProperties(shape=(height, width, 3), dtype=np.dtype(np.uint8), is_batch=False)

    def metadata(self, index: int | Any = ..., exclude_applied: bool = True) -> dict[str, Any]:
        """What ``nfcodec info --json`` says (fps as a number, duration in seconds,
        keyframes, rank, mode, ...); for one frame, also its number, time and kind."""
        stream = self._reading()
        facts = {**stream.describe(), "fps": float(stream.fps), "duration": stream.duration, "codec": "nfv"}
        if index is not Ellipsis:
            entry = stream.index[stream.frame_number(index)]
            facts.update(frame=entry.frame, pts_seconds=entry.frame / float(stream.fps), kind=entry.kind,
                         keyframe=entry.frame in facts["keyframes"])
        return facts

    def _reading(self) -> Stream:
        """The stream being read; a :class:`SettingsError` on a resource opened for writing."""
        if self._stream is None:
            raise SettingsError("this imageio resource was opened for writing, not reading")
        return self._stream

    # -- writing -------------------------------------------------------------

    def write(self, ndimage: ArrayLike | list[ArrayLike], *, is_batch: bool = True, fps: float = 25,
              device: str = "auto", **settings: Any) -> bytes | None:
        """Encode ``ndimage`` ((N, H, W, 3) uint8 RGB, a list of frames, or one frame
        with ``is_batch=False``) as the stream's next frames.

        ``fps`` is a number or a :class:`~fractions.Fraction`; ``settings`` are
        :class:`~nfcodec.EncodeSettings` fields (``preset``, ``rank``,
        ``rd_lambda``, ``keyint``, ...), taken at the first write. Writing to
        ``"<bytes>"`` returns the finished stream's bytes.
        """
        if self._finished:
            raise SettingsError("this .nfv stream was written whole to bytes already; write all its frames in one call")
        if not is_batch and not isinstance(ndimage, list):
            frames = [np.asarray(ndimage)]
        else:
            frames = [np.asarray(image) for image in (ndimage if isinstance(ndimage, list) else np.asarray(ndimage))]
        for image in frames:
            if self._encoder is None:
                self._encoder = self._start(image, fps, device, settings)
            self._encoder.encode(image)
        if self.request._uri_type == URI_BYTES:  # imageio's own plugins read it too: it has no public name
            self._finish()
            self._finished = True
            return cast(io.BytesIO, self.request.get_file()).getvalue()
        return None

    def _start(self, image: np.ndarray, fps: float, device: str, settings: dict[str, Any]) -> Encoder:
        """The encoder of a stream of frames like ``image`` at ``fps``, under ``settings``."""
        if getattr(image, "ndim", 0) != 3 or image.shape[2] != 3:
            raise SettingsError(f"frames must be (H, W, 3) RGB images, got shape {getattr(image, 'shape', None)}")
        if not (isinstance(fps, (int, float, Fraction)) and math.isfinite(fps) and fps > 0):
            raise SettingsError(f"fps must be a positive number, got {fps!r}")
        rate = Fraction(fps).limit_denominator(1001)
        from .encoder import Encoder, EncodeSettings

        try:
            chosen = EncodeSettings(**settings)
        except TypeError as exc:
            raise SettingsError(f"imwrite: {exc} (settings are EncodeSettings fields)") from None
        return Encoder(self.request.get_file(), chosen, width=image.shape[1],
                       height=image.shape[0], fps=(rate.numerator, rate.denominator), device=device)

    def _finish(self) -> None:
        """Write the index and footer of the stream being written."""
        if self._encoder is not None:
            self._encoder.close()
            self._encoder = None

    def close(self) -> None:
        """Finish a stream being written (index and footer), close one being read."""
        self._finish()
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        super().close()


def register() -> None:
    """Make imageio pick this plugin for ``.nfv`` and answer to ``plugin="nfcodec"``.

    It also goes first in the order imageio tries plugins on a resource with
    no extension (bytes, file objects): it declines anything without the .nfv
    magic bytes at the cost of comparing eight bytes, where the others import
    their libraries to find out.
    """
    others = {name: config for name, config in known_plugins.items() if name != PLUGIN_NAME}
    known_plugins.clear()  # the dict imageio holds: reordered in place
    known_plugins[PLUGIN_NAME] = PluginConfig(name=PLUGIN_NAME, class_name="NfvPlugin", module_name=__name__)
    known_plugins.update(others)
    formats = known_extensions.setdefault(".nfv", [])
    if not any(PLUGIN_NAME in fmt.priority for fmt in formats):
        formats.insert(0, FileExtension(name="nfcodec stream", extension=".nfv", priority=[PLUGIN_NAME],
                                        description="Video as a stream of neural fields (nfcodec)"))
