"""The neural field f(p) = MLP(γ(p)): a frequency encoding, then a ReLU MLP to RGB.

Each layer's weight is one (out, in + 1) tensor whose last column is the
bias, the form the paper writes ("bias terms implicitly") and the stream stores.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..format import Architecture, LatentArchitecture
from .encoding import frequency_encoding, grid_features, pixel_grid

#: Activation floats one rendering tile may hold (pixels x widest layer): 16 MiB,
#: so memory stays bounded at any resolution and any network width.
RENDER_TILE = 1 << 22
#: Renderings up to this many pixels keep their encoded grid for the next frame;
#: larger ones encode each tile as they go, so memory stays bounded.
CACHED_PIXELS = 1 << 18


def init_weights(architecture: Architecture | LatentArchitecture, generator: torch.Generator,
                 device: torch.device) -> list[torch.Tensor]:
    """Random weights of the architecture's layers as PyTorch's ``nn.Linear`` draws them: U(±1/√in)."""
    weights = []
    for out_features, in_features in architecture.layer_shapes():
        bound = 1.0 / math.sqrt(in_features - 1)
        w = (torch.rand(out_features, in_features, generator=generator) * 2 - 1) * bound
        weights.append(w.to(device))
    return weights


def mlp(weights: list[torch.Tensor], features: torch.Tensor) -> torch.Tensor:
    """Apply the layers to encoded ``features`` (N, in), giving (N, out): ReLU after every layer but the last.

    Computed a channel per row (W x^T, the bias a column): the same products as x W^T, but
    the layout whose bias add and activations run along rows of N. On a 2-core CPU the
    forward pass of the latent field's 16-wide layers over 9 216 pixels runs 2 to 2.4x as
    fast, of 256-wide ones 1.4x; forward and backward 1.3x and 1.0 to 1.1x. Features whose
    transpose is contiguous (a level per row, as :func:`~nfcodec.field.latent_features` lays
    them out) are read fastest.
    """
    x = features.t()
    last = len(weights) - 1
    for i, w in enumerate(weights):
        x = torch.addmm(w[:, -1:], w[:, :-1], x)
        if i < last:
            x = torch.relu_(x)
    return x.t()


class NeuralField:
    """A field with fixed weights, queried at any coordinates or rendered at any size.

    The frame covers x in [-extent[0], extent[0]] and y in [-extent[1], extent[1]]
    (the longer side spans [-1, 1], see :func:`frame_extent`); colours are RGB
    in [0, 1] (unclamped from :meth:`query`, clamped and rounded to uint8 by
    :meth:`render`).
    """

    def __init__(
        self, architecture: Architecture, weights: list[torch.Tensor], extent: tuple[float, float] = (1.0, 1.0)
    ) -> None:
        self.architecture = architecture
        self.weights = weights
        self.extent = extent

    @property
    def device(self) -> torch.device:
        return self.weights[0].device

    def query(self, coords: torch.Tensor) -> torch.Tensor:
        """RGB at (N, 2) coordinates, as (N, 3) floats."""
        with torch.no_grad():
            features = frequency_encoding(coords.to(self.device, torch.float32), self.architecture.frequencies)
            return mlp(self.weights, features)

    def render(self, width: int, height: int) -> np.ndarray:
        """The whole frame sampled at ``width`` x ``height`` pixel centres, as an
        (H, W, 3) uint8 RGB array."""
        return self.render_tensor(width, height).cpu().numpy()

    def render_tensor(self, width: int, height: int) -> torch.Tensor:
        """:meth:`render` as an (H, W, 3) uint8 tensor on the field's device."""
        pixels = width * height
        cached = pixels <= CACHED_PIXELS
        if cached:
            features = grid_features(width, height, self.extent, self.architecture.frequencies, self.device)
        out = torch.empty(pixels, 3, dtype=torch.uint8, device=self.device)
        widest = max(max(shape) for shape in self.architecture.layer_shapes())
        step = max(1, RENDER_TILE // widest)
        with torch.no_grad():
            for first in range(0, pixels, step):
                last = min(first + step, pixels)
                if cached:
                    tile = features[first:last]
                else:
                    rows = range(first // width, (last - 1) // width + 1)
                    coords = pixel_grid(width, height, self.extent, self.device, rows)
                    tile = frequency_encoding(coords[first - rows.start * width : last - rows.start * width],
                                              self.architecture.frequencies)
                to_uint8(mlp(self.weights, tile), out[first:last])
        return out.reshape(height, width, 3)


def to_uint8(rgb: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Colours in [0, 1] to 8-bit: clamp, scale by 255, round half to even; written into
    ``out`` (uint8, of ``rgb``'s shape) when given, which saves a copy.

    Scaled first, then clamped to [0, 255] in place: the same values as clamping to
    [0, 1] first (x -> 255 x is increasing and exact at 0 and 1), in one new tensor.
    """
    levels = (rgb * 255.0).clamp_(0.0, 255.0).round_()
    return levels.to(torch.uint8) if out is None else out.copy_(levels)
