"""The neural field f(p) = MLP(γ(p)): a frequency encoding, then a ReLU MLP to RGB.

Each layer's weight is one (out, in + 1) tensor whose last column is the
bias, the form the paper writes ("bias terms implicitly") and the stream stores.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..format import Architecture
from .encoding import frequency_encoding, grid_features

#: Pixels evaluated at once when rendering; bounds memory at any resolution.
RENDER_TILE = 1 << 15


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

    Coordinates are (x, y) in [-1, 1]; colours are RGB in [0, 1] (unclamped
    from :meth:`query`, clamped and rounded to uint8 by :meth:`render`).
    """

    def __init__(self, architecture: Architecture, weights: list[torch.Tensor]) -> None:
        self.architecture = architecture
        self.weights = weights

    @property
    def device(self) -> torch.device:
        return self.weights[0].device

    def query(self, coords: torch.Tensor) -> torch.Tensor:
        """RGB at (N, 2) coordinates, as (N, 3) floats."""
        with torch.no_grad():
            features = frequency_encoding(coords.to(self.device, torch.float32), self.architecture.frequencies)
            return mlp(self.weights, features)

    def render(self, width: int, height: int) -> np.ndarray:
        """The frame at ``width`` x ``height`` as an (H, W, 3) uint8 RGB array."""
        features = grid_features(width, height, self.architecture.frequencies, self.device)
        out = torch.empty(features.shape[0], 3, dtype=torch.uint8, device=self.device)
        with torch.no_grad():
            for start in range(0, features.shape[0], RENDER_TILE):
                rgb = mlp(self.weights, features[start : start + RENDER_TILE])
                out[start : start + RENDER_TILE] = to_uint8(rgb)
        return out.reshape(height, width, 3).cpu().numpy()


def to_uint8(rgb: torch.Tensor) -> torch.Tensor:
    """Colours in [0, 1] to 8-bit: clamp, scale by 255, round half to even."""
    return torch.round(rgb.clamp(0.0, 1.0) * 255.0).to(torch.uint8)
