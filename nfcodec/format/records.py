"""The records of an .nfv stream and their msgpack bodies (SPEC.md, "Records").

Each record type is a small dataclass with ``to_body()`` (a msgpack-ready
map) and ``from_body()`` (validates a decoded map and rebuilds the record).
Validation checks types, ranges and tensor shapes against the header's
architecture, so a decoder never builds a network from inconsistent data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..coding import entropy
from ..coding.checks import expect as _expect
from ..coding.leb128 import leb128, read_leb128
from ..coding.priors import code_tensors, decode_packed, decode_tensors
from ..coding.steps import STEP_CODES
from .tensors import CODECS, decode_tensor, encode_tensor, is_tensor_format

MODES = ("sequential", "independent")
KINDS = ("iframe", "pframe")
MAX_DIMENSION = 1 << 15
MAX_PIXELS = 1 << 26
MAX_LAYERS = 64
MAX_WIDTH = 1 << 14
MAX_FREQUENCIES = 32
MAX_LEVELS = 16
MAX_RANK = 4096
#: Version 3 caps the values one frame record may hold (I-frame weights, or P-frame factors at the
#: header's rank), since entropy-coded records no longer tie values to bytes.
MAX_VALUES = 1 << 24
#: Version 3 record kinds, the first element of every frame and index body.
IFRAME_KIND, PFRAME_KIND, INDEX_KIND = 0, 1, 2
#: The only field SPEC.md defines maps (x, y) to (R, G, B).
IN_FEATURES = 2
OUT_FEATURES = 3


def _int(body: dict, key: str, where: str, low: int, high: int) -> int:
    value = body.get(key)
    _expect(type(value) is int and low <= value <= high, where, f"{key!r} an integer in [{low}, {high}], got {value!r}")
    return value


def _defined(body: dict, key: str, value: int, meaning: str, where: str) -> int:
    """``body[key]``, which must be ``value``: the only one SPEC.md defines."""
    got = body.get(key)
    _expect(type(got) is int and got == value, where,
            f"{key!r} {value} ({meaning}, the only field this format defines), got {got!r}")
    return got


def _name_in(value: Any, names: Any) -> bool:
    """Whether ``value`` is one of the strings ``names`` (any other type is simply not)."""
    return isinstance(value, str) and value in names


def _body(obj: Any, kind: str, keys: set[str], where: str) -> dict:
    _expect(isinstance(obj, dict), where, f"a {kind} record map")
    _expect(obj.get("type") == kind, where, f"a record of type {kind!r}, got {obj.get('type')!r}")
    missing = keys - set(obj)
    _expect(not missing, where, f"fields {sorted(missing)} in the {kind} record")
    return obj


@dataclass(frozen=True)
class Architecture:
    """The neural field's shape: frequency encoding with ``frequencies`` octaves
    per input coordinate, then ``hidden_layers`` ReLU layers of ``hidden_width``
    units and a linear output layer."""

    frequencies: int
    hidden_width: int
    hidden_layers: int
    in_features: int = 2
    out_features: int = 3

    @property
    def encoded_features(self) -> int:
        """Width of the frequency encoding: a sine and a cosine per octave and coordinate."""
        return 2 * self.in_features * self.frequencies

    def layer_shapes(self) -> list[tuple[int, int]]:
        """Shape (out, in + 1) of each linear layer's weight, bias as the last column."""
        dims = [self.encoded_features] + [self.hidden_width] * self.hidden_layers + [self.out_features]
        return [(dims[i + 1], dims[i] + 1) for i in range(len(dims) - 1)]

    def parameter_count(self) -> int:
        """Number of weights and biases in the network."""
        return sum(o * i for o, i in self.layer_shapes())

    def to_body(self) -> dict[str, Any]:
        return {
            "encoding": "frequency",
            "activation": "relu",
            "frequencies": self.frequencies,
            "hidden_width": self.hidden_width,
            "hidden_layers": self.hidden_layers,
            "in_features": self.in_features,
            "out_features": self.out_features,
        }

    @classmethod
    def from_body(cls, obj: Any, where: str) -> Architecture:
        """Validate an architecture map. Only the field SPEC.md defines, (x, y) to
        RGB, is accepted: another ``in_features`` or ``out_features`` would open
        and then fail deep inside rendering, so it is refused here, at open."""
        _expect(isinstance(obj, dict), where, "an architecture map")
        _expect(obj.get("encoding") == "frequency", where, "encoding 'frequency'")
        _expect(obj.get("activation") == "relu", where, "activation 'relu'")
        return cls(
            frequencies=_int(obj, "frequencies", where, 1, MAX_FREQUENCIES),
            hidden_width=_int(obj, "hidden_width", where, 1, MAX_WIDTH),
            hidden_layers=_int(obj, "hidden_layers", where, 0, MAX_LAYERS),
            in_features=_defined(obj, "in_features", IN_FEATURES, "(x, y) coordinates", where),
            out_features=_defined(obj, "out_features", OUT_FEATURES, "RGB values", where),
        )

    def grid_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The field's latent grids: none (its input is the frequency encoding)."""
        return []

    def motion_shape(self, width: int, height: int) -> None:
        """The field's motion grid: none (only the latent field's P-frames move)."""
        return None

    def matrix_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The field's parameter matrices, as an I-frame stores them: its layers (any frame size)."""
        return self.layer_shapes()

    def factor_shapes(self, rank: int, width: int, height: int) -> list[tuple[int, int]]:
        """A P-frame's factor shapes at ``rank``: A (rank, in + 1) of every layer, then B (out, rank)."""
        shapes = self.layer_shapes()
        return [(rank, i) for _, i in shapes] + [(o, rank) for o, _ in shapes]


@dataclass(frozen=True)
class LatentArchitecture:
    """The latent-grid field (format version 4): ``levels`` grids of one latent each,
    level l of ceil(H / 2^l) x ceil(W / 2^l) values for an H x W stream, upsampled
    bicubically to the query point, then a ReLU MLP of ``hidden_layers`` layers of
    ``hidden_width`` units from the ``levels`` latents to RGB (SPEC.md, section 3).

    From version 6, ``motion_block`` B > 0 gives every P-frame a motion grid: one
    displacement (dy, dx) per B x B pixels, by which it warps its reference's
    grids before their update (SPEC.md, section 4.1); 0 is no motion."""

    levels: int
    hidden_width: int
    hidden_layers: int
    motion_block: int = 0

    def motion_shape(self, width: int, height: int) -> tuple[int, int] | None:
        """(rows, columns) of a P-frame's motion grid, its dy rows above its dx rows:
        (2 ceil(H / B), ceil(W / B)); None without motion."""
        if not self.motion_block:
            return None
        return 2 * -(-height // self.motion_block), -(-width // self.motion_block)

    def grid_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """(rows, columns) of each level's grid for a ``width`` x ``height`` stream, finest first."""
        return [(-(-height // (1 << level)), -(-width // (1 << level))) for level in range(self.levels)]

    def layer_shapes(self) -> list[tuple[int, int]]:
        """Shape (out, in + 1) of each linear layer's weight, bias as the last column."""
        dims = [self.levels] + [self.hidden_width] * self.hidden_layers + [OUT_FEATURES]
        return [(dims[i + 1], dims[i] + 1) for i in range(len(dims) - 1)]

    def matrix_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The field's parameter matrices, as an I-frame stores them: every grid, then every layer."""
        return self.grid_shapes(width, height) + self.layer_shapes()

    def factor_shapes(self, rank: int, width: int, height: int) -> list[tuple[int, int]]:
        """A P-frame's factor shapes at ``rank``: A (r, columns) of every matrix, then B (rows, r),
        where a matrix's own rank r is ``rank`` capped at its smaller side."""
        shapes = self.matrix_shapes(width, height)
        ranks = [min(rank, rows, columns) for rows, columns in shapes]
        return [(r, c) for r, (_, c) in zip(ranks, shapes)] + [(rows, r) for r, (rows, _) in zip(ranks, shapes)]

    def to_body(self) -> dict[str, Any]:
        return {
            "encoding": "latent",
            "activation": "relu",
            "levels": self.levels,
            "hidden_width": self.hidden_width,
            "hidden_layers": self.hidden_layers,
            "in_features": IN_FEATURES,
            "out_features": OUT_FEATURES,
            **({"motion_block": self.motion_block} if self.motion_block else {}),
        }

    @classmethod
    def from_body(cls, obj: dict, where: str, version: int) -> LatentArchitecture:
        """Validate a latent architecture map; ``motion_block`` only from version 6."""
        _expect(obj.get("activation") == "relu", where, "activation 'relu'")
        _defined(obj, "in_features", IN_FEATURES, "(x, y) coordinates", where)
        _defined(obj, "out_features", OUT_FEATURES, "RGB values", where)
        motion_block = 0
        if "motion_block" in obj:
            _expect(version >= 6, where, f"no 'motion_block' in a version {version} header (motion came in version 6)")
            motion_block = _int(obj, "motion_block", where, 1, MAX_DIMENSION)
        return cls(
            levels=_int(obj, "levels", where, 1, MAX_LEVELS),
            hidden_width=_int(obj, "hidden_width", where, 1, MAX_WIDTH),
            hidden_layers=_int(obj, "hidden_layers", where, 0, MAX_LAYERS),
            motion_block=motion_block,
        )


#: The fields a stream may hold: the frequency-encoded MLP, or (version 4) latent grids.
FieldArchitecture = Architecture | LatentArchitecture


def architecture_from_body(obj: Any, where: str, version: int) -> FieldArchitecture:
    """The header's architecture map: ``encoding`` 'frequency', or 'latent' from version 4."""
    _expect(isinstance(obj, dict), where, "an architecture map")
    if obj.get("encoding") == "latent" and version >= 4:
        return LatentArchitecture.from_body(obj, where, version)
    _expect(obj.get("encoding") == "frequency", where,
            "encoding 'frequency'" + (" or 'latent'" if version >= 4 else f" (version {version} has no other)"))
    return Architecture.from_body(obj, where)


def parameter_count(architecture: FieldArchitecture, width: int, height: int) -> int:
    """Values of a ``width`` x ``height`` stream's field: what its I-frames store."""
    return sum(rows * columns for rows, columns in architecture.matrix_shapes(width, height))


@dataclass(frozen=True)
class Coding:
    """How a stream stores weights: the tensor format of I-frame weights and of
    P-frame factors (``float32``, ``float16``, ``int2`` ... ``int8``), and the
    codec that compresses tensor data (``"deflate"`` or ``None``)."""

    iframe: str = "float32"
    pframe: str = "float32"
    codec: str | None = None

    def to_body(self) -> dict[str, Any]:
        return {"iframe": self.iframe, "pframe": self.pframe, "codec": self.codec}

    @classmethod
    def from_body(cls, obj: Any, where: str) -> Coding:
        _expect(isinstance(obj, dict), where, "a coding map")
        for key in ("iframe", "pframe"):
            _expect(isinstance(obj.get(key), str) and is_tensor_format(obj[key]), where,
                    f"{key!r} a tensor format (float32, float16, int2 ... int8), got {obj.get(key)!r}")
        codec = obj.get("codec")
        _expect(codec is None or _name_in(codec, CODECS), where, f"codec nil or one of {CODECS}, got {codec!r}")
        return cls(obj["iframe"], obj["pframe"], codec)


@dataclass(frozen=True)
class StepCodes:
    """The step codes (``nfcodec.coding.steps``) of every coded tensor of a version 5
    stream, given once in its header: an I-frame's parameter matrices, in their order,
    and a P-frame's tensors: its motion grid first where the field has one (version 6),
    then its factors, A of every matrix then B of every matrix."""

    iframe: tuple[int, ...]
    pframe: tuple[int, ...]

    def to_body(self) -> dict[str, Any]:
        return {"iframe": list(self.iframe), "pframe": list(self.pframe)}

    @classmethod
    def from_body(cls, obj: Any, matrices: int, motion: bool, where: str) -> StepCodes:
        """Validate the header's ``steps`` map for a field of ``matrices`` parameter matrices
        (and a motion grid, with ``motion``)."""
        _expect(isinstance(obj, dict), where, "a steps map")
        codes = []
        for key, count in (("iframe", matrices), ("pframe", 2 * matrices + motion)):
            listed = obj.get(key)
            _expect(isinstance(listed, list) and len(listed) == count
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
        """The format version a stream with this header is written in: 9 with step codes
        and motion, 5 with step codes alone, 2 with a coding, 4 with neither."""
        if self.coding is not None:
            return 2
        if self.steps is None:
            return 4
        return 9 if self.architecture.motion_shape(self.width, self.height) else 5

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
        """Validate a header body of format ``version`` (the preamble's): version 1
        has ``dtype`` and no ``coding``, version 2 ``coding`` and no ``dtype``,
        versions 3 to 9 neither (and cap the values of a frame, :data:`MAX_VALUES`);
        versions 5 to 9 have ``steps``; only versions 4 to 9 may hold the latent-grid field,
        and versions 6 to 9 are the latent field with motion."""
        keys = {"width", "height", "fps", "mode", "rank", "architecture", "encoder"}
        body = _body(obj, cls.type, keys, where)
        coding = _coding(body, version, where)
        fps = body["fps"]
        _expect(
            isinstance(fps, list) and len(fps) == 2 and all(type(n) is int and 0 < n < 1 << 31 for n in fps),
            where,
            f"fps as [numerator, denominator] of positive integers, got {fps!r}",
        )
        _expect(_name_in(body["mode"], MODES), where, f"mode in {MODES}, got {body['mode']!r}")
        _expect(isinstance(body["encoder"], str), where, "encoder as a string")
        settings = body.get("settings", {})
        _expect(
            isinstance(settings, dict)
            and all(isinstance(k, str) and (v is None or isinstance(v, (bool, int, float, str))) for k, v in settings.items()),
            where,
            "settings as a map of names to plain values",
        )
        width = _int(body, "width", where, 1, MAX_DIMENSION)
        height = _int(body, "height", where, 1, MAX_DIMENSION)
        _expect(width * height <= MAX_PIXELS, where, f"at most {MAX_PIXELS} pixels a frame, got {width}x{height}")
        architecture = architecture_from_body(body["architecture"], f"{where}, architecture", version)
        _expect(version < 6 or architecture.motion_shape(width, height) is not None, where,
                f"a latent field with a 'motion_block' in a version {version} header (version 5 has no motion)")
        steps = None
        if version >= 5:
            _expect("steps" in body, where, f"'steps' in a version {version} header")
            steps = StepCodes.from_body(body["steps"], len(architecture.matrix_shapes(width, height)),
                                        architecture.motion_shape(width, height) is not None, f"{where}, steps")
        header = cls(
            width=width,
            height=height,
            fps=(fps[0], fps[1]),
            mode=body["mode"],
            rank=_int(body, "rank", where, 1, MAX_RANK),
            architecture=architecture,
            coding=coding,
            steps=steps,
            encoder=body["encoder"],
            settings=settings,
        )
        if version >= 3:
            factors = header.architecture.factor_shapes(header.rank, width, height)
            factors += [header.architecture.motion_shape(width, height) or (0, 0)]
            values = max(parameter_count(header.architecture, width, height), sum(r * c for r, c in factors))
            _expect(values <= MAX_VALUES, where, f"a field and rank of at most {MAX_VALUES} values a frame, got {values}")
        return header


def _coding(body: dict, version: int, where: str) -> Coding | None:
    """The header's coding, in the form its format version has (SPEC.md, section 8)."""
    if version >= 3:
        _expect("coding" not in body and "dtype" not in body, where, f"no 'coding' or 'dtype' in a version {version} header")
        return None
    if version == 1:  # one float dtype for every tensor, uncompressed
        _expect("coding" not in body, where, "no 'coding' in a version 1 header (it has 'dtype')")
        dtype = body.get("dtype")
        _expect(_name_in(dtype, ("float32", "float16")), where, f"a version 1 'dtype' float32 or float16, got {dtype!r}")
        return Coding(dtype, dtype, None)
    _expect("dtype" not in body, where, f"no 'dtype' in a version {version} header (it has 'coding')")
    _expect("coding" in body, where, f"'coding' in a version {version} header")
    return Coding.from_body(body["coding"], f"{where}, coding")


def _tensors(obj: Any, shapes: list[tuple[int, ...]], where: str) -> list[np.ndarray]:
    _expect(isinstance(obj, list) and len(obj) == len(shapes), where, f"a list of {len(shapes)} tensors")
    arrays = []
    for i, (item, shape) in enumerate(zip(obj, shapes)):
        array = decode_tensor(item, f"{where}[{i}]")
        _expect(array.shape == shape, f"{where}[{i}]", f"shape {list(shape)}, got {list(array.shape)}")
        _expect(bool(np.isfinite(array).all()), f"{where}[{i}]", "finite values")
        arrays.append(array)
    return arrays


def _stream_steps(header: Header, kind: str) -> tuple[int, ...] | None:
    """The step codes a version 5 ``header`` gives the tensors of a ``kind`` record; None before version 5."""
    return None if header.steps is None else getattr(header.steps, kind)


def _code(arrays: list[np.ndarray], steps: list[int] | None, stream_steps: tuple[int, ...] | None,
          where: str, nibbles: bool = False, predicted: int = 0,
          packed: entropy.DecayCodes | None = None) -> list[bytes]:
    """:func:`~nfcodec.coding.priors.code_tensors` of ``arrays`` on the stream's step codes
    ``stream_steps`` under one peak (version 5 on), which ``steps`` must equal where given, or
    on the record's own ``steps``, each tensor with its own prior (versions 3 and 4)."""
    if stream_steps is not None:
        if steps is not None and tuple(steps) != stream_steps:
            raise ValueError(f"{where}: step codes {list(steps)} differ from the stream's {list(stream_steps)}")
        steps = list(stream_steps)
    if steps is None:
        raise ValueError(f"{where}: a record needs one step code per tensor")
    return code_tensors(arrays, steps, stream_steps is not None, where, nibbles, predicted, packed)


def _decay_codes(version: int) -> entropy.DecayCodes | None:
    """How a P-frame of format ``version`` codes its decays: in its rANS stream from version 8,
    with contexts from version 9."""
    return entropy.CONTEXT_CODES if version >= 9 else entropy.PLAIN_CODES if version >= 8 else None


def pframe_contexts(header: Header) -> bool:
    """Whether the P-frames of a stream with ``header`` may code their tensors by contexts (version 9)."""
    codes = _decay_codes(header.version)
    return codes is not None and codes.contexts


def predicted_grids(header: Header, version: int | None = None) -> int:
    """How many leading tensors of an I-frame of a stream with ``header``, written in format
    ``version`` (by default the one ``header`` is written in), are coded as prediction
    residuals: a version 7 to 9 stream's latent grids, none before."""
    version = header.version if version is None else version
    return len(header.architecture.grid_shapes(header.width, header.height)) if version >= 7 else 0


def _array(obj: Any, kind: int, lengths: tuple[int, ...], where: str) -> list:
    """A version 3 body: an array of one of ``lengths`` whose first element is ``kind``."""
    _expect(isinstance(obj, list) and len(obj) in lengths and obj[0] == kind and type(obj[0]) is int, where,
            f"a record array of kind {kind} with {' or '.join(map(str, lengths))} elements")
    return obj


@dataclass
class IFrame:
    """A key frame: the whole field, its parameter matrices in the order of
    ``matrix_shapes`` (the latent field's grids, then every layer's (out, in + 1) weight).

    ``steps`` are the matrices' step codes (``nfcodec.coding.steps``): versions
    3 to 5 store each rounded to its grid (in version 5 they must be the header's,
    or None for those); versions 1 and 2 ignore them.
    """

    type: ClassVar[str] = "iframe"
    frame: int
    layers: list[np.ndarray] = field(repr=False)
    steps: list[int] | None = None

    def to_body(self, header: Header, version: int | None = None) -> Any:
        """The body of a stream with ``header``, in format ``version`` (by default the one
        ``header`` is written in): the version 2 map under its ``coding``, or an array."""
        coding = header.coding
        if coding is None:
            return [IFRAME_KIND, self.frame, *_code(self.layers, self.steps, _stream_steps(header, self.type),
                                                    f"frame {self.frame}", predicted=predicted_grids(header, version))]
        layers = [encode_tensor(w, coding.iframe, 0, coding.codec) for w in self.layers]
        return {"type": self.type, "frame": self.frame, "layers": layers}

    @classmethod
    def from_body(cls, obj: Any, header: Header, where: str, version: int | None = None) -> IFrame:
        """Validate an I-frame body of a stream with ``header``, written in format ``version``
        (by default the one ``header`` is written in: from version 7 its grids are predicted)."""
        version = header.version if version is None else version
        shapes = header.architecture.matrix_shapes(header.width, header.height)
        if header.coding is None:
            body = _array(obj, IFRAME_KIND, (4,), where)
            frame = _int({"frame": body[1]}, "frame", where, 0, 1 << 40)
            layers, steps = decode_tensors(body[2], body[3], shapes, _stream_steps(header, cls.type), where,
                                    predicted=predicted_grids(header, version))
            return cls(frame, layers, steps)
        body = _body(obj, cls.type, {"frame", "layers"}, where)
        frame = _int(body, "frame", where, 0, 1 << 40)
        layers = _tensors(body["layers"], shapes, f"{where}, layers")
        return cls(frame=frame, layers=layers)


@dataclass
class PFrame:
    """A predicted frame: LoRA factors per parameter matrix, applied on top of frame ``ref``
    (whose grids ``motion``, where the field has a motion grid, warps first).

    A matrix's update is ``lora_B @ lora_A / r``, r its factors' rank: ``lora_A``
    is (r, columns) and ``lora_B`` (rows, r), r = ``rank`` for the frequency
    field's layers, capped at the matrix's smaller side for the latent field
    (``factor_shapes``). Rank 0 is no update: the frame repeats ``ref``.
    Version 2's integer formats scale A per row and B per column, one scale per
    rank channel; versions 3 to 6 round each tensor to the grid of its step code in
    ``steps`` (the motion grid, A of every matrix, then B of every matrix; from version 5
    the header's). A rank-0 frame has no motion either.
    """

    type: ClassVar[str] = "pframe"
    frame: int
    ref: int
    rank: int
    lora_A: list[np.ndarray] = field(repr=False)
    lora_B: list[np.ndarray] = field(repr=False)
    steps: list[int] | None = None
    #: Version 6: the (dy, dx) grid of ``motion_shape``, in pixels; None without motion or at rank 0.
    motion: np.ndarray | None = field(default=None, repr=False)

    def tensors(self) -> list[np.ndarray]:
        """The coded tensors, in the stream's order: the motion grid (if any), A of every matrix, B of every matrix."""
        return ([] if self.motion is None else [self.motion]) + [*self.lora_A, *self.lora_B]

    def to_body(self, header: Header, version: int | None = None) -> Any:
        """The body of a stream with ``header``, in format ``version`` (by default the one
        ``header`` is written in): the version 2 map under its ``coding``, or an array."""
        version = header.version if version is None else version
        coding = header.coding
        if coding is None:
            head = [PFRAME_KIND, self.frame, self.frame - self.ref, self.rank]
            if not self.rank:
                return head
            moves = header.architecture.motion_shape(header.width, header.height) is not None
            if moves != (self.motion is not None):
                raise ValueError(f"frame {self.frame}: a P-frame of this stream has {'a' if moves else 'no'} motion grid")
            return head + _code(self.tensors(), self.steps, _stream_steps(header, self.type), f"frame {self.frame}",
                                version >= 7, packed=_decay_codes(version))
        return {
            "type": self.type,
            "frame": self.frame,
            "ref": self.ref,
            "rank": self.rank,
            "lora_A": [encode_tensor(a, coding.pframe, 0, coding.codec) for a in self.lora_A] if self.rank else [],
            "lora_B": [encode_tensor(b, coding.pframe, 1, coding.codec) for b in self.lora_B] if self.rank else [],
        }

    @classmethod
    def from_body(cls, obj: Any, header: Header, where: str, version: int | None = None) -> PFrame:
        """Validate a P-frame body of a stream with ``header``, written in format ``version``
        (by default the one ``header`` is written in: versions 6 to 9 differ in their priors)."""
        version = header.version if version is None else version
        shapes = header.architecture.matrix_shapes(header.width, header.height)
        if header.coding is None:
            coded_length = 5 if version >= 8 else 6
            body = _array(obj, PFRAME_KIND, (4, coded_length), where)
            fields = {"frame": body[1], "distance": body[2], "rank": body[3]}
            frame = _int(fields, "frame", where, 1, 1 << 40)
            ref = frame - _int(fields, "distance", where, 1, frame)
            rank = _int(fields, "rank", where, 0, header.rank)
            _expect((len(body) == 4) == (rank == 0), where, f"4 elements for rank 0, {coded_length} for a rank above 0")
            if rank == 0:
                return cls._repeat(frame, ref, shapes)
            motion_shape = header.architecture.motion_shape(header.width, header.height)
            coded = [] if motion_shape is None else [motion_shape]
            coded += header.architecture.factor_shapes(rank, header.width, header.height)
            if version >= 8:
                tensors, steps = decode_packed(body[4], coded, _stream_steps(header, cls.type), where, _decay_codes(version))
            else:
                tensors, steps = decode_tensors(body[4], body[5], coded, _stream_steps(header, cls.type), where, version >= 7)
            motion = tensors.pop(0) if motion_shape is not None else None
            return cls(frame, ref, rank, tensors[:len(shapes)], tensors[len(shapes):], steps, motion)
        body = _body(obj, cls.type, {"frame", "ref", "rank", "lora_A", "lora_B"}, where)
        frame = _int(body, "frame", where, 1, 1 << 40)
        ref = _int(body, "ref", where, 0, frame - 1)
        rank = _int(body, "rank", where, 0, header.rank)
        if rank == 0:  # a repeat of the reference: no factors at all
            _expect(body["lora_A"] == [] and body["lora_B"] == [], where, "empty factor lists for rank 0")
            return cls._repeat(frame, ref, shapes)
        lora_A = _tensors(body["lora_A"], [(rank, i) for _, i in shapes], f"{where}, lora_A")
        lora_B = _tensors(body["lora_B"], [(o, rank) for o, _ in shapes], f"{where}, lora_B")
        return cls(frame=frame, ref=ref, rank=rank, lora_A=lora_A, lora_B=lora_B)

    @classmethod
    def _repeat(cls, frame: int, ref: int, shapes: list[tuple[int, int]]) -> PFrame:
        return cls(frame, ref, 0, [np.zeros((0, i), np.float32) for _, i in shapes],
                   [np.zeros((o, 0), np.float32) for o, _ in shapes])


@dataclass(frozen=True)
class IndexEntry:
    """Where frame ``frame`` lives: byte offset of its record, its kind, and
    the frame it builds on (``None`` for an I-frame)."""

    frame: int
    offset: int
    kind: str
    ref: int | None
    size: int


@dataclass
class Index:
    """The last record: one entry per frame, in frame order."""

    type: ClassVar[str] = "index"
    entries: list[IndexEntry]

    def to_body(self, version: int = 3) -> Any:
        if version >= 9:
            return [INDEX_KIND, b"".join(_index_entry_v9(e.size, 0 if e.ref is None else e.frame - e.ref)
                                         for e in self.entries)]
        if version >= 7:
            return [INDEX_KIND, b"".join(leb128(e.size) + leb128(0 if e.ref is None else e.frame - e.ref)
                                         for e in self.entries)]
        if version >= 3:
            return [INDEX_KIND, [[e.offset, e.size, 0 if e.ref is None else e.frame - e.ref] for e in self.entries]]
        rows = [[e.frame, e.offset, e.size, e.kind, e.ref] for e in self.entries]
        return {"type": self.type, "entries": rows}

    @staticmethod
    def is_index(obj: Any, version: int) -> bool:
        """Whether a decoded body is an index record of format ``version``."""
        if version >= 3:
            return isinstance(obj, list) and len(obj) == 2 and type(obj[0]) is int and obj[0] == INDEX_KIND
        return isinstance(obj, dict) and obj.get("type") == Index.type

    @classmethod
    def from_body(cls, obj: Any, where: str, version: int = 3, first: int = 0) -> Index:
        """Validate an index body of format ``version``. From version 7 it lists sizes alone:
        the records lie end to end from byte ``first`` (where the header record ends)."""
        if version >= 7:
            _expect(cls.is_index(obj, version) and isinstance(obj[1], bytes), where, f"an index array [{INDEX_KIND}, bin]")
            rows = _index_rows(obj[1], first, where, folded=version >= 9)
        elif version >= 3:
            _expect(cls.is_index(obj, version), where, f"an index array [{INDEX_KIND}, entries]")
            rows = [_index_row_v3(i, row, f"{where}, entry {i}") for i, row in enumerate(_list(obj[1], where))]
        else:
            body = _body(obj, cls.type, {"entries"}, where)
            rows = _list(body["entries"], where)
        entries = []
        for i, row in enumerate(rows):
            here = f"{where}, entry {i}"
            _expect(isinstance(row, list) and len(row) == 5, here, "[frame, offset, size, kind, ref]")
            frame, offset, size, kind, ref = row
            _expect(frame == i and type(frame) is int, here, f"frame {i}")
            _expect(type(offset) is int and offset >= 0, here, "a non-negative offset")
            _expect(type(size) is int and size > 0, here, "a positive record size")
            _expect(_name_in(kind, KINDS), here, f"kind in {KINDS}")
            if kind == "iframe":
                _expect(ref is None, here, "no reference for an I-frame")
            else:
                _expect(type(ref) is int and 0 <= ref < frame, here, "a reference to an earlier frame")
            entries.append(IndexEntry(frame, offset, kind, ref, size))
        return cls(entries)


def _list(obj: Any, where: str) -> list:
    _expect(isinstance(obj, list), where, "entries as a list")
    return obj


def _index_rows(data: bytes, first: int, where: str, folded: bool) -> list[list]:
    """Version 7 to 9 index rows as version 2 rows [frame, offset, size, kind, ref], each
    record starting where the one before ends: per frame two LEB128s, size and distance
    (versions 7 and 8), or with ``folded`` (version 9) :func:`_index_entry_v9`."""
    rows, at, offset = [], 0, first
    while at < len(data):
        here = f"{where}, entry {len(rows)}"
        value, at = read_leb128(data, at, 5 if folded else 4, here)
        size, listed = (value >> 1, not value & 1) if folded else (value, True)  # else distance 1
        distance = 1
        if listed:
            _expect(at < len(data), here, "a distance after the size, found the end of the index")
            distance, at = read_leb128(data, at, 4, here)
            _expect(not folded or distance != 1, here, "a distance other than 1 after an even size (1 is in the size)")
        rows.append(_index_row_v3(len(rows), [offset, size, distance], here))
        offset += size
    return rows


def _index_entry_v9(size: int, distance: int) -> bytes:
    """A version 9 index entry: 2 x size + 1 for a P-frame on the frame before (distance 1),
    else 2 x size and then the distance (0 for an I-frame), each a LEB128."""
    return leb128(2 * size + 1) if distance == 1 else leb128(2 * size) + leb128(distance)


def _index_row_v3(frame: int, row: Any, where: str) -> list:
    """A version 3 row [offset, size, distance] as the version 2 row [frame, offset, size, kind, ref]."""
    _expect(isinstance(row, list) and len(row) == 3 and type(row[2]) is int and 0 <= row[2] <= frame, where,
            "[offset, size, distance] with distance in [0, frame]")
    offset, size, distance = row
    return [frame, offset, size, "iframe", None] if distance == 0 else [frame, offset, size, "pframe", frame - distance]
