"""The readers of versions 1 and 2, whose records are msgpack maps (SPEC.md, section 8).
Nothing writes these versions any more; the golden streams (tests/format/golden) hold them in place.

A header says how its tensors are stored (:class:`Coding`); frame records are maps of tensor
maps ``{"dtype", "shape", "data"}``, plus ``"scale"`` and ``"scale_axis"`` for integer tensors
and ``"codec"`` when ``data`` is deflated. Data is the array's bytes in C order, little-endian.
Only the dtypes in :data:`DTYPES` exist; nothing is ever unpickled. Every declared size is
checked against the bytes present (and a compressed size against the bytes it inflates to)
before an array is made.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from ..errors import CorruptRecordError
from .checks import expect, integer, name_in, record_map
from .versions import Features

#: The fixed table of stored dtypes: stream name -> little-endian numpy dtype.
DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"),
    "float16": np.dtype("<f2"),
    "int8": np.dtype("i1"),
}
#: Compressions a tensor's data may use: "deflate" is raw DEFLATE (RFC 1951), zlib's wbits=-15.
CODECS = ("deflate",)

#: Largest number of dimensions a stream tensor may declare.
MAX_NDIM = 4
#: Largest number of elements one stream tensor may declare.
MAX_ELEMENTS = 1 << 28


def is_tensor_format(name: str) -> bool:
    """Whether ``name`` is a storage format: ``float32``, ``float16`` or ``int2`` ... ``int8``."""
    return name in ("float32", "float16") or re.fullmatch(r"int[2-8]", name) is not None


def _inflate(data: bytes, expected: int, where: str) -> bytes:
    """Inflate raw DEFLATE ``data`` that must give exactly ``expected`` bytes, never more."""
    inflater = zlib.decompressobj(wbits=-15)
    try:
        out = inflater.decompress(data, expected)  # at most ``expected`` bytes: no inflation bombs
    except zlib.error as exc:
        raise CorruptRecordError(f"{where}: deflated data is damaged ({exc})") from None
    if len(out) != expected or not inflater.eof or inflater.unused_data:
        raise CorruptRecordError(f"{where}: deflated data does not inflate to exactly {expected} bytes")
    return out


def decode_tensor(obj: Any, where: str) -> np.ndarray:
    """Rebuild a float32 array from a tensor map, checking every declared size.

    ``where`` names the tensor in error messages (record and field).
    """
    keys = set(obj) if isinstance(obj, dict) else set()
    if not {"dtype", "shape", "data"} <= keys <= {"dtype", "shape", "data", "scale", "scale_axis", "codec"}:
        raise CorruptRecordError(f"{where}: expected a tensor map with dtype, shape and data")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in DTYPES:
        raise CorruptRecordError(f"{where}: unknown tensor dtype {dtype!r}")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(type(n) is int and 0 <= n <= MAX_ELEMENTS for n in shape)
    ):
        raise CorruptRecordError(f"{where}: bad tensor shape {shape!r}")
    count = 1
    for n in shape:
        count *= n
    if count > MAX_ELEMENTS:
        raise CorruptRecordError(f"{where}: tensor of {count} elements exceeds the cap {MAX_ELEMENTS}")
    if not isinstance(data, bytes):
        raise CorruptRecordError(f"{where}: expected data as bytes, found {type(data).__name__}")
    size = count * DTYPES[dtype].itemsize
    codec = obj.get("codec")
    if codec is not None:
        if codec not in CODECS if isinstance(codec, str) else True:
            raise CorruptRecordError(f"{where}: unknown codec {codec!r}")
        data = _inflate(data, size, where)
    if len(data) != size:
        raise CorruptRecordError(f"{where}: shape {shape} of {dtype} needs {size} bytes, found {len(data)}")
    array = np.frombuffer(data, dtype=DTYPES[dtype]).reshape(shape).astype(np.float32)
    if dtype == "int8":
        with np.errstate(over="ignore"):  # a finite q x scale beyond float32's range is inf: refused below
            array *= _scale(obj, shape, where)
        if not np.isfinite(array).all():
            raise CorruptRecordError(f"{where}: int8 values times their scales must be finite in float32 "
                                     f"(at most {float(np.finfo(np.float32).max):.6g} in magnitude)")
    elif "scale" in obj or "scale_axis" in obj:
        raise CorruptRecordError(f"{where}: a {dtype} tensor has no scale")
    return array


def _scale(obj: dict, shape: list[int], where: str) -> np.ndarray:
    """The broadcastable float32 scales of an integer tensor."""
    axis, scale = obj.get("scale_axis"), obj.get("scale")
    if type(axis) is not int or not 0 <= axis < len(shape) or not isinstance(scale, bytes):
        raise CorruptRecordError(f"{where}: an int8 tensor needs scale bytes and a scale_axis below {len(shape)}")
    if len(scale) != 4 * shape[axis]:
        raise CorruptRecordError(f"{where}: {shape[axis]} scales need {4 * shape[axis]} bytes, found {len(scale)}")
    values = np.frombuffer(scale, "<f4")
    if not np.isfinite(values).all():
        raise CorruptRecordError(f"{where}: scales must be finite")
    broadcast = [1] * len(shape)
    broadcast[axis] = -1
    return values.astype(np.float32).reshape(broadcast)


@dataclass(frozen=True)
class Coding:
    """How a version 1 or 2 stream stores weights: the tensor format of I-frame weights and of
    P-frame factors (``float32``, ``float16``, ``int2`` ... ``int8``), and the codec that
    compresses tensor data (``"deflate"`` or ``None``)."""

    iframe: str = "float32"
    pframe: str = "float32"
    codec: str | None = None

    def to_body(self) -> dict[str, Any]:
        return {"iframe": self.iframe, "pframe": self.pframe, "codec": self.codec}

    @classmethod
    def from_body(cls, obj: Any, where: str) -> Coding:
        expect(isinstance(obj, dict), where, "a coding map")
        for key in ("iframe", "pframe"):
            expect(isinstance(obj.get(key), str) and is_tensor_format(obj[key]), where,
                   f"{key!r} a tensor format (float32, float16, int2 ... int8), got {obj.get(key)!r}")
        codec = obj.get("codec")
        expect(codec is None or name_in(codec, CODECS), where, f"codec nil or one of {CODECS}, got {codec!r}")
        return cls(obj["iframe"], obj["pframe"], codec)


def header_coding(body: dict, row: Features, where: str) -> Coding | None:
    """The header's coding, in the form of its version's ``row``: a ``dtype`` (version 1), a
    ``coding`` map (version 2), or neither (entropy-coded tensors)."""
    version = row.version
    if row.header_coding is None:
        expect("coding" not in body and "dtype" not in body, where, f"no 'coding' or 'dtype' in a version {version} header")
        return None
    if row.header_coding == "dtype":  # one float dtype for every tensor, uncompressed
        expect("coding" not in body, where, f"no 'coding' in a version {version} header (it has 'dtype')")
        dtype = body.get("dtype")
        expect(name_in(dtype, ("float32", "float16")), where, f"a version 1 'dtype' float32 or float16, got {dtype!r}")
        return Coding(cast(str, dtype), cast(str, dtype), None)
    expect("dtype" not in body, where, f"no 'dtype' in a version {version} header (it has 'coding')")
    expect("coding" in body, where, f"'coding' in a version {version} header")
    return Coding.from_body(body["coding"], f"{where}, coding")


def tensors(obj: Any, shapes: Sequence[tuple[int, ...]], where: str) -> list[np.ndarray]:
    """The float32 arrays of a list of tensor maps, of ``shapes``, every value finite."""
    expect(isinstance(obj, list) and len(obj) == len(shapes), where, f"a list of {len(shapes)} tensors")
    arrays = []
    for i, (item, shape) in enumerate(zip(obj, shapes)):
        array = decode_tensor(item, f"{where}[{i}]")
        expect(array.shape == shape, f"{where}[{i}]", f"shape {list(shape)}, got {list(array.shape)}")
        expect(bool(np.isfinite(array).all()), f"{where}[{i}]", "finite values")
        arrays.append(array)
    return arrays


def iframe_map(obj: Any, shapes: Sequence[tuple[int, ...]], where: str) -> tuple[int, list[np.ndarray]]:
    """(frame, matrices) of a version 1 or 2 I-frame map."""
    body = record_map(obj, "iframe", {"frame", "layers"}, where)
    return integer(body, "frame", where, 0, 1 << 40), tensors(body["layers"], shapes, f"{where}, layers")


def pframe_map(obj: Any, shapes: list[tuple[int, int]], rank_cap: int,
               where: str) -> tuple[int, int, int, list[np.ndarray] | None, list[np.ndarray] | None]:
    """(frame, ref, rank, lora_A, lora_B) of a version 1 or 2 P-frame map; the factors None at rank 0."""
    body = record_map(obj, "pframe", {"frame", "ref", "rank", "lora_A", "lora_B"}, where)
    frame = integer(body, "frame", where, 1, 1 << 40)
    ref = integer(body, "ref", where, 0, frame - 1)
    rank = integer(body, "rank", where, 0, rank_cap)
    if rank == 0:  # a repeat of the reference: no factors at all
        expect(body["lora_A"] == [] and body["lora_B"] == [], where, "empty factor lists for rank 0")
        return frame, ref, 0, None, None
    lora_A = tensors(body["lora_A"], [(rank, i) for _, i in shapes], f"{where}, lora_A")
    lora_B = tensors(body["lora_B"], [(o, rank) for o, _ in shapes], f"{where}, lora_B")
    return frame, ref, rank, lora_A, lora_B


def is_index_map(obj: Any) -> bool:
    """Whether a decoded body is a version 1 or 2 index map."""
    return isinstance(obj, dict) and obj.get("type") == "index"


def index_map_rows(obj: Any, where: str) -> list:
    """The rows [frame, offset, size, kind, ref] of a version 1 or 2 index map."""
    body = record_map(obj, "index", {"entries"}, where)
    expect(isinstance(body["entries"], list), where, "entries as a list")
    return body["entries"]


def map_split(body: Any) -> tuple[int, int]:
    """(scale bytes, data bytes) of a version 1 or 2 frame map's tensors."""
    maps = [t for key in ("layers", "lora_A", "lora_B") for t in (body.get(key) or []) if isinstance(t, dict)]
    return (sum(len(t.get("scale", b"")) for t in maps), sum(len(t.get("data", b"")) for t in maps))
