"""Tensors as msgpack maps: ``{"dtype": str, "shape": [int, ...], "data": bin}``.

Data is the array's bytes in C (row-major) order, little-endian. Only the
dtypes in :data:`DTYPES` exist; nothing is ever unpickled. Every declared
size is checked against the bytes present before an array is made.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import CorruptRecordError

#: The fixed table of tensor dtypes: stream name -> little-endian numpy dtype.
DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"),
    "float16": np.dtype("<f2"),
}

#: Largest number of dimensions a stream tensor may declare.
MAX_NDIM = 4
#: Largest number of elements one stream tensor may declare.
MAX_ELEMENTS = 1 << 28


def encode_tensor(array: np.ndarray, dtype: str = "float32") -> dict[str, Any]:
    """Return the msgpack map that stores ``array`` as ``dtype``."""
    if dtype not in DTYPES:
        raise ValueError(f"unknown tensor dtype {dtype!r}; expected one of {sorted(DTYPES)}")
    data = np.ascontiguousarray(array, dtype=DTYPES[dtype])
    return {"dtype": dtype, "shape": list(data.shape), "data": data.tobytes()}


def decode_tensor(obj: Any, where: str) -> np.ndarray:
    """Rebuild a float32 array from a tensor map, checking every declared size.

    ``where`` names the tensor in error messages (record and field).
    """
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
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
    if not isinstance(data, bytes) or len(data) != count * DTYPES[dtype].itemsize:
        raise CorruptRecordError(
            f"{where}: shape {shape} of {dtype} needs {count * DTYPES[dtype].itemsize} bytes, "
            f"found {len(data) if isinstance(data, bytes) else type(data).__name__}"
        )
    array = np.frombuffer(data, dtype=DTYPES[dtype]).reshape(shape)
    return array.astype(np.float32)
