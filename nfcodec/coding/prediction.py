"""Prediction of a latent grid's integers from their causal neighbours (SPEC.md, section 2,
"Predicted grids"): a version 7 I-frame codes each grid as what this prediction misses.

A latent grid is much like an image (neighbouring latents correlate at 0.75 to 0.9 in the
default field), so coding q minus a prediction from the latents before it in raster order
costs about a quarter fewer bytes than coding q. The prediction is integer arithmetic on
the integers the stream stores, so it is lossless and a decoder repeats it exactly.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ..errors import CorruptRecordError

#: Largest |q| a predicted grid may hold, as a coded integer may (``entropy.MAX_PEAK``): rebuilding
#: stops there, so a hostile record cannot grow its values (each prediction can be 1.75x its inputs).
MAX_VALUE = 1 << 15


def residuals(q: np.ndarray) -> np.ndarray:
    """What the prediction of every element of the integer grid ``q`` misses: ``q - prediction``.
    Raises ValueError when an element exceeds :data:`MAX_VALUE` (a step too fine for the grid)."""
    if q.size and int(np.abs(q).max()) > MAX_VALUE:
        raise ValueError(f"a latent of {int(np.abs(q).max())} steps exceeds the {MAX_VALUE} a predicted grid may hold")
    return q - _prediction(q)


def restore(grids: list[np.ndarray], where: str) -> list[np.ndarray]:
    """The integer grids whose :func:`residuals` are ``grids``: each prediction undone in
    raster order, one anti-diagonal at a time and every grid's at once (an element depends
    on its left, upper and upper-left neighbours, which lie on the two diagonals before its
    own), so that a frame's grids take as many steps as its largest one has diagonals.

    Raises :class:`CorruptRecordError`, naming ``where`` and the grid, as soon as an element
    exceeds :data:`MAX_VALUE`."""
    if not grids:
        return []
    plan = _wavefront(tuple(tuple(int(n) for n in grid.shape) for grid in grids))
    q = np.zeros(plan.size, np.int64)  # each grid below a zero row and right of a zero column, end to end
    r = np.concatenate([grid.reshape(-1) for grid in grids]).astype(np.int64, copy=False)
    for at, source, left, up, corner, inner, grid in plan.diagonals:
        before, above = q[left], q[up]
        guess = np.where(inner, (3 * before + 2 * above - q[corner] + 2) >> 2, before + above)  # on an edge one is 0
        value = r[source] + guess
        if np.abs(value).max() > MAX_VALUE:
            bad = int(grid[np.argmax(np.abs(value) > MAX_VALUE)])
            raise CorruptRecordError(f"{where}, grid {bad}: a predicted grid rebuilds to more than {MAX_VALUE} steps")
        q[at] = value
    return [q[place].reshape(shape) for place, shape in zip(plan.places, plan.shapes)]


def band_residuals(q: np.ndarray, bands: int) -> np.ndarray:
    """:func:`residuals` of each of ``bands`` equal bands of rows of ``q``, predicted apart
    (a motion grid's dy rows, then its dx rows), in place: the shape of ``q``."""
    return np.concatenate([residuals(band) for band in np.split(q, bands)])


def restore_bands(grids: list[np.ndarray], bands: int, where: str) -> list[np.ndarray]:
    """The integer tensors whose :func:`band_residuals` of ``bands`` bands are ``grids``."""
    parts = restore([band for grid in grids for band in np.split(grid, bands)], where)
    return [np.concatenate(parts[k:k + bands]) for k in range(0, len(parts), bands)]


class _Wavefront(NamedTuple):
    """Where :func:`restore` reads and writes, for grids of ``shapes``: per anti-diagonal, each
    element's place in the bordered grids laid end to end, in the residuals, its left, upper and
    upper-left neighbours', whether it is off the first row and column, and its grid."""

    shapes: tuple[tuple[int, int], ...]
    size: int
    diagonals: list[tuple[np.ndarray, ...]]
    places: list[np.ndarray]


@lru_cache(maxsize=16)
def _wavefront(shapes: tuple[tuple[int, int], ...]) -> _Wavefront:
    """The :class:`_Wavefront` of grids of ``shapes``: planned once per set of shapes, which a
    stream's I-frames all share."""
    canvas = np.cumsum([0] + [(h + 1) * (w + 1) for h, w in shapes])
    residual = np.cumsum([0] + [h * w for h, w in shapes])
    diagonals = []
    for diagonal in range(max(h + w - 1 for h, w in shapes)):
        parts = []
        for k, (h, w) in enumerate(shapes):
            i = np.arange(max(0, diagonal - w + 1), min(diagonal, h - 1) + 1)
            j = diagonal - i
            at = canvas[k] + (i + 1) * (w + 1) + j + 1
            parts.append((at, residual[k] + i * w + j, at - 1, at - w - 1, at - w - 2, (i > 0) & (j > 0),
                          np.full(len(i), k)))
        diagonals.append(tuple(np.concatenate(column) for column in zip(*parts)))
    places = [(canvas[k] + (np.arange(h)[:, None] + 1) * (w + 1) + np.arange(w) + 1).reshape(-1)
              for k, (h, w) in enumerate(shapes)]
    return _Wavefront(shapes, int(canvas[-1]), diagonals, places)


def _prediction(q: np.ndarray) -> np.ndarray:
    """Every element's prediction: its left neighbour along the first row, its upper one
    down the first column, 0 at the corner, and floor((3 left + 2 up - upper-left + 2) / 4)
    elsewhere."""
    guess = np.zeros_like(q)
    guess[0, 1:] = q[0, :-1]
    guess[1:, 0] = q[:-1, 0]
    guess[1:, 1:] = (3 * q[1:, :-1] + 2 * q[:-1, 1:] - q[:-1, :-1] + 2) >> 2
    return guess
