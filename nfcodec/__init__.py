"""nfcodec: video as a stream of neural fields, one LoRA update per frame.

    >>> import nfcodec
    >>> with nfcodec.open("clip.nfv") as stream:
    ...     first = stream[0]                      # (H, W, 3) uint8 RGB
    ...     big = stream.frame(0, size=(640, 360))  # any resolution

Adapters speak other tools' APIs: :mod:`nfcodec.torch` (torchcodec's
``VideoDecoder``), :mod:`nfcodec.cv` (OpenCV's ``VideoCapture``) and
:mod:`nfcodec.imageio` (an imageio v3 plugin, registered on import when
imageio is installed).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .errors import (
    CorruptRecordError,
    FrameNotFoundError,
    MediaError,
    MissingFileError,
    NfcodecError,
    NonFiniteWeightsError,
    NotAStreamError,
    OutputExistsError,
    SettingsError,
    StreamError,
    TruncatedStreamError,
    UnsupportedVersionError,
)
from .version import __version__

if TYPE_CHECKING:
    from .decoder import Stream, open  # noqa: A004
    from .encoder import PRESETS, Encoder, EncodeSettings, encode_file

#: The names the package shows from its layers, each loaded on first use: the decoder and the
#: encoder load torch and PyAV, which ``import nfcodec.format`` (numpy and msgpack only) must not.
_LAZY = {
    "Stream": "decoder",
    "open": "decoder",
    "PRESETS": "encoder",
    "Encoder": "encoder",
    "EncodeSettings": "encoder",
    "encode_file": "encoder",
}


def __getattr__(name: str) -> Any:
    """Load ``name`` from the layer that defines it the first time it is asked for (PEP 562)."""
    if name not in _LAZY:
        raise AttributeError(f"module 'nfcodec' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


def _register_imageio_plugin() -> None:
    """imageio has no entry points: add the .nfv plugin to its tables when it is installed."""
    from importlib.util import find_spec

    if find_spec("imageio") is None:
        return
    try:
        from .imageio import register
    except ImportError:  # an imageio without the v3 plugin API (before 2.16): no plugin, nfcodec still works
        return
    register()


_register_imageio_plugin()

__all__ = [
    "PRESETS",
    "CorruptRecordError",
    "EncodeSettings",
    "Encoder",
    "FrameNotFoundError",
    "MediaError",
    "MissingFileError",
    "NfcodecError",
    "NonFiniteWeightsError",
    "NotAStreamError",
    "OutputExistsError",
    "SettingsError",
    "Stream",
    "StreamError",
    "TruncatedStreamError",
    "UnsupportedVersionError",
    "__version__",
    "encode_file",
    "open",
]
