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

from .decoder import Stream, open  # noqa: E402,A004
from .encoder import PRESETS, Encoder, EncodeSettings, encode_file  # noqa: E402
from .errors import (  # noqa: E402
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
