"""The exceptions nfcodec raises, one hierarchy rooted at :class:`NfcodecError`.

Each class also inherits the built-in exception a caller would expect for the
same situation (``ValueError`` for bad data, ``FileNotFoundError`` for a
missing file, ...), so ``except ValueError`` keeps working, while
``except nfcodec.NfcodecError`` catches everything the package raises on
purpose. Messages say what was expected and where (file, byte offset, frame).
"""

from __future__ import annotations


class NfcodecError(Exception):
    """Base class of every error nfcodec raises on purpose."""


class StreamError(NfcodecError, ValueError):
    """The bytes of an .nfv stream do not follow SPEC.md."""


class NotAStreamError(StreamError):
    """The file does not start with the .nfv magic bytes."""


class UnsupportedVersionError(StreamError):
    """The stream uses a format version this decoder does not implement."""


class CorruptRecordError(StreamError):
    """A record is damaged: bad checksum, bad framing, or a malformed body."""


class TruncatedStreamError(StreamError, EOFError):
    """The stream ends in the middle of a record or before any frame."""


class FrameNotFoundError(NfcodecError, IndexError):
    """A frame number outside the stream was asked for."""


class MissingFileError(NfcodecError, FileNotFoundError):
    """An input file does not exist."""


class OutputExistsError(NfcodecError, FileExistsError):
    """An output file exists and overwriting it was not asked for."""


class MediaError(NfcodecError, OSError):
    """A video file could not be read or written through PyAV / OpenCV."""


class SettingsError(NfcodecError, ValueError):
    """An option or setting is out of range or inconsistent; ``setting`` names
    it when it is one of :class:`~nfcodec.encoder.EncodeSettings`' fields."""

    def __init__(self, message: str, setting: str | None = None) -> None:
        super().__init__(message)
        self.setting = setting


class NonFiniteWeightsError(NfcodecError, ArithmeticError):
    """Merging an update (or training) produced weights that are not finite."""
