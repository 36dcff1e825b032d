"""The rate term of the fits: rounding to the grid and a differentiable count of bits.

A fit trains its tensors as they are, then for a final phase sees them
through :func:`rounded` (rounding to the grid, the gradient passed straight
through), so it ends on the values the stream stores. Its rate is
:func:`laplace_bits`: the bits of its values in step units under a Laplace
prior fitted to them, the continuous counterpart of the coder's two-sided
geometric prior (``nfcodec.coding.entropy``). The loss
``MSE + lambda * bits / pixels`` then trades bytes for quality.

A version 7 I-frame codes each latent grid as the residuals of a prediction from its
causal neighbours (``nfcodec.coding.prediction``); its rate is then
:func:`laplace_bits` of :func:`prediction_residuals`, the same prediction without the floor.
A version 9 P-frame may code a tensor by contexts (``nfcodec.coding.contexts``); its
rate is a Laplace prior per context (:func:`_context_scales`). (A version 10 P-frame may code
its motion grid as the residuals of a prediction where that is shorter; the rate prices it
as it is, which gave the better curve on the calm sample: docs/notes.md#release-0.9.8)

(Uniform noise of one step in place of the exact values, the usual proxy,
cost 1.1 dB on the calm sample's I-frame at equal bytes, and quality on the
P-frames too, docs/notes.md#coding)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..coding.contexts import CONTEXT_SHIFTS, contexts
from ..field import average, spread, total

#: Smallest bin probability the rate counts: the coder's own floor, 2^-24.
_FLOOR = math.log(2.0**-24)
#: Smallest Laplace scale, in steps, the rate uses: keeps the gradient finite when a tensor is all zeros.
_MIN_SCALE = 0.02


def rounded(x: torch.Tensor, step: float) -> torch.Tensor:
    """``x`` rounded to the grid of ``step`` (half to even, as the stream rounds), with
    the gradient passed straight through."""
    return x + (torch.round(x / step) * step - x).detach()


def laplace_bits(x: torch.Tensor, step: float) -> torch.Tensor:
    """Bits to code ``x`` on a grid of ``step`` under a zero-mean Laplace prior whose scale
    is the mean |x| / step: -log2 of each value's mass over its quantisation bin."""
    return _bits(*_laplace_scales(x, step))


def _laplace_scales(x: torch.Tensor, step: float) -> tuple[torch.Tensor, torch.Tensor]:
    """|x| / step, and its one Laplace scale (the mean) repeated to its shape, the gradient summed as :func:`total` sums."""
    v = (x / step).abs()
    return v, spread(average(v).clamp_min(_MIN_SCALE), v.shape)


def _context_scales(x: torch.Tensor, step: float) -> tuple[torch.Tensor, torch.Tensor]:
    """|x| / step of a matrix ``x`` coded by contexts (a version 9 P-frame's tensors), and each
    element's scale: the mean |x| / step of the elements of its context, min(3, min(|left|, 2) +
    min(|up|, 2)) of its neighbours rounded (taken as they are, no gradient), so that a value
    alone among zeros costs more than one beside others."""
    v = (x / step).abs()
    flat = contexts(torch.round(x.detach() / step).long()).reshape(-1)
    sums = torch.zeros(len(CONTEXT_SHIFTS), dtype=v.dtype, device=v.device).index_add(0, flat, v.reshape(-1))
    counts = torch.bincount(flat, minlength=len(CONTEXT_SHIFTS)).to(v.dtype)
    return v, (sums / counts.clamp_min(1))[flat].reshape(v.shape).clamp_min(_MIN_SCALE)


def _bits(v: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Bits of values ``v`` (|x| in steps) under Laplace priors of ``scale`` (one per value, at least _MIN_SCALE)."""
    tail = torch.log(-torch.expm1(-1 / scale))
    near = v < 0.5
    inner = 1 - 0.5 * (torch.exp(-(0.5 - v.clamp(max=0.5)) / scale) + torch.exp(-(0.5 + v) / scale))
    outer_log = math.log(0.5) - (v.clamp(min=0.5) - 0.5) / scale + tail
    log_p = torch.where(near, torch.log(inner.clamp_min(1e-12)), outer_log).clamp_min(_FLOOR)
    return -total(log_p) / math.log(2.0)


def prediction_residuals(grid: torch.Tensor) -> torch.Tensor:
    """What the stream's prediction of a latent grid (``nfcodec.coding.prediction``) misses,
    in real arithmetic: the left neighbour along the first row, the upper one down the first
    column, 0 at the corner, (3 left + 2 up - upper-left) / 4 elsewhere; flattened."""
    inner = grid[1:, 1:] - (3 * grid[1:, :-1] + 2 * grid[:-1, 1:] - grid[:-1, :-1]) / 4
    return torch.cat([grid[:1, :1].reshape(-1), (grid[0, 1:] - grid[0, :-1]), (grid[1:, 0] - grid[:-1, 0]),
                      inner.reshape(-1)])


@dataclass(frozen=True)
class Rate:
    """How a fit sees its tensors stored: a quantisation step per tensor, the
    weight ``per_pixel`` (rd_lambda / pixels) of their bits in the loss, and how many
    leading tensors are coded as prediction residuals (a version 7 I-frame's grids)."""

    steps: tuple[float, ...]
    per_pixel: float
    predicted: int = 0
    #: Whether the tensors are coded by contexts (a version 9 P-frame's): their rate has a Laplace prior per context.
    contexts: bool = False

    def view(self, tensors: list[torch.Tensor], rounding: bool) -> list[torch.Tensor]:
        """``tensors`` for the forward pass: as they are, or rounded to their grids in the rounded phase."""
        return [rounded(t, s) for t, s in zip(tensors, self.steps)] if rounding else tensors

    def cost(self, stored: list[torch.Tensor]) -> torch.Tensor:
        """The rate term of tensors seen through :meth:`view`: each tensor's values and scales
        (:func:`laplace_bits`, of :func:`prediction_residuals` for the predicted ones, or
        a prior per context), their bits counted at once, since the operators on the small
        tensors of a fit, one tensor at a time, were a quarter of an iteration (docs/notes.md#fit-profile)."""
        parts = [_laplace_scales(prediction_residuals(t), s) if i < self.predicted
                 else _context_scales(t, s) if self.contexts else _laplace_scales(t, s)
                 for i, (t, s) in enumerate(zip(stored, self.steps))]
        values = torch.cat([v.reshape(-1) for v, _ in parts])
        scales = torch.cat([b.reshape(-1) for _, b in parts])
        return self.per_pixel * _bits(values, scales)
