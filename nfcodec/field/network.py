"""The neural field f(p) = MLP(γ(p)): a frequency encoding, then a ReLU MLP to RGB.

Each layer's weight is one (out, in + 1) tensor whose last column is the
bias, the form the paper writes ("bias terms implicitly") and the stream stores.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..format import Architecture
from .encoding import frequency_encoding, grid_features, pixel_grid

#: Pixels evaluated at once when rendering (whole rows); bounds memory at any resolution.
RENDER_TILE = 1 << 15
#: Renderings up to this many pixels keep their encoded grid for the next frame;
#: larger ones encode each tile as they go, so memory stays bounded.
CACHED_PIXELS = 1 << 18


def init_weights(architecture: Architecture, generator: torch.Generator, device: torch.device) -> list[torch.Tensor]:
    """Random layer weights as PyTorch's ``nn.Linear`` draws them: U(±1/√in)."""
    weights = []
    for out_features, in_features in architecture.layer_shapes():
        bound = 1.0 / math.sqrt(in_features - 1)
        w = (torch.rand(out_features, in_features, generator=generator) * 2 - 1) * bound
        weights.append(w.to(device))
    return weights


def mlp(weights: list[torch.Tensor], features: torch.Tensor) -> torch.Tensor:
    """Apply the layers to encoded ``features``: ReLU after every layer but the last."""
    x = features
    last = len(weights) - 1
    for i, w in enumerate(weights):
        x = torch.addmm(w[:, -1], x, w[:, :-1].t())
        if i < last:
            x = torch.relu_(x)
    return x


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
        cached = width * height <= CACHED_PIXELS
        if cached:
            features = grid_features(width, height, self.extent, self.architecture.frequencies, self.device)
        out = torch.empty(height, width, 3, dtype=torch.uint8, device=self.device)
        step = max(1, RENDER_TILE // width)
        with torch.no_grad():
            for top in range(0, height, step):
                rows = range(top, min(top + step, height))
                if cached:
                    tile = features[top * width : rows.stop * width]
                else:
                    coords = pixel_grid(width, height, self.extent, self.device, rows)
                    tile = frequency_encoding(coords, self.architecture.frequencies)
                out[rows.start : rows.stop] = to_uint8(mlp(self.weights, tile)).reshape(len(rows), width, 3)
        return out.cpu().numpy()


def to_uint8(rgb: torch.Tensor) -> torch.Tensor:
    """Colours in [0, 1] to 8-bit: clamp, scale by 255, round half to even."""
    return torch.round(rgb.clamp(0.0, 1.0) * 255.0).to(torch.uint8)
