"""Tensors as msgpack maps, stored as float32, float16 or quantised integers,
optionally deflated (SPEC.md, "Tensor").

A map is ``{"dtype", "shape", "data"}``, plus ``"scale"`` and ``"scale_axis"``
for integer tensors and ``"codec"`` when ``data`` is compressed. Data is the
array's bytes in C order, little-endian. Only the dtypes in :data:`DTYPES`
exist; nothing is ever unpickled. Every declared size is checked against the
bytes present (and a compressed size against the bytes it inflates to) before
an array is made.
"""

from __future__ import annotations

import re
import zlib
from typing import Any

import numpy as np

from ..errors import CorruptRecordError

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


def quantize(array: np.ndarray, bits: int, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric quantisation to ``bits``-bit integers with one float32 scale per
    index along ``axis``: values become round(x / scale), |q| <= 2^(bits-1) - 1."""
    levels = (1 << (bits - 1)) - 1
    other = tuple(d for d in range(array.ndim) if d != axis)
    peak = np.abs(array).max(axis=other) if array.size else np.zeros(array.shape[axis], np.float32)
    scale = np.where(peak > 0, peak / levels, 1.0).astype(np.float32)
    shape = [1] * array.ndim
    shape[axis] = -1
    q = np.clip(np.rint(array / scale.reshape(shape)), -levels, levels).astype(np.int8)
    return q, scale


def encode_tensor(array: np.ndarray, fmt: str = "float32", scale_axis: int = 0, codec: str | None = None) -> dict[str, Any]:
    """Return the msgpack map that stores ``array`` in format ``fmt`` (see
    :func:`is_tensor_format`); integer formats keep one scale per index of
    ``scale_axis``; ``codec="deflate"`` compresses the data."""
    if not is_tensor_format(fmt):
        raise ValueError(f"unknown tensor format {fmt!r}; expected float32, float16 or int2 ... int8")
    obj: dict[str, Any] = {"shape": list(array.shape)}
    if fmt.startswith("int"):
        q, scale = quantize(np.asarray(array, np.float32), int(fmt[3:]), scale_axis)
        obj.update(dtype="int8", scale=scale.astype("<f4").tobytes(), scale_axis=scale_axis)
        data = q.tobytes()
    else:
        obj["dtype"] = fmt
        data = np.ascontiguousarray(array, dtype=DTYPES[fmt]).tobytes()
    if codec is not None:
        if codec not in CODECS:
            raise ValueError(f"unknown codec {codec!r}; expected one of {CODECS}")
        obj["codec"] = codec
        data = zlib.compress(data, 9, wbits=-15)
    obj["data"] = data
    return obj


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
