"""Prediction of a latent grid's integers from their causal neighbours (SPEC.md, section 2,
"Predicted grids"): a version 7 I-frame codes each grid as what this prediction misses.

A latent grid is much like an image (neighbouring latents correlate at 0.75 to 0.9 in the
default field), so coding q minus a prediction from the latents before it in raster order
costs about a quarter fewer bytes than coding q. The prediction is integer arithmetic on
the integers the stream stores, so it is lossless and a decoder repeats it exactly.
"""

from __future__ import annotations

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


def restore(r: np.ndarray, where: str) -> np.ndarray:
    """The integer grid whose :func:`residuals` are ``r``: the prediction undone in raster
    order, one anti-diagonal at a time (each element depends on its left, upper and
    upper-left neighbours, which lie on the two diagonals before its own).

    Raises :class:`CorruptRecordError`, naming ``where``, as soon as an element exceeds
    :data:`MAX_VALUE`."""
    rows, columns = r.shape
    q = np.zeros((rows + 1, columns + 1), np.int64)  # a zero row and column above and left
    for diagonal in range(rows + columns - 1):
        i = np.arange(max(0, diagonal - columns + 1), min(diagonal, rows - 1) + 1)
        j = diagonal - i
        left, up, corner = q[i + 1, j], q[i, j + 1], q[i, j]
        guess = np.where(i == 0, left, np.where(j == 0, up, (3 * left + 2 * up - corner + 2) >> 2))
        q[i + 1, j + 1] = value = r[i, j] + guess
        if np.abs(value).max() > MAX_VALUE:
            raise CorruptRecordError(f"{where}: a predicted grid rebuilds to more than {MAX_VALUE} steps")
    return q[1:, 1:]


def _prediction(q: np.ndarray) -> np.ndarray:
    """Every element's prediction: its left neighbour along the first row, its upper one
    down the first column, 0 at the corner, and floor((3 left + 2 up - upper-left + 2) / 4)
    elsewhere."""
    guess = np.zeros_like(q)
    guess[0, 1:] = q[0, :-1]
    guess[1:, 0] = q[:-1, 0]
    guess[1:, 1:] = (3 * q[1:, :-1] + 2 * q[:-1, 1:] - q[:-1, :-1] + 2) >> 2
    return guess
