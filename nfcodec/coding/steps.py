"""Quantisation steps (SPEC.md, section 2, "Coded tensors"): a tensor is stored as integers
``q`` with ``value = q * step``, its step given by a u8 step code."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

#: Step codes are u8: step = (4 + code % 4) * 2^-(code // 4 + 2).
STEP_CODES = 256


@lru_cache(maxsize=STEP_CODES)
def step_size(code: int) -> np.float32:
    """The quantisation step of step code ``code``: (4 + code mod 4) x 2^-(code div 4 + 2), exact in float32."""
    return np.float32(np.ldexp(np.float32(4 + code % 4), -(code // 4 + 2)))


def step_code(step: float) -> int:
    """The step code whose step is nearest ``step`` in ratio (the encoder's choice of grid)."""
    steps = np.array([step_size(c) for c in range(STEP_CODES)], np.float64)
    return int(np.argmin(np.abs(np.log2(steps / step))))


def quantised(arrays: list[np.ndarray], steps: list[int]) -> list[np.ndarray]:
    """Each of ``arrays`` rounded to the grid of its step code (half to even), as integers."""
    return [np.rint(np.asarray(a, np.float32) / step_size(c)).astype(np.int64) for a, c in zip(arrays, steps)]


def scaled(integers: list[np.ndarray], steps: list[int]) -> list[np.ndarray]:
    """Each tensor of ``integers`` times the step of its code, in float32: in one product for
    the record (the same value per element as tensor by tensor), every tensor a view of the result."""
    if not integers:
        return []
    counts = [q.size for q in integers]
    values = np.concatenate([q.reshape(-1) for q in integers]).astype(np.float32)
    values *= np.repeat(np.array([step_size(c) for c in steps], np.float32), counts)
    starts = np.cumsum([0] + counts).tolist()
    return [values[start:end].reshape(q.shape) for start, end, q in zip(starts, starts[1:], integers)]
