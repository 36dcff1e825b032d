"""Pixel coordinates and their frequency encoding γ (paper, section 3)."""

from __future__ import annotations

from functools import lru_cache

import torch


def frame_extent(width: int, height: int) -> tuple[float, float]:
    """Half-extent (x, y) of a frame in field coordinates: the longer side spans
    [-1, 1], the shorter one the same length per pixel, so a frequency means the
    same thing along both axes."""
    longer = max(width, height)
    return width / longer, height / longer


def pixel_grid(
    width: int,
    height: int,
    extent: tuple[float, float] = (1.0, 1.0),
    device: torch.device | str = "cpu",
    rows: range | None = None,
) -> torch.Tensor:
    """Pixel-centre coordinates of a ``width`` x ``height`` rendering of a frame
    whose half-extent is ``extent`` (see :func:`frame_extent`).

    Returns a (len(rows) * width, 2) float32 tensor of (x, y) in row-major pixel
    order (all rows by default): x grows to the right, y grows downwards, and
    pixel (i, j) sits at x = ((2 j + 1) / width - 1) * extent[0],
    y = ((2 i + 1) / height - 1) * extent[1].
    """
    rows = range(height) if rows is None else rows
    # On the CPU, where a division is a division: CUDA divides by a Python number as a
    # multiplication by its reciprocal, one rounding off SPEC.md's arithmetic (section 3).
    xs = ((torch.arange(width, dtype=torch.float32) * 2 + 1) / width - 1) * extent[0]
    ys = ((torch.arange(rows.start, rows.stop, dtype=torch.float32) * 2 + 1) / height - 1) * extent[1]
    y, x = torch.meshgrid(ys.to(device), xs.to(device), indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1)], dim=1)


def frequency_encoding(coords: torch.Tensor, frequencies: int) -> torch.Tensor:
    """γ(p) = (sin(2^k p_d), cos(2^k p_d)) for every coordinate d and octave k < L.

    ``coords`` is (N, D); the result is (N, 2 D L): first all sines, then all
    cosines, each block ordered by coordinate, then octave.
    """
    octaves = 2.0 ** torch.arange(frequencies, dtype=torch.float32, device=coords.device)
    phases = (coords[:, :, None] * octaves).reshape(coords.shape[0], -1)
    return torch.cat([torch.sin(phases), torch.cos(phases)], dim=1)


@lru_cache(maxsize=4)
def grid_features(
    width: int, height: int, extent: tuple[float, float], frequencies: int, device: torch.device
) -> torch.Tensor:
    """γ of every pixel centre of a rendering size, computed once per size and kept.

    The encoding depends only on the size and the frame's extent, so every
    frame of a stream (and the encoder's training) shares it. Callers must not
    modify the result.
    """
    return frequency_encoding(pixel_grid(width, height, extent, device), frequencies)
