"""The rate term of the fits: rounding to the grid and a differentiable count of bits.

A fit trains its tensors as they are, then for a final phase sees them
through :func:`rounded` (rounding to the grid, the gradient passed straight
through), so it ends on the values the stream stores. Its rate is
:func:`laplace_mass_bits`: the bits of its values in step units under a Laplace
prior fitted to each tensor, the continuous counterpart of the coder's two-sided
geometric prior (``nfcodec.coding.entropy``). The loss
``MSE + lambda * bits / pixels`` then trades bytes for quality.

A version 7 I-frame codes each latent grid as the residuals of a prediction from its
causal neighbours (``nfcodec.coding.prediction``); its rate is then
those bits of the residuals of the same prediction in real arithmetic, without the floor.
A version 9 P-frame may code a tensor by contexts (``nfcodec.coding.contexts``); its
rate is a Laplace prior per context (:class:`RatedTensors`). (A version 10 P-frame may code
its motion grid as the residuals of a prediction where that is shorter; the rate prices it
as it is, which gave the better curve on the calm sample: docs/notes.md#release-0.9.8) A fit
trains its tensors laid end to end (:class:`~.fits.Packed`), and :class:`RatedTensors` counts
their bits in one pass of operators on all of them.

(Uniform noise of one step in place of the exact values, the usual proxy,
cost 1.1 dB on the calm sample's I-frame at equal bytes, and quality on the
P-frames too, docs/notes.md#coding)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, cast

import numpy as np
import torch

from ..coding.contexts import CONTEXT_SHIFTS, NEAR
from ..field import total

#: Smallest bin probability the rate counts: the coder's own floor, 2^-24.
_FLOOR = math.log(2.0**-24)
#: Smallest Laplace scale, in steps, the rate uses: keeps the gradient finite when a tensor is all zeros.
_MIN_SCALE = 0.02


def rounded(x: torch.Tensor, step: float | torch.Tensor) -> torch.Tensor:
    """``x`` rounded to the grid of ``step`` (one for all, or one per value; half to even, as the
    stream rounds), with the gradient passed straight through."""
    return x + (torch.round(x / step) * step - x).detach()


def laplace_mass_bits(v: torch.Tensor, scales: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Bits of values ``v`` (|x| in steps, flat) under Laplace priors of ``scales`` (one per bin, at
    least _MIN_SCALE; value i's is ``scales[bins[i]]``): -log2 of each one's mass over its
    quantisation bin, floored at the coder's 2^-24, summed.

    Its gradient is written out (:class:`_LaplaceBits`): autograd through the forward pass's
    elementwise operators made a second chain of two dozen, and the rate term was the largest
    part of a fit's iteration after the backward pass (docs/notes.md#fit-profile).
    """
    return cast(torch.Tensor, _LaplaceBits.apply(v, scales, bins))


class _LaplaceBits(torch.autograd.Function):
    """:func:`laplace_mass_bits` with the derivatives of each value's log-mass in v and in its scale
    made in the forward pass, so that the backward pass is two products (and the scales' sum per bin,
    serial in value order: ``index_add``)."""

    @staticmethod
    def forward(ctx: Any, v: torch.Tensor, scales: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:  # noqa: D102
        log_p, d_v, d_scale = _log_mass(v, scales, bins)
        ctx.save_for_backward(d_v, d_scale, bins)
        ctx.bin_count = len(scales)
        return -total(log_p) / math.log(2.0)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:  # noqa: D102
        d_v, d_scale, bins = ctx.saved_tensors
        factor = grad / -math.log(2.0)
        return d_v * factor, d_scale.new_zeros(ctx.bin_count).index_add_(0, bins, d_scale * factor), None


def _log_mass(v: torch.Tensor, scales: torch.Tensor, bins: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The natural log of each value's mass, floored, and its derivatives in v and in its scale b.

    In the bin about zero (v < 1/2) the mass is 1 - (e1 + e2) / 2, e1 = exp(-(1/2 - v) / b) and
    e2 = exp(-(1/2 + v) / b) = exp(-1/b) / e1, more than (1 - exp(-1/b)) / 2 > 0; beyond it the
    log-mass is log 1/2 - (v - 1/2) / b + log(1 - exp(-1/b)), linear in v. What depends on b alone
    is made once per bin, then read per value. Where the floor holds, both derivatives are zero.
    """
    a_bin = scales.reciprocal()
    per_bin = torch.stack([a_bin, torch.exp(-a_bin), math.log(0.5) + torch.log(-torch.expm1(-a_bin)),
                           torch.expm1(a_bin).reciprocal()])
    a, exp_a, tail, inverse = per_bin.index_select(1, bins).unbind(0)  # 1/b, exp(-1/b), the far log-mass at v = 1/2, 1/expm1(1/b)
    near = v < 0.5
    e1 = torch.exp((v.clamp(max=0.5) - 0.5) * a)
    e2 = exp_a / e1
    both = e1 + e2
    inner = 1 - 0.5 * both
    beyond = (v - 0.5).clamp_min_(0.0)
    raw = torch.where(near, torch.log(inner.clamp_min(1e-12)), torch.addcmul(tail, beyond, a, value=-1.0))
    per = torch.where(raw >= _FLOOR, a, 0.0)  # 1 / b where the log-mass counts, else 0
    over_inner = per / inner.clamp_min(1e-12)
    apart = e2 - e1
    d_v = torch.where(near, 0.5 * apart * over_inner, -per)
    d_near = torch.addcmul(0.5 * both, v, apart) * over_inner * (-0.5 * a)
    d_scale = torch.where(near, d_near, (beyond - inverse) * a * per)
    return raw.clamp_min_(_FLOOR), d_v, d_scale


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

    def of(self, shapes: tuple[tuple[int, ...], ...], device: torch.device) -> RatedTensors:
        """The rate term of tensors of ``shapes`` on ``device``, laid end to end (its index tensors made
        once per steps and shapes, :func:`_layout`)."""
        return RatedTensors(self, shapes, device)

    def cost(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        """The rate term of ``tensors`` as they are (:meth:`RatedTensors.cost` of them laid end to end)."""
        shapes = tuple(tuple(t.shape) for t in tensors)
        return self.of(shapes, tensors[0].device).cost(torch.cat([t.reshape(-1) for t in tensors]))


class RatedTensors:
    """The rate term of a fit's tensors (of :attr:`shapes`, under ``rate``) laid end to end in one
    flat tensor, as the fit trains them (:class:`~.fits.Packed`).

    The operators run on all values at once: a step per value, each value's Laplace scale as the
    mean of its tensor's values (or of its tensor's context's, :func:`~nfcodec.coding.contexts.contexts`,
    its neighbours found by index), where each tensor had its own chain of operators and the
    rate term was the largest part of a P-frame's iteration (docs/notes.md#fit-profile). The sums
    are ``index_add``'s, serial in value order on the CPU, so they round the same on any thread
    count (on CUDA they add with atomics). What the shapes alone fix is made once per steps and
    shapes (:func:`_layout`), whatever the λ.
    """

    def __init__(self, rate: Rate, shapes: tuple[tuple[int, ...], ...], device: torch.device) -> None:
        self.rate = rate
        self.shapes = shapes
        self.sizes = [math.prod(shape) for shape in shapes]
        self.steps, self.bins, self.counts, self.neighbours, self.prediction = _layout(
            rate.steps, rate.predicted, rate.contexts, shapes, device)

    def view(self, flat: torch.Tensor, rounding: bool) -> torch.Tensor:
        """``flat`` for the forward pass: as it is, or rounded to each value's grid in the rounded phase."""
        return rounded(flat, self.steps) if rounding else flat

    def cost(self, flat: torch.Tensor) -> torch.Tensor:
        """The rate term of values ``flat`` seen through :meth:`view`: :func:`laplace_mass_bits` of each
        value (of its prediction residual, for the predicted tensors) under its tensor's or context's scale."""
        v = (self._coded(flat) / self.steps).abs()
        if self.neighbours is None:
            bins, counts = self.bins, self.counts
        else:
            near = torch.round(flat.detach() / self.steps).abs().clamp_(max=NEAR)
            padded = torch.cat([near, near.new_zeros(1)])  # the zero every missing neighbour reads
            left, up = self.neighbours
            context = (padded.index_select(0, left) + padded.index_select(0, up)).clamp_(max=len(CONTEXT_SHIFTS) - 1)
            bins = self.bins + context.long()
            counts = torch.bincount(bins, minlength=len(CONTEXT_SHIFTS) * len(self.shapes)).to(v.dtype)
        sums = v.new_zeros(len(counts)).index_add(0, bins, v)
        scales = (sums / counts.clamp_min(1)).clamp_min(_MIN_SCALE)
        return self.rate.per_pixel * laplace_mass_bits(v, scales, bins)

    def _coded(self, flat: torch.Tensor) -> torch.Tensor:
        """The values the stream codes: the predicted tensors' residuals of the prediction of
        ``nfcodec.coding.prediction`` in real arithmetic (the left neighbour along the first row, the
        upper one down the first column, 0 at the corner, (3 left + 2 up - upper-left) / 4 elsewhere;
        in place, each grid row-major), the rest as they are."""
        if self.prediction is None:
            return flat
        left, up, corner, weights, scale = self.prediction
        padded = torch.cat([flat, flat.new_zeros(1)])
        guess = padded.index_select(0, left) * weights[0] + padded.index_select(0, up) * weights[1]
        return flat - (guess - padded.index_select(0, corner)) * scale


@lru_cache(maxsize=4)
def _layout(steps: tuple[float, ...], predicted: int, contexts: bool, shapes: tuple[tuple[int, ...], ...],
            device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None,
                                           tuple[torch.Tensor, ...] | None]:
    """What :class:`RatedTensors` reads of tensors of ``shapes`` laid end to end: each value's step,
    its tensor's bin (times the contexts, with them), each tensor's count, the neighbours of
    :func:`_neighbours` (with contexts) and the prediction of :func:`_prediction` (with predicted
    grids). Made once per fit's shapes (an I-frame's index tensors are 48 bytes a value, 15 MB at
    640x360), and kept for a few: an encode asks the same ones every frame."""
    sizes = [math.prod(shape) for shape in shapes]
    tensor = torch.repeat_interleave(torch.arange(len(shapes)), torch.tensor(sizes))
    coded = [contexts and i >= predicted for i in range(len(shapes))]
    return (torch.tensor(steps, dtype=torch.float32)[tensor].to(device),
            (tensor * (len(CONTEXT_SHIFTS) if contexts else 1)).to(device),
            torch.tensor(sizes, dtype=torch.float32, device=device),
            _neighbours(shapes, coded, device) if contexts else None,
            _prediction(shapes, predicted, device) if predicted else None)


def _prediction(shapes: tuple[tuple[int, ...], ...], predicted: int, device: torch.device
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """What :meth:`RatedTensors._coded` reads to find the first ``predicted`` grids' residuals in the
    values laid end to end: each value's left, upper and upper-left neighbours (the zero one past
    them all where the rule takes none), the weights of the first two (3 and 2 inside a grid, 1 on
    its first row and column; the upper-left one's is -1 or nothing) and the scale of their sum (1/4
    inside, 1 on the edges, 0 outside the grids)."""
    total_size = sum(math.prod(shape) for shape in shapes)
    left, up, corner, weights, scale = [], [], [], [], []
    start = 0
    for k, shape in enumerate(shapes):
        size = math.prod(shape)
        if k < predicted:
            rows, columns = shape
            i, j = np.divmod(np.arange(size), columns)
            inside = (i > 0) & (j > 0)
            left.append(np.where(j > 0, start + np.arange(size) - 1, total_size))
            up.append(np.where(i > 0, start + np.arange(size) - columns, total_size))
            corner.append(np.where(inside, start + np.arange(size) - columns - 1, total_size))
            weights.append(np.stack([np.where(inside, 3.0, j > 0), np.where(inside, 2.0, (i > 0) & (j == 0))]))
            scale.append(np.where(inside, 0.25, 1.0))
        else:
            left.append(np.full(size, total_size))
            up.append(np.full(size, total_size))
            corner.append(np.full(size, total_size))
            weights.append(np.zeros((2, size)))
            scale.append(np.zeros(size))
        start += size
    index = [torch.from_numpy(np.concatenate(part)).to(device) for part in (left, up, corner)]
    return (*index, torch.from_numpy(np.concatenate(weights, axis=1)).float().to(device),  # type: ignore[return-value]
            torch.from_numpy(np.concatenate(scale)).float().to(device))


def _neighbours(shapes: tuple[tuple[int, ...], ...], coded: list[bool], device: torch.device
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Each value's left and upper neighbour (its tensor seen as a matrix of ``len`` rows) in the
    values laid end to end; the index one past them all (a zero) where it has none, or where its
    tensor is not ``coded`` by contexts."""
    total_size = sum(math.prod(shape) for shape in shapes)
    lefts, ups, start = [], [], 0
    for shape, by_context in zip(shapes, coded):
        size = math.prod(shape)
        rows = shape[0] if shape else 1
        columns = size // max(rows, 1)
        place = np.arange(size).reshape(rows, columns)
        left = np.where(place % columns > 0, start + place - 1, total_size) if by_context else np.full_like(place, total_size)
        up = np.where(place >= columns, start + place - columns, total_size) if by_context else np.full_like(place, total_size)
        lefts.append(left.reshape(-1))
        ups.append(up.reshape(-1))
        start += size
    return (torch.from_numpy(np.concatenate(lefts)).to(device), torch.from_numpy(np.concatenate(ups)).to(device))
