"""The latent-grid field: multi-resolution grids of latents, upsampled bicubically
to any point, then a tiny ReLU MLP to RGB (SPEC.md, section 3).

Level l of an H x W stream is a grid of ceil(H / 2^l) x ceil(W / 2^l) latents
covering the whole frame, its sample (i, j) at the centre of cell (i, j). At a
point the field reads every level by Keys' cubic convolution (a = -1/2) of the
4 x 4 nearest samples, the indices clamped to the grid, and feeds the
``levels`` values to the MLP. At the stream's own size level 0's samples fall
on the pixel centres, so it is read exactly; at any other size it is
interpolated, like every coarser level.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from ..format import LatentArchitecture
from .network import RENDER_TILE, mlp, to_uint8

#: Keys' cubic convolution parameter (the kernel of bicubic resampling in most image libraries).
KEYS_A = -0.5


def cubic_weights(t: torch.Tensor) -> torch.Tensor:
    """Weights of the samples at offsets -1, 0, 1, 2 from the one at or left of a point
    ``t`` (in [0, 1)) grid steps past it: Keys' kernel, (N,) to (N, 4)."""
    d = torch.stack([1 + t, t, 1 - t, 2 - t], dim=1)
    near = ((KEYS_A + 2) * d - (KEYS_A + 3)) * d * d + 1
    far = ((KEYS_A * d - 5 * KEYS_A) * d + 8 * KEYS_A) * d - 4 * KEYS_A
    return torch.where(d <= 1, near, far)


def axis_taps(u: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The 4 sample indices (clamped to [0, size)) and float32 weights of each position
    ``u`` (float64, in grid steps: sample k sits at u = k) along an axis of ``size`` samples."""
    first = torch.floor(u)
    weights = cubic_weights(u - first).to(torch.float32)
    index = (first.to(torch.int64)[:, None] + torch.arange(-1, 3, device=u.device)).clamp_(0, size - 1)
    return index, weights


@lru_cache(maxsize=64)
def render_taps(length: int, size: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`axis_taps` of the pixel centres of a rendering ``length`` pixels long on an axis
    of ``size`` samples: pixel k sits at u = (2k + 1) size / (2 length) - 1/2."""
    k = torch.arange(length, dtype=torch.float64)
    index, weights = axis_taps(((2 * k + 1) * size - length) / (2 * length), size)
    return index.to(device), weights.to(device)


def upsample(grid: torch.Tensor, rows: tuple[torch.Tensor, torch.Tensor],
             columns: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``grid`` resampled at the rows and columns of the taps given: first along y, then along x.

    The samples are gathered with ``index_select``, whose gradient (``index_add_``) adds
    in index order, so a fit's gradients are the same in every run; on the CPU the
    gradient of indexing by a tensor adds with atomics from several threads once it
    has 2^15 terms, in an order that changes from run to run. It is also about 20x faster.
    """
    (row_index, row_weights), (column_index, column_weights) = rows, columns
    along_y = (_gather(grid, 0, row_index) * row_weights[:, :, None]).sum(dim=1)
    return (_gather(along_y, 1, column_index) * column_weights).sum(dim=2)


def _gather(values: torch.Tensor, dim: int, index: torch.Tensor) -> torch.Tensor:
    """``values`` indexed along ``dim`` by the tensor ``index``: the index's shape in place of that dim."""
    picked = torch.index_select(values, dim, index.reshape(-1))
    return picked.view(*values.shape[:dim], *index.shape, *values.shape[dim + 1:])


def latent_features(grids: list[torch.Tensor], width: int, height: int,
                    rows: range | torch.Tensor | None = None) -> torch.Tensor:
    """Every level's latent at the pixel centres of rows ``rows`` (a range or a tensor of
    row numbers; all by default) of a ``width`` x ``height`` rendering: (pixels, levels),
    pixels in row-major order."""
    pick = slice(0, height) if rows is None else slice(rows.start, rows.stop) if isinstance(rows, range) else rows
    device = grids[0].device
    columns = []
    for grid in grids:
        if grid.shape == (height, width):  # its samples are the pixel centres: the read is exact (k(0) = 1)
            columns.append((grid[pick] if isinstance(pick, slice) else _gather(grid, 0, pick)).reshape(-1))
            continue
        index, weights = render_taps(height, grid.shape[0], device)
        along = (index[pick], weights[pick])
        columns.append(upsample(grid, along, render_taps(width, grid.shape[1], device)).reshape(-1))
    return torch.stack(columns, dim=1)


class LatentField:
    """A latent-grid field with fixed matrices (its grids, then its layers), queried at any
    coordinates or rendered at any size; coordinates and colours as :class:`NeuralField`'s."""

    def __init__(self, architecture: LatentArchitecture, matrices: list[torch.Tensor],
                 extent: tuple[float, float] = (1.0, 1.0)) -> None:
        self.architecture = architecture
        self.grids = matrices[:architecture.levels]
        self.weights = matrices[architecture.levels:]
        self.extent = extent

    @property
    def device(self) -> torch.device:
        return self.weights[0].device

    def query(self, coords: torch.Tensor) -> torch.Tensor:
        """RGB at (N, 2) coordinates, as (N, 3) floats."""
        coords = coords.to(self.device, torch.float64)
        features = []
        with torch.no_grad():
            for grid in self.grids:
                (yi, yw), (xi, xw) = (axis_taps((coords[:, d] / self.extent[d] + 1) * grid.shape[1 - d] / 2 - 0.5,
                                                grid.shape[1 - d]) for d in (1, 0))
                features.append((grid[yi[:, :, None], xi[:, None, :]] * yw[:, :, None] * xw[:, None, :]).sum(dim=(1, 2)))
            return mlp(self.weights, torch.stack(features, dim=1))

    def render(self, width: int, height: int) -> np.ndarray:
        """The whole frame sampled at ``width`` x ``height`` pixel centres, as an
        (H, W, 3) uint8 RGB array, a tile of rows at a time."""
        return self.render_tensor(width, height).cpu().numpy()

    def render_tensor(self, width: int, height: int) -> torch.Tensor:
        """:meth:`render` as an (H, W, 3) uint8 tensor on the field's device."""
        out = torch.empty(height, width, 3, dtype=torch.uint8, device=self.device)
        widest = max(max(shape) for shape in self.architecture.layer_shapes())
        tile = max(1, RENDER_TILE // (widest * width))
        with torch.no_grad():
            for first in range(0, height, tile):
                rows = range(first, min(first + tile, height))
                colours = mlp(self.weights, latent_features(self.grids, width, height, rows))
                out[rows.start:rows.stop] = to_uint8(colours).reshape(len(rows), width, 3)
        return out
