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

from ..errors import CorruptRecordError
from .tensors import CODECS, decode_tensor, encode_tensor, is_tensor_format

MODES = ("sequential", "independent")
KINDS = ("iframe", "pframe")
MAX_DIMENSION = 1 << 15
MAX_PIXELS = 1 << 26
MAX_LAYERS = 64
MAX_WIDTH = 1 << 14
MAX_FREQUENCIES = 32
MAX_RANK = 4096
#: The only field SPEC.md defines maps (x, y) to (R, G, B).
IN_FEATURES = 2
OUT_FEATURES = 3


def _expect(cond: bool, where: str, what: str) -> None:
    if not cond:
        raise CorruptRecordError(f"{where}: expected {what}")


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
class Header:
    """The first record: what a decoder needs before any frame."""

    type: ClassVar[str] = "header"
    width: int
    height: int
    fps: tuple[int, int]
    mode: str
    rank: int
    architecture: Architecture
    coding: Coding = Coding()
    encoder: str = ""
    #: How the encoder was set up (preset, seed, ...): informational, used to resume an encode.
    settings: dict[str, Any] = field(default_factory=dict)

    def to_body(self) -> dict[str, Any]:
        body = {
            "type": self.type,
            "width": self.width,
            "height": self.height,
            "fps": list(self.fps),
            "mode": self.mode,
            "rank": self.rank,
            "architecture": self.architecture.to_body(),
            "coding": self.coding.to_body(),
            "encoder": self.encoder,
        }
        if self.settings:
            body["settings"] = dict(self.settings)
        return body

    @classmethod
    def from_body(cls, obj: Any, where: str, version: int = 2) -> Header:
        """Validate a header body of format ``version`` (the preamble's): version 1
        has ``dtype`` and no ``coding``, version 2 ``coding`` and no ``dtype``."""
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
        return cls(
            width=width,
            height=height,
            fps=(fps[0], fps[1]),
            mode=body["mode"],
            rank=_int(body, "rank", where, 1, MAX_RANK),
            architecture=Architecture.from_body(body["architecture"], f"{where}, architecture"),
            coding=coding,
            encoder=body["encoder"],
            settings=settings,
        )


def _coding(body: dict, version: int, where: str) -> Coding:
    """The header's coding, in the form its format version has (SPEC.md, section 8)."""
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


@dataclass
class IFrame:
    """A key frame: the full network, one (out, in + 1) weight per layer."""

    type: ClassVar[str] = "iframe"
    frame: int
    layers: list[np.ndarray] = field(repr=False)

    def to_body(self, coding: Coding) -> dict[str, Any]:
        layers = [encode_tensor(w, coding.iframe, 0, coding.codec) for w in self.layers]
        return {"type": self.type, "frame": self.frame, "layers": layers}

    @classmethod
    def from_body(cls, obj: Any, header: Header, where: str) -> IFrame:
        body = _body(obj, cls.type, {"frame", "layers"}, where)
        frame = _int(body, "frame", where, 0, 1 << 40)
        layers = _tensors(body["layers"], header.architecture.layer_shapes(), f"{where}, layers")
        return cls(frame=frame, layers=layers)


@dataclass
class PFrame:
    """A predicted frame: LoRA factors per layer, applied on top of frame ``ref``.

    The layer update is ``lora_B @ lora_A / rank``; ``lora_A`` is (rank, in + 1)
    and ``lora_B`` is (out, rank). Rank 0 is no update: the frame repeats ``ref``.
    Integer formats scale A per row and B per column, one scale per rank channel.
    """

    type: ClassVar[str] = "pframe"
    frame: int
    ref: int
    rank: int
    lora_A: list[np.ndarray] = field(repr=False)
    lora_B: list[np.ndarray] = field(repr=False)

    def to_body(self, coding: Coding) -> dict[str, Any]:
        return {
            "type": self.type,
            "frame": self.frame,
            "ref": self.ref,
            "rank": self.rank,
            "lora_A": [encode_tensor(a, coding.pframe, 0, coding.codec) for a in self.lora_A] if self.rank else [],
            "lora_B": [encode_tensor(b, coding.pframe, 1, coding.codec) for b in self.lora_B] if self.rank else [],
        }

    @classmethod
    def from_body(cls, obj: Any, header: Header, where: str) -> PFrame:
        body = _body(obj, cls.type, {"frame", "ref", "rank", "lora_A", "lora_B"}, where)
        frame = _int(body, "frame", where, 1, 1 << 40)
        ref = _int(body, "ref", where, 0, frame - 1)
        rank = _int(body, "rank", where, 0, header.rank)
        shapes = header.architecture.layer_shapes()
        if rank == 0:  # a repeat of the reference: no factors at all
            _expect(body["lora_A"] == [] and body["lora_B"] == [], where, "empty factor lists for rank 0")
            return cls(frame, ref, 0, [np.zeros((0, i), np.float32) for _, i in shapes],
                       [np.zeros((o, 0), np.float32) for o, _ in shapes])
        lora_A = _tensors(body["lora_A"], [(rank, i) for _, i in shapes], f"{where}, lora_A")
        lora_B = _tensors(body["lora_B"], [(o, rank) for o, _ in shapes], f"{where}, lora_B")
        return cls(frame=frame, ref=ref, rank=rank, lora_A=lora_A, lora_B=lora_B)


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

    def to_body(self) -> dict[str, Any]:
        rows = [[e.frame, e.offset, e.size, e.kind, e.ref] for e in self.entries]
        return {"type": self.type, "entries": rows}

    @classmethod
    def from_body(cls, obj: Any, where: str) -> Index:
        body = _body(obj, cls.type, {"entries"}, where)
        rows = body["entries"]
        _expect(isinstance(rows, list), where, "entries as a list")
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
