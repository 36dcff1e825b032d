"""Prediction of a latent grid's integers from their causal neighbours (SPEC.md, section 2,
"Predicted grids"): a version 7 I-frame codes each grid as what this prediction misses.

A latent grid is much like an image (neighbouring latents correlate at 0.75 to 0.9 in the
default field), so coding q minus a prediction from the latents before it in raster order
costs about a quarter fewer bytes than coding q. The prediction is integer arithmetic on
the integers the stream stores, so it is lossless and a decoder repeats it exactly.
"""

from __future__ import annotations

import numpy as np


def residuals(q: np.ndarray) -> np.ndarray:
    """What the prediction of every element of the integer grid ``q`` misses: ``q - prediction``."""
    return q - _prediction(q)


def restore(r: np.ndarray) -> np.ndarray:
    """The integer grid whose :func:`residuals` are ``r``: the prediction undone in raster
    order, one anti-diagonal at a time (each element depends on its left, upper and
    upper-left neighbours, which lie on the two diagonals before its own)."""
    rows, columns = r.shape
    q = np.zeros((rows + 1, columns + 1), np.int64)  # a zero row and column above and left
    for diagonal in range(rows + columns - 1):
        i = np.arange(max(0, diagonal - columns + 1), min(diagonal, rows - 1) + 1)
        j = diagonal - i
        left, up, corner = q[i + 1, j], q[i, j + 1], q[i, j]
        guess = np.where(i == 0, left, np.where(j == 0, up, (3 * left + 2 * up - corner + 2) >> 2))
        q[i + 1, j + 1] = r[i, j] + guess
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
