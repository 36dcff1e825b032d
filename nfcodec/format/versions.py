"""What each format version has, one row a version (SPEC.md, section 8): the readers ask this
table by name (``features(version).predicted_grids``) instead of comparing version numbers.

The writer writes the current versions only: 14 for the latent field with motion, 5 for every
field without motion (:func:`written_version`). A new version is one new row here, the
code that reads and writes its new feature, and its golden stream (tests/format/golden).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from ..coding.entropy import CONTEXT_CODES, PLAIN_CODES, DecayCodes


class HeaderForm(Protocol):
    """What :func:`written_version` reads of a header (``records.Header``, which imports this table)."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def architecture(self) -> Any: ...
    @property
    def coding(self) -> Any: ...
    @property
    def steps(self) -> Any: ...


@dataclass(frozen=True)
class Features:
    """One format version's forms (SPEC.md, section 8, names each)."""

    version: int
    #: Record heads: "u32" (sync, u32 length, CRC-32) or "leb128" (sync, LEB128 length, CRC-32).
    head: str
    #: Record bodies: "map" (msgpack maps of tensor maps) or "array" (arrays of entropy-coded bins).
    body: str
    #: How the header says how tensors are stored: "dtype" (one float dtype), "coding" (a Coding
    #: map) or None (entropy-coded tensors).
    header_coding: str | None
    #: Whether the header may hold the latent-grid field.
    latent: bool
    #: Whether the latent field's P-frames carry a motion grid (the header's motion_block, required).
    motion: bool
    #: Whether the header gives every coded tensor's step code (else each record has its own priors).
    header_steps: bool
    #: Whether an I-frame codes its latent grids as prediction residuals.
    predicted_grids: bool
    #: A P-frame's decays: "own" (each tensor's step, peak and decay), "u8" (one peak, a u8 decay
    #: each), "nibbles" (one peak, 4-bit decay codes), "coded" (decay codes in the rANS stream),
    #: "contexts" (coded, codes by contexts among them). None before entropy coding.
    pframe_decays: str | None
    #: The index: "map" (rows of [frame, offset, size, kind, ref]), "rows" ([offset, size,
    #: distance]), "sizes" (LEB128 size and distance), "folded" (a distance of 1 in the size) or
    #: "kinds" (folded, and a B-frame's two distances after its size).
    index: str
    #: Whether a P-frame may code its motion grid as prediction residuals (dy and dx rows apart),
    #: which a flag in its peak's LEB128 says.
    predicted_motion: bool = False
    #: Whether an I-frame may code its latent grids by a context model it carries (version 11).
    modelled_grids: bool = False
    #: Whether a P-frame of the latent field with motion adds a residual to its finest grid (version 12),
    #: its step code the last of the header's P-frame steps.
    residual: bool = False
    #: Whether a frame may be a B-frame: an update of the blend of an earlier and a later frame (version 13).
    bframes: bool = False
    #: Whether a B-frame's motion grid is two, one moving each reference before the blend (version 14).
    bframe_motions: bool = False

    @property
    def value_cap(self) -> bool:
        """Whether a header caps the values of a frame (entropy-coded records do not tie values to bytes)."""
        return self.body == "array"

    @property
    def min_frame_record(self) -> int:
        """A bound below the smallest frame record (a rank-0 P-frame: 59 bytes in version 2, 14
        from version 3): frame n starts at byte n x this or later."""
        return 32 if self.body == "map" else 8

    @property
    def decay_codes(self) -> DecayCodes | None:
        """The decay codes a P-frame codes in its rANS stream (None where it has none)."""
        return {"coded": PLAIN_CODES, "contexts": CONTEXT_CODES}.get(self.pframe_decays or "")

    @property
    def contexts(self) -> bool:
        """Whether a P-frame may code its tensors by contexts."""
        return self.pframe_decays == "contexts"


def _row(version: int, head: str, body: str, coding: str | None, latent: bool, motion: bool, steps: bool,
         predicted: bool, decays: str | None, index: str, predicted_motion: bool = False,
         modelled_grids: bool = False, residual: bool = False, bframes: bool = False,
         bframe_motions: bool = False) -> Features:
    return Features(version, head, body, coding, latent, motion, steps, predicted, decays, index, predicted_motion,
                    modelled_grids, residual, bframes, bframe_motions)


#: Every version this reader reads, and what it has.
TABLE: dict[int, Features] = {row.version: row for row in (
    #    version head      body     coding    latent motion steps  predicted decays      index  predicted motion,
    #    modelled grids, residual, B-frames, a B-frame's two motion grids
    _row(1, "u32", "map", "dtype", False, False, False, False, None, "map"),
    _row(2, "u32", "map", "coding", False, False, False, False, None, "map"),
    _row(3, "leb128", "array", None, False, False, False, False, "own", "rows"),
    _row(4, "leb128", "array", None, True, False, False, False, "own", "rows"),
    _row(5, "leb128", "array", None, True, False, True, False, "u8", "rows"),
    _row(6, "leb128", "array", None, True, True, True, False, "u8", "rows"),
    _row(7, "leb128", "array", None, True, True, True, True, "nibbles", "sizes"),
    _row(8, "leb128", "array", None, True, True, True, True, "coded", "sizes"),
    _row(9, "leb128", "array", None, True, True, True, True, "contexts", "folded"),
    _row(10, "leb128", "array", None, True, True, True, True, "contexts", "folded", True),
    _row(11, "leb128", "array", None, True, True, True, True, "contexts", "folded", True, True),
    _row(12, "leb128", "array", None, True, True, True, True, "contexts", "folded", True, True, True),
    _row(13, "leb128", "array", None, True, True, True, True, "contexts", "kinds", True, True, True, True),
    _row(14, "leb128", "array", None, True, True, True, True, "contexts", "kinds", True, True, True, True, True),
)}
#: The versions this reader reads.
READABLE_VERSIONS = tuple(TABLE)
#: The newest version: what a stream of the latent field with motion is written in.
VERSION = 14
#: What a stream of a field without motion is written in (the mlp, draft and paper presets).
STILL_VERSION = 5


def features(version: int) -> Features:
    """The row of ``version``, which must be one of :data:`READABLE_VERSIONS`."""
    return TABLE[version]


#: The versions this writer writes.
WRITTEN_VERSIONS = (STILL_VERSION, VERSION)


def written_version(header: HeaderForm) -> int:
    """The version a stream with ``header`` is written in: the newest whose header has its form
    (a coding or none, step codes or none, a step code for a P-frame's residual or none) and that
    asks for motion only if it has motion. The writer writes 14 (the latent field with motion) and 5
    (any field without); a header read from an older stream may say 2, 4, 11 or 12, which
    :class:`~.writer.StreamWriter` refuses."""
    moves = header.architecture.motion_shape(header.width, header.height) is not None
    form = (header.coding is not None, header.steps is not None, has_residual_step(header))
    return max(row.version for row in TABLE.values()
               if (row.header_coding == "coding", row.header_steps, row.residual) == form and (moves or not row.motion))


def has_residual_step(header: HeaderForm) -> bool:
    """Whether ``header``'s P-frame step codes end with one for a residual (version 12): one code
    more than the motion grid's and the factors' of its matrices."""
    if header.steps is None:
        return False
    matrices = len(header.architecture.matrix_shapes(header.width, header.height))
    moves = header.architecture.motion_shape(header.width, header.height) is not None
    return len(header.steps.pframe) == 2 * matrices + moves + 1
