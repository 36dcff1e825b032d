"""The ReLU MLP every field kind ends in, from its features to RGB, and 8-bit colours.

Each layer's weight is one (out, in + 1) tensor whose last column is the
bias, the form the paper writes ("bias terms implicitly") and the stream stores.
"""

from __future__ import annotations

import math

import torch

from .kinds import ArchitectureShapes

#: Activation floats one rendering tile may hold (pixels x widest layer): 16 MiB,
#: so memory stays bounded at any resolution and any network width.
RENDER_TILE = 1 << 22


def init_weights(architecture: ArchitectureShapes, generator: torch.Generator,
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


def to_uint8(rgb: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Colours in [0, 1] to 8-bit: clamp, scale by 255, round half to even; written into
    ``out`` (uint8, of ``rgb``'s shape) when given, which saves a copy.

    Scaled first, then clamped to [0, 255] in place: the same values as clamping to
    [0, 1] first (x -> 255 x is increasing and exact at 0 and 1), in one new tensor.
    """
    levels = (rgb * 255.0).clamp_(0.0, 255.0).round_()
    return levels.to(torch.uint8) if out is None else out.copy_(levels)
