"""The records of an .nfv stream and their msgpack bodies (SPEC.md, "Records").

Each record type is a small dataclass with ``to_body()`` (the body this writer writes, in the
version :func:`~.versions.written_version` gives its header) and ``from_body()`` (validates a
decoded body of any readable version and rebuilds the record). What a version's body holds is
asked of its row in :mod:`.versions`; the map bodies of versions 1 and 2 are read by
:mod:`.legacy`. Validation checks types, ranges and tensor shapes against the header's
architecture, so a decoder never builds a network from inconsistent data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..coding.context_model import ContextModel
from ..coding.entropy import DecayCodes
from ..coding.leb128 import leb128, read_leb128
from ..coding.priors import code_tensors, decode_packed, decode_tensors
from ..coding.steps import STEP_CODES
from . import legacy
from .architecture import MAX_DIMENSION, FieldArchitecture, architecture_from_body, parameter_count
from .checks import expect, integer, name_in, record_map
from .legacy import Coding
from .versions import Features, features, written_version

MODES = ("sequential", "independent")
KINDS = ("iframe", "pframe", "bframe")
MAX_PIXELS = 1 << 26
MAX_RANK = 4096
#: Version 3 caps the values one frame record may hold (I-frame weights, or P-frame factors at the
#: header's rank), since entropy-coded records no longer tie values to bytes.
MAX_VALUES = 1 << 24
#: A predicted motion grid (version 10) is predicted in two bands of rows: its dy rows, then its dx rows
#: (a version 14 B-frame's two grids in four: each grid's dy rows, then its dx rows).
MOTION_BANDS = 2
#: Version 3 record kinds, the first element of every frame and index body (B-frames from version 13).
IFRAME_KIND, PFRAME_KIND, INDEX_KIND, BFRAME_KIND = 0, 1, 2, 3
#: The most frames a B-frame lies from either of its references (version 13), which bounds what a
#: reader holds to decode one.
MAX_BFRAME_DISTANCE = 16


@dataclass(frozen=True)
class StepCodes:
    """The step codes (``nfcodec.coding.steps``) of every coded tensor of a version 5
    stream, given once in its header: an I-frame's parameter matrices, in their order,
    and a P-frame's tensors: its motion grid first where the field has one (version 6),
    then its factors, A of every matrix then B of every matrix, then its residual (version 12)."""

    iframe: tuple[int, ...]
    pframe: tuple[int, ...]

    def to_body(self) -> dict[str, Any]:
        return {"iframe": list(self.iframe), "pframe": list(self.pframe)}

    @classmethod
    def from_body(cls, obj: Any, matrices: int, motion: bool, residual: bool, where: str) -> StepCodes:
        """Validate the header's ``steps`` map for a field of ``matrices`` parameter matrices
        (and a motion grid, with ``motion``, and a P-frame residual, with ``residual``)."""
        expect(isinstance(obj, dict), where, "a steps map")
        codes = []
        for key, count in (("iframe", matrices), ("pframe", 2 * matrices + motion + residual)):
            listed = obj.get(key)
            expect(isinstance(listed, list) and len(listed) == count
                    and all(type(c) is int and 0 <= c < STEP_CODES for c in listed),
                    where, f"{key!r} as {count} step codes in [0, {STEP_CODES - 1}]")
            codes.append(tuple(listed))
        return cls(*codes)


@dataclass(frozen=True)
class Header:
    """The first record: what a decoder needs before any frame."""

    type: ClassVar[str] = "header"
    width: int
    height: int
    fps: tuple[int, int]
    mode: str
    rank: int
    architecture: FieldArchitecture
    #: How a version 1 or 2 stream stores weights; None from version 3 (entropy-coded tensors).
    coding: Coding | None = None
    #: Version 5: the step codes of every coded tensor; None in versions 3 and 4 (each record has its own).
    steps: StepCodes | None = None
    encoder: str = ""
    #: How the encoder was set up (preset, seed, ...): informational, used to resume an encode.
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def version(self) -> int:
        """The format version a stream with this header is written in (:func:`~.versions.written_version`)."""
        return written_version(self)

    def to_body(self) -> dict[str, Any]:
        body = {
            "type": self.type,
            "width": self.width,
            "height": self.height,
            "fps": list(self.fps),
            "mode": self.mode,
            "rank": self.rank,
            "architecture": self.architecture.to_body(),
            "encoder": self.encoder,
        }
        if self.coding is not None:
            body["coding"] = self.coding.to_body()
        if self.steps is not None:
            body["steps"] = self.steps.to_body()
        if self.settings:
            body["settings"] = dict(self.settings)
        return body

    @classmethod
    def from_body(cls, obj: Any, where: str, version: int) -> Header:
        """Validate a header body of format ``version`` (the preamble's), in the forms its row
        of :data:`~.versions.TABLE` has: its coding (:func:`~.legacy.header_coding`), its
        ``steps``, the latent field with or without motion, the cap on a frame's values
        (:data:`MAX_VALUES`)."""
        row = features(version)
        keys = {"width", "height", "fps", "mode", "rank", "architecture", "encoder"}
        body = record_map(obj, cls.type, keys, where)
        coding = legacy.header_coding(body, row, where)
        fps = body["fps"]
        expect(
            isinstance(fps, list) and len(fps) == 2 and all(type(n) is int and 0 < n < 1 << 31 for n in fps),
            where,
            f"fps as [numerator, denominator] of positive integers, got {fps!r}",
        )
        expect(name_in(body["mode"], MODES), where, f"mode in {MODES}, got {body['mode']!r}")
        expect(isinstance(body["encoder"], str), where, "encoder as a string")
        settings = body.get("settings", {})
        expect(
            isinstance(settings, dict)
            and all(isinstance(k, str) and (v is None or isinstance(v, (bool, int, float, str))) for k, v in settings.items()),
            where,
            "settings as a map of names to plain values",
        )
        width = integer(body, "width", where, 1, MAX_DIMENSION)
        height = integer(body, "height", where, 1, MAX_DIMENSION)
        expect(width * height <= MAX_PIXELS, where, f"at most {MAX_PIXELS} pixels a frame, got {width}x{height}")
        architecture = architecture_from_body(body["architecture"], f"{where}, architecture", row)
        expect(not row.motion or architecture.motion_shape(width, height) is not None, where,
               f"a latent field with a 'motion_block' in a version {version} header (version 5 has no motion)")
        steps = None
        if row.header_steps:
            expect("steps" in body, where, f"'steps' in a version {version} header")
            moves = architecture.motion_shape(width, height) is not None
            steps = StepCodes.from_body(body["steps"], len(architecture.matrix_shapes(width, height)), moves,
                                        row.residual and moves, f"{where}, steps")
        header = cls(
            width=width,
            height=height,
            fps=(fps[0], fps[1]),
            mode=body["mode"],
            rank=integer(body, "rank", where, 1, MAX_RANK),
            architecture=architecture,
            coding=coding,
            steps=steps,
            encoder=body["encoder"],
            settings=settings,
        )
        if row.value_cap:
            factors = header.architecture.factor_shapes(header.rank, width, height)
            factors += [header.architecture.motion_shape(width, height) or (0, 0), residual_shape(header) or (0, 0)]
            values = max(parameter_count(header.architecture, width, height), sum(r * c for r, c in factors))
            expect(values <= MAX_VALUES, where, f"a field and rank of at most {MAX_VALUES} values a frame, got {values}")
        return header


def _stream_steps(header: Header, kind: str) -> tuple[int, ...] | None:
    """The step codes ``header`` gives the tensors of a ``kind`` record; None where each record has its own."""
    return None if header.steps is None else getattr(header.steps, kind)


def _code(arrays: list[np.ndarray], steps: list[int] | None, header: Header, kind: str, where: str,
          predicted: int = 0, packed: DecayCodes | None = None, bands: int = 1, flagged: bool | None = None,
          model: ContextModel | None = None) -> list[bytes]:
    """:func:`~nfcodec.coding.priors.code_tensors` of a ``kind`` record's ``arrays`` on the step
    codes ``header`` gives them, which the record's ``steps`` must equal where given."""
    stream_steps = _stream_steps(header, kind)
    if stream_steps is None:
        raise ValueError(f"{where}: this writer writes step codes in the header only")
    if steps is not None and tuple(steps) != stream_steps:
        raise ValueError(f"{where}: step codes {list(steps)} differ from the stream's {list(stream_steps)}")
    return code_tensors(arrays, list(stream_steps), where, predicted, packed, bands, flagged, model)


def residual_shape(header: Header) -> tuple[int, int] | None:
    """The shape of a P-frame's residual in a stream with ``header``: its field's first matrix (the
    latent field's finest grid) where its version has residuals (12), else None."""
    if not features(written_version(header)).residual:
        return None
    return header.architecture.matrix_shapes(header.width, header.height)[0]


def pframe_contexts(header: Header) -> bool:
    """Whether the P-frames of a stream with ``header`` may code their tensors by contexts."""
    return features(written_version(header)).contexts


def predicted_grids(header: Header) -> int:
    """How many leading tensors of an I-frame of a stream with ``header`` are coded as
    prediction residuals: its latent grids where its version predicts them, else none."""
    return _predicted(header, features(written_version(header)))


def modelled_grids(header: Header) -> bool:
    """Whether the I-frames of a stream with ``header`` may code their latent grids by a context model."""
    row = features(written_version(header))
    return row.modelled_grids and _predicted(header, row) > 0


def _predicted(header: Header, row: Features) -> int:
    """How many leading tensors of an I-frame are predicted in a stream of ``header`` and version ``row``."""
    return len(header.architecture.grid_shapes(header.width, header.height)) if row.predicted_grids else 0


def _array(obj: Any, kind: int, lengths: tuple[int, ...], where: str) -> list:
    """An array body: one of ``lengths`` elements, the first ``kind``."""
    expect(isinstance(obj, list) and len(obj) in lengths and obj[0] == kind and type(obj[0]) is int, where,
           f"a record array of kind {kind} with {' or '.join(map(str, lengths))} elements")
    return obj


@dataclass
class IFrame:
    """A key frame: the whole field, its parameter matrices in the order of
    ``matrix_shapes`` (the latent field's grids, then every layer's (out, in + 1) weight).

    ``steps`` are the matrices' step codes (``nfcodec.coding.steps``): the header's (or None
    for those) where the header has them, else the record's own (versions 3 and 4); versions
    1 and 2 have none. ``context_model``, where given, may code the latent grids (version 11):
    the writer keeps whichever of the two forms is shorter, and a record read back has the
    model only where its grids were coded by it.
    """

    type: ClassVar[str] = "iframe"
    frame: int
    matrices: list[np.ndarray] = field(repr=False)
    steps: list[int] | None = None
    context_model: ContextModel | None = field(default=None, repr=False)

    def to_body(self, header: Header) -> Any:
        """The body of this I-frame in a stream with ``header``, in the version it is written in."""
        row = features(written_version(header))
        where = f"frame {self.frame}"
        predicted = _predicted(header, row)
        coded = _code(self.matrices, self.steps, header, self.type, where, predicted=predicted)
        if self.context_model is not None and row.modelled_grids and predicted:
            model = self.context_model
            try:
                modelled = [*_code(self.matrices, self.steps, header, self.type, where, predicted=predicted,
                                   model=model), model.to_bytes()]
            except ValueError:  # residuals past the largest peak: a model that cannot code these grids
                return [IFRAME_KIND, self.frame, *coded]
            coded = min(coded, modelled, key=lambda parts: sum(len(part) for part in parts))
        return [IFRAME_KIND, self.frame, *coded]

    @classmethod
    def from_body(cls, obj: Any, header: Header, where: str, version: int) -> IFrame:
        """Validate an I-frame body of format ``version`` of a stream with ``header``."""
        row = features(version)
        shapes = header.architecture.matrix_shapes(header.width, header.height)
        if row.body == "map":
            frame, matrices = legacy.iframe_map(obj, shapes, where)
            return cls(frame, matrices)
        body = _array(obj, IFRAME_KIND, (4, 5) if row.modelled_grids else (4,), where)
        frame = integer({"frame": body[1]}, "frame", where, 0, 1 << 40)
        model = ContextModel.from_bytes(body[4], f"{where}, context model") if len(body) == 5 else None
        matrices, steps = decode_tensors(body[2], body[3], shapes, _stream_steps(header, cls.type), where,
                                         predicted=_predicted(header, row), model=model)
        return cls(frame, matrices, steps, model)


@dataclass
class PFrame:
    """A predicted frame: LoRA factors per parameter matrix, applied on top of frame ``ref``
    (whose grids ``motion``, where the field has a motion grid, warps first).

    A matrix's update is ``lora_B @ lora_A / r``, r its factors' rank: ``lora_A``
    is (r, columns) and ``lora_B`` (rows, r), r = ``rank`` for the frequency
    field's layers, capped at the matrix's smaller side for the latent field
    (``factor_shapes``). Rank 0 is no update: the frame repeats ``ref``.
    ``steps`` are the step codes of :meth:`tensors` (the motion grid, A of every matrix,
    then B of every matrix, then the residual), as :class:`IFrame` has them. In version 12 the
    ``residual``, a dense update of the first matrix (the finest grid), is added after its
    factors' update. A rank-0 frame has no motion and no residual either.
    """

    type: ClassVar[str] = "pframe"
    frame: int
    ref: int
    rank: int
    lora_A: list[np.ndarray] = field(repr=False)
    lora_B: list[np.ndarray] = field(repr=False)
    steps: list[int] | None = None
    #: The (dy, dx) grid of ``motion_shape``, in pixels; None without motion or at rank 0.
    motion: np.ndarray | None = field(default=None, repr=False)
    #: The residual of the first matrix, of its shape (version 12); None before version 12 or at rank 0.
    residual: np.ndarray | None = field(default=None, repr=False)

    def tensors(self) -> list[np.ndarray]:
        """The coded tensors, in the stream's order: the motion grid (if any), A of every matrix, B of
        every matrix, the residual (if any)."""
        return (([] if self.motion is None else [self.motion]) + [*self.lora_A, *self.lora_B]
                + ([] if self.residual is None else [self.residual]))

    def references(self) -> tuple[int, ...]:
        """The frames whose networks this update is added to: ``ref`` (a B-frame adds ``forward``)."""
        return (self.ref,)

    def _head(self) -> list:
        """The body's elements before its rank."""
        return [PFRAME_KIND, self.frame, self.frame - self.ref]

    @classmethod
    def motion_form(cls, header: Header, version: int) -> tuple[tuple[int, int] | None, int]:
        """The shape of this kind of record's motion grid in a stream of ``header`` in format
        ``version`` (None where the field has no motion) and the bands of rows it is predicted in."""
        return header.architecture.motion_shape(header.width, header.height), MOTION_BANDS

    def to_body(self, header: Header) -> Any:
        """The body of this P-frame in a stream with ``header``, in the version it is written in."""
        row = features(written_version(header))
        head = [*self._head(), self.rank]
        if not self.rank:
            return head
        moves = header.architecture.motion_shape(header.width, header.height) is not None
        if moves != (self.motion is not None):
            raise ValueError(f"frame {self.frame}: a P-frame of this stream has {'a' if moves else 'no'} motion grid")
        residual = residual_shape(header)
        if (residual is not None) != (self.residual is not None):
            raise ValueError(f"frame {self.frame}: a P-frame of this stream has {'a' if residual else 'no'} residual "
                             f"of its first matrix, this record {'none' if residual else 'one'}")
        where = f"frame {self.frame}"
        shape, bands = self.motion_form(header, row.version)
        if self.motion is not None and self.motion.shape != shape:
            raise ValueError(f"{where}: a {self.type} of this stream has a motion grid of {shape}, "
                             f"this record one of {self.motion.shape}")
        if not (moves and row.predicted_motion):
            return head + _code(self.tensors(), self.steps, header, PFrame.type, where, packed=row.decay_codes)
        forms = [_code(self.tensors(), self.steps, header, PFrame.type, where, predicted=int(predict),
                       packed=row.decay_codes, bands=bands, flagged=predict) for predict in (False, True)]
        return head + min(forms, key=lambda form: len(form[0]))  # the motion grid as it is, or predicted: the shorter

    @classmethod
    def from_body(cls, obj: Any, header: Header, where: str, version: int) -> PFrame:
        """Validate a P-frame body of format ``version`` of a stream with ``header``."""
        row = features(version)
        shapes = header.architecture.matrix_shapes(header.width, header.height)
        if row.body == "map":
            frame, ref, rank, lora_A, lora_B = legacy.pframe_map(obj, shapes, header.rank, where)
            if lora_A is None or lora_B is None:
                return cls._repeat(frame, ref, shapes)
            return cls(frame, ref, rank, lora_A, lora_B)
        coded_length = 5 if row.decay_codes else 6
        body, frame, ref, forward = cls._read_head(obj, coded_length, where)
        rank = integer({"rank": body[0]}, "rank", where, 0, header.rank)
        expect((len(body) == 1) == (rank == 0), where,
               f"{len(obj) - len(body) + 1} elements for rank 0, {len(obj) - len(body) + 2} for a rank above 0")
        if rank == 0:
            return cls._repeat(frame, ref, shapes, forward)
        motion_shape, bands = cls.motion_form(header, version)
        coded = [] if motion_shape is None else [motion_shape]
        coded += header.architecture.factor_shapes(rank, header.width, header.height)
        residual = row.residual and motion_shape is not None
        if residual:
            coded.append(shapes[0])
        steps = _stream_steps(header, PFrame.type)
        if row.decay_codes is not None:
            assert steps is not None  # headers with decay codes have step codes
            flagged = int(row.predicted_motion and motion_shape is not None)
            tensors, codes = decode_packed(body[1], coded, steps, where, row.decay_codes, flagged, bands)
        else:
            tensors, codes = decode_tensors(body[1], body[2], coded, steps, where, row.pframe_decays == "nibbles")
        motion = tensors.pop(0) if motion_shape is not None else None
        dense = tensors.pop() if residual else None
        return cls._made(frame, ref, forward, rank, tensors[:len(shapes)], tensors[len(shapes):], codes, motion, dense)

    @classmethod
    def _read_head(cls, obj: Any, coded_length: int, where: str) -> tuple[list, int, int, int | None]:
        """The elements of a P-frame body from its rank on, its frame, reference and (None) forward reference."""
        body = _array(obj, PFRAME_KIND, (4, coded_length), where)
        fields = {"frame": body[1], "distance": body[2]}
        frame = integer(fields, "frame", where, 1, 1 << 40)
        return body[3:], frame, frame - integer(fields, "distance", where, 1, frame), None

    @classmethod
    def _made(cls, frame: int, ref: int, forward: int | None, *args: Any) -> PFrame:
        """The record of ``frame`` on ``ref`` (and ``forward``, for a B-frame) from the other fields, in order."""
        return cls(frame, ref, *args)

    @classmethod
    def _repeat(cls, frame: int, ref: int, shapes: list[tuple[int, int]], forward: int | None = None) -> PFrame:
        return cls._made(frame, ref, forward, 0, [np.zeros((0, i), np.float32) for _, i in shapes],
                         [np.zeros((o, 0), np.float32) for o, _ in shapes])


@dataclass
class BFrame(PFrame):
    """A bidirectional frame (version 13): a :class:`PFrame`'s update added to the blend of
    two networks, of frame ``ref`` before it and frame ``forward`` after it, each weighed by
    how near it lies (SPEC.md, section 4); in version 14 each network is moved by its own motion
    grid before the blend (the record's ``motion`` holds both, ``ref``'s above ``forward``'s).
    Both references are I- or P-frames, at most :data:`MAX_BFRAME_DISTANCE` frames away; no
    frame refers to a B-frame."""

    type: ClassVar[str] = "bframe"
    forward: int = 0  #: the later reference, after ``frame``

    def references(self) -> tuple[int, ...]:
        return (self.ref, self.forward)

    @classmethod
    def motion_form(cls, header: Header, version: int) -> tuple[tuple[int, int] | None, int]:
        """In version 14 two motion grids, one above the other: the first moves ``ref``, the second
        ``forward``; before it one, which moves their blend."""
        shape, bands = super().motion_form(header, version)
        if shape is None or not features(version).bframe_motions:
            return shape, bands
        return (2 * shape[0], shape[1]), 2 * bands

    def moves_each(self, header: Header) -> bool:
        """Whether this B-frame's motion moves each reference apart (version 14's two grids), not their blend."""
        shape = header.architecture.motion_shape(header.width, header.height)
        return self.motion is not None and shape is not None and self.motion.shape[0] == 2 * shape[0]

    def _head(self) -> list:
        return [BFRAME_KIND, self.frame, self.frame - self.ref, self.forward - self.frame]

    @classmethod
    def _read_head(cls, obj: Any, coded_length: int, where: str) -> tuple[list, int, int, int | None]:
        body = _array(obj, BFRAME_KIND, (5, coded_length + 1), where)
        fields = {"frame": body[1], "distance": body[2], "ahead": body[3]}
        frame = integer(fields, "frame", where, 1, 1 << 40)
        back = integer(fields, "distance", where, 1, min(frame, MAX_BFRAME_DISTANCE))
        return body[4:], frame, frame - back, frame + integer(fields, "ahead", where, 1, MAX_BFRAME_DISTANCE)

    @classmethod
    def _made(cls, frame: int, ref: int, forward: int | None, *args: Any) -> PFrame:
        assert forward is not None
        record = cls(frame, ref, *args)
        record.forward = forward
        return record


@dataclass(frozen=True)
class IndexEntry:
    """Where frame ``frame`` lives: byte offset of its record, its kind, and
    the frame it builds on (``None`` for an I-frame; a B-frame builds on ``forward`` too)."""

    frame: int
    offset: int
    kind: str
    ref: int | None
    size: int
    forward: int | None = None

    @classmethod
    def of(cls, record: IFrame | PFrame, offset: int, size: int) -> IndexEntry:
        """The entry of ``record``, whose record takes ``size`` bytes from byte ``offset``."""
        if isinstance(record, IFrame):
            return cls(record.frame, offset, record.type, None, size)
        return cls(record.frame, offset, record.type, record.ref, size, record.forward if isinstance(record, BFrame) else None)


@dataclass
class Index:
    """The last record: one entry per frame, in frame order."""

    type: ClassVar[str] = "index"
    entries: list[IndexEntry]

    def to_body(self, version: int) -> Any:
        """The body of this index in a stream of ``version`` (5 or 9: the versions this writer writes)."""
        form = features(version).index
        distances = [0 if e.ref is None else e.frame - e.ref for e in self.entries]
        if form == "kinds":
            return [INDEX_KIND, b"".join(_index_entry_v13(e) for e in self.entries)]
        if form == "folded":
            return [INDEX_KIND, b"".join(_index_entry_v9(e.size, d) for e, d in zip(self.entries, distances))]
        if form == "rows":
            return [INDEX_KIND, [[e.offset, e.size, d] for e, d in zip(self.entries, distances)]]
        raise ValueError(f"this writer writes no version {version} index")

    @staticmethod
    def is_index(obj: Any, version: int) -> bool:
        """Whether a decoded body is an index record of format ``version``."""
        if features(version).body == "map":
            return legacy.is_index_map(obj)
        return isinstance(obj, list) and len(obj) == 2 and type(obj[0]) is int and obj[0] == INDEX_KIND

    @classmethod
    def from_body(cls, obj: Any, where: str, version: int, first: int = 0) -> Index:
        """Validate an index body of format ``version``. Where it lists sizes alone, the
        records lie end to end from byte ``first`` (where the header record ends)."""
        form = features(version).index
        if form in ("sizes", "folded", "kinds"):
            expect(cls.is_index(obj, version) and isinstance(obj[1], bytes), where, f"an index array [{INDEX_KIND}, bin]")
            rows = _index_rows(obj[1], first, where, form)
        elif form == "rows":
            expect(cls.is_index(obj, version), where, f"an index array [{INDEX_KIND}, entries]")
            rows = [_index_row_v3(i, row, f"{where}, entry {i}") for i, row in enumerate(_list(obj[1], where))]
        else:
            rows = legacy.index_map_rows(obj, where)
        entries = []
        for i, row in enumerate(rows):
            here = f"{where}, entry {i}"
            expect(isinstance(row, list) and len(row) in (5, 6), here, "[frame, offset, size, kind, ref]")
            frame, offset, size, kind, ref = row[:5]
            forward = row[5] if len(row) == 6 else None
            expect(frame == i and type(frame) is int, here, f"frame {i}")
            expect(type(offset) is int and offset >= 0, here, "a non-negative offset")
            expect(type(size) is int and size > 0, here, "a positive record size")
            expect(name_in(kind, KINDS), here, f"kind in {KINDS}")
            if kind == "iframe":
                expect(ref is None, here, "no reference for an I-frame")
            else:
                expect(type(ref) is int and 0 <= ref < frame, here, "a reference to an earlier frame")
            expect((kind == "bframe") == (forward is not None), here, "a later reference for a B-frame only")
            entries.append(IndexEntry(frame, offset, kind, ref, size, forward))
        return cls(entries)


def _list(obj: Any, where: str) -> list:
    expect(isinstance(obj, list), where, "entries as a list")
    return obj


def _index_rows(data: bytes, first: int, where: str, form: str) -> list[list]:
    """Version 7 to 13 index rows as version 2 rows [frame, offset, size, kind, ref] (and a
    B-frame's forward reference), each record starting where the one before ends: per frame
    two LEB128s, size and distance (versions 7 and 8, form "sizes"), :func:`_index_entry_v9`
    (form "folded") or :func:`_index_entry_v13` (form "kinds")."""
    rows: list[list] = []
    at, offset = 0, first
    folded = form != "sizes"
    while at < len(data):
        here = f"{where}, entry {len(rows)}"
        value, at = read_leb128(data, at, 5 if folded else 4, here)
        size, listed = (value >> 1, not value & 1) if folded else (value, True)  # else distance 1
        distance, ahead = 1, None
        if listed:
            expect(at < len(data), here, "a distance after the size, found the end of the index")
            distance, at = read_leb128(data, at, 4, here)
            if form == "kinds":
                distance, bidirectional = distance >> 1, distance & 1
                if bidirectional:
                    expect(at < len(data), here, "a B-frame's distance ahead, found the end of the index")
                    ahead, at = read_leb128(data, at, 1, here)
                    expect(1 <= min(distance, ahead) and max(distance, ahead) <= MAX_BFRAME_DISTANCE, here,
                           f"a B-frame's distances in [1, {MAX_BFRAME_DISTANCE}]")
            expect(not folded or distance != 1 or ahead is not None, here,
                   "a distance other than 1 after an even size (1 is in the size)")
        row = _index_row_v3(len(rows), [offset, size, distance], here)
        rows.append(row if ahead is None else [*row[:3], "bframe", row[4], len(rows) + ahead])
        offset += size
    return rows


def _index_entry_v9(size: int, distance: int) -> bytes:
    """A version 9 index entry: 2 x size + 1 for a P-frame on the frame before (distance 1),
    else 2 x size and then the distance (0 for an I-frame), each a LEB128."""
    return leb128(2 * size + 1) if distance == 1 else leb128(2 * size) + leb128(distance)


def _index_entry_v13(entry: IndexEntry) -> bytes:
    """A version 13 index entry: :func:`_index_entry_v9` with the distance doubled, and a B-frame's
    entry 2 x size, then 2 x its distance back + 1, then its distance ahead, each a LEB128."""
    if entry.ref is not None and entry.frame - entry.ref == 1 and entry.forward is None:
        return leb128(2 * entry.size + 1)
    if entry.forward is None:
        return leb128(2 * entry.size) + leb128(0 if entry.ref is None else 2 * (entry.frame - entry.ref))
    assert entry.ref is not None
    return leb128(2 * entry.size) + leb128(2 * (entry.frame - entry.ref) + 1) + leb128(entry.forward - entry.frame)


def _index_row_v3(frame: int, row: Any, where: str) -> list:
    """A version 3 row [offset, size, distance] as the version 2 row [frame, offset, size, kind, ref]."""
    expect(isinstance(row, list) and len(row) == 3 and type(row[2]) is int and 0 <= row[2] <= frame, where,
            "[offset, size, distance] with distance in [0, frame]")
    offset, size, distance = row
    return [frame, offset, size, "iframe", None] if distance == 0 else [frame, offset, size, "pframe", frame - distance]
