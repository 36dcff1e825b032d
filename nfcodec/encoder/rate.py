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

import ctypes
import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from ..coding.context_model import ContextModel
from ..coding.contexts import CONTEXT_SHIFTS, NEAR
from ..field import total
from ..field.fused import compiled
from .context_fit import grid_bits

#: The C kernel of a large I-frame's rate term (:class:`_RateOnRows`), built at first use (:func:`~nfcodec.field.fused.compiled`).
RATE_SOURCE = Path(__file__).with_name("rate.c")
#: Smallest bin probability the rate counts: the coder's own floor, 2^-24.
_FLOOR = math.log(2.0**-24)
#: Smallest Laplace scale, in steps, the rate uses: keeps the gradient finite when a tensor is all zeros.
_MIN_SCALE = 0.02


def rounded(x: torch.Tensor, step: float | torch.Tensor) -> torch.Tensor:
    """``x`` rounded to the grid of ``step`` (one for all, or one per value; half to even, as the
    stream rounds), with the gradient passed straight through."""
    return x + (torch.round(x / step) * step - x).detach()


def laplace_mass_bits(v: torch.Tensor, scales: torch.Tensor, bins: torch.Tensor,
                      runs: torch.Tensor | None = None) -> torch.Tensor:
    """Bits of values ``v`` (|x| in steps, flat) under Laplace priors of ``scales`` (one per bin, at
    least _MIN_SCALE; value i's is ``scales[bins[i]]``): -log2 of each one's mass over its
    quantisation bin, floored at the coder's 2^-24, summed. ``runs``, where each bin's values
    lie together in bin order, is their counts (int64): the scales' gradient is then summed
    per run (:func:`sum_by_bin`).

    Its gradient is written out (:class:`_LaplaceBits`): autograd through the forward pass's
    elementwise operators made a second chain of two dozen, and the rate term was the largest
    part of a fit's iteration after the backward pass (docs/notes.md#fit-profile).
    """
    return cast(torch.Tensor, _LaplaceBits.apply(v, scales, bins, runs))


class _LaplaceBits(torch.autograd.Function):
    """:func:`laplace_mass_bits` with the derivatives of each value's log-mass in v and in its scale
    made in the forward pass, so that the backward pass is two products (and the scales' sum per bin,
    in value order: :func:`sum_by_bin`)."""

    @staticmethod
    def forward(ctx: Any, v: torch.Tensor, scales: torch.Tensor, bins: torch.Tensor,  # noqa: D102
                runs: torch.Tensor | None) -> torch.Tensor:
        log_p, d_v, d_scale = _log_mass(v, scales, bins)
        ctx.save_for_backward(d_v, d_scale, bins)
        ctx.bin_count, ctx.runs = len(scales), runs
        return -total(log_p) / math.log(2.0)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None, None]:  # noqa: D102
        d_v, d_scale, bins = ctx.saved_tensors
        factor = grad / -math.log(2.0)
        return d_v * factor, sum_by_bin(d_scale * factor, bins, ctx.bin_count, ctx.runs), None, None


def sum_by_bin(x: torch.Tensor, bins: torch.Tensor, count: int, runs: torch.Tensor | None = None) -> torch.Tensor:
    """The sum of ``x``'s values in each of ``count`` bins (value i's is ``bins[i]``), each added
    in value order in x's dtype, so the same on any thread count. Given ``runs`` (where each
    bin's values lie together in bin order: their counts), by ``segment_reduce``: the same
    sums, bit for bit, 4x as fast as ``index_add``'s."""
    if runs is not None:
        return torch.segment_reduce(x, "sum", lengths=runs)
    return x.new_zeros(count).index_add(0, bins, x)


def _log_mass(v: torch.Tensor, scales: torch.Tensor, bins: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The natural log of each value's mass, floored, and its derivatives in v and in its scale b.

    In the bin about zero (v < 1/2) the mass is 1 - (e1 + e2) / 2, e1 = exp(-(1/2 - v) / b) and
    e2 = exp(-(1/2 + v) / b) = exp(-1/b) / e1, more than (1 - exp(-1/b)) / 2 > 0; beyond it the
    log-mass is log 1/2 - (v - 1/2) / b + log(1 - exp(-1/b)), linear in v. What depends on b alone
    is made once per bin, then read per value. Where the floor holds, both derivatives are zero.
    Each choice between the two cases is ``near * x + far * y`` of 0/1 floats, the same values as
    ``torch.where`` (x and y are finite), which on a bool mask took 5x as long as a product; the
    operators work in place where they can (a fifth less time, the same values).
    """
    a_bin = scales.reciprocal()
    per_bin = torch.stack([a_bin, torch.exp(-a_bin), math.log(0.5) + torch.log(-torch.expm1(-a_bin)),
                           torch.expm1(a_bin).reciprocal()])
    per_value = per_bin if len(scales) == 1 else per_bin.index_select(1, bins)  # one bin's broadcast
    a, exp_a, tail, inverse = per_value.unbind(0)  # 1/b, exp(-1/b), the far log-mass at v = 1/2, 1/expm1(1/b)
    near = _indicator(torch.lt, v, 0.5)
    far = 1.0 - near
    e1 = v.clamp(max=0.5).sub_(0.5).mul_(a).exp_()
    e2 = exp_a / e1
    both = e1 + e2
    inner = (0.5 * both).neg_().add_(1).clamp_min_(1e-12)
    beyond = (v - 0.5).clamp_min_(0.0)
    raw = torch.log(inner).mul_(near).addcmul_(far, torch.addcmul(tail, beyond, a, value=-1.0))
    per = _indicator(torch.ge, raw, _FLOOR).mul_(a)  # 1 / b where the log-mass counts, else 0
    over_inner = per / inner
    apart = e2.sub_(e1)
    d_v = (0.5 * apart).mul_(over_inner).mul_(near).addcmul_(far, per, value=-1.0)
    d_near = both.mul_(0.5).addcmul_(v, apart).mul_(over_inner).mul_(-0.5 * a)
    d_scale = d_near.mul_(near).addcmul_(far, beyond.sub_(inverse).mul_(a).mul_(per))
    return raw.clamp_min_(_FLOOR), d_v, d_scale


def _indicator(compare: Any, x: torch.Tensor, bound: float) -> torch.Tensor:
    """1.0 where ``compare(x, bound)`` holds, else 0.0, in x's dtype: a comparison written
    straight into floats (a bool tensor and its conversion took 4x as long)."""
    return cast(torch.Tensor, compare(x, bound, out=torch.empty_like(x)))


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
    #: The context model the predicted grids are coded by (a version 11 I-frame's), in place of the fixed
    #: prediction: their rate is then their bits under it (:func:`~.context_fit.grid_bits`).
    model: ContextModel | None = None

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
    (:func:`sum_by_bin`) add in value order on the CPU, so they round the same on any thread
    count (on CUDA a context's add with atomics). What the shapes alone fix is made once per
    steps and shapes (:func:`_layout`), whatever the λ.
    """

    def __init__(self, rate: Rate, shapes: tuple[tuple[int, ...], ...], device: torch.device) -> None:
        self.rate = rate
        self.shapes = shapes
        self.sizes = [math.prod(shape) for shape in shapes]
        self.steps, self.bins, self.counts, self.neighbours, self.prediction = _layout(
            rate.steps, rate.predicted, rate.contexts, shapes, device)
        self.runs = self.counts.to(torch.int64)  # each tensor's values lie together, in order

    def view(self, flat: torch.Tensor, rounding: bool, noise: torch.Generator | None = None) -> torch.Tensor:
        """``flat`` for the forward pass: rounded to each value's grid in the rounded phase; before it,
        with a ``noise`` generator and a gradient to take, plus noise uniform over one step about each
        value (Ballé et al.'s stand-in for rounding, as Cool-chic trains), else as it is.

        Under the noise the fit sees, as it trains, what rounding will cost it, and finds values
        that lose little to it: at ``--lambda 1e-3`` the calm sample's I-frame took 3 400 B where it
        had taken 4 020 B, and its 50 frames 31.94 dB where 31.55 (docs/notes.md#noise)."""
        if rounding:
            return rounded(flat, self.steps)
        if noise is None or not torch.is_grad_enabled():
            return flat
        return flat + (torch.rand(flat.shape, generator=noise, dtype=flat.dtype).to(flat.device) - 0.5) * self.steps

    def cost(self, flat: torch.Tensor) -> torch.Tensor:
        """The rate term of values ``flat`` seen through :meth:`view`: :func:`laplace_mass_bits` of each
        value (of its prediction residual, for the predicted tensors) under its tensor's or context's scale;
        under a context model, the predicted grids' bits under it."""
        if self.rate.model is not None:
            return self._modelled_cost(flat)
        v = (self._coded(flat) / self.steps).abs()
        if self.neighbours is None:
            bins, counts, runs = self.bins, self.counts, self.runs
        else:
            near = torch.round(flat.detach() / self.steps).abs().clamp_(max=NEAR)
            padded = torch.cat([near, near.new_zeros(1)])  # the zero every missing neighbour reads
            left, up = self.neighbours
            context = (padded.index_select(0, left) + padded.index_select(0, up)).clamp_(max=len(CONTEXT_SHIFTS) - 1)
            bins = self.bins + context.long()
            counts, runs = torch.bincount(bins, minlength=len(CONTEXT_SHIFTS) * len(self.shapes)).to(v.dtype), None
        scales = (sum_by_bin(v, bins, len(counts), runs) / counts.clamp_min(1)).clamp_min(_MIN_SCALE)
        return self.rate.per_pixel * laplace_mass_bits(v, scales, bins, runs)

    def cost_on_rows(self, flat: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """An estimate of :meth:`cost` from rows ``rows`` (distinct, in order) of the first tensor, a
        predicted grid, and all of the others: the bits of those rows' prediction residuals under
        a scale of their own mean, times the grid's rows over ``len(rows)``, and the others' as
        :meth:`cost` counts them. A fit on a batch of the frame's rows reads only those rows of
        its grid of pixels (the latent field's level 0); the rate of all its rows was most of an
        iteration's work at 640x360. Its value and gradient are made at once (:class:`_RateOnRows`).
        Under a context model, the grid's rows' bits under it (:func:`~.context_fit.grid_bits`)."""
        if self.rate.model is not None:
            return self._modelled_cost(flat, rows)
        return cast(torch.Tensor, _RateOnRows.apply(flat, self, rows))

    @cached_property
    def _others(self) -> RatedTensors:
        """The rate term of every tensor but the first (the first is predicted, when any is)."""
        return self._after(1)

    def _after(self, count: int) -> RatedTensors:
        """The rate term of the tensors after the first ``count``, as this one counts them (without a model)."""
        rate = self.rate
        after = Rate(rate.steps[count:], rate.per_pixel, max(0, rate.predicted - count), rate.contexts)
        return after.of(self.shapes[count:], self.steps.device)

    def _modelled_cost(self, flat: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`cost` of the predicted grids coded by the rate's context model (the first one's
        estimated from ``rows``, when given), the others as they are."""
        assert self.rate.model is not None
        predicted = self.rate.predicted
        parts = flat.split(self.sizes)
        grids = [part.view(shape) / step for part, shape, step in zip(parts, self.shapes, self.rate.steps[:predicted])]
        bits = grid_bits(self.rate.model, grids, rows)
        first = sum(self.sizes[:predicted])
        if first == len(flat):
            return self.rate.per_pixel * bits
        return self.rate.per_pixel * bits + self._modelled_others.cost(flat[first:])

    @cached_property
    def _modelled_others(self) -> RatedTensors:
        """The rate term of the tensors after a context model's grids."""
        return self._after(self.rate.predicted)

    def _coded(self, flat: torch.Tensor) -> torch.Tensor:
        """The values the stream codes: the predicted tensors' residuals of the prediction of
        ``nfcodec.coding.prediction`` in real arithmetic (the left neighbour along the first row, the
        upper one down the first column, 0 at the corner, (3 left + 2 up - upper-left) / 4 elsewhere;
        in place, each grid row-major), the rest as they are."""
        if self.prediction is None:
            return flat
        return cast(torch.Tensor, _Residuals.apply(flat, self.prediction))


class _Residuals(torch.autograd.Function):
    """:meth:`RatedTensors._coded` of the predicted grids with one gather each way.

    A value's left neighbour is the value before it, and its upper-left one is the value
    before its upper one, so only the upper ones are gathered (by index); the others are
    the values shifted by one, zeroed where the rule takes none (their weight is 0). The
    gradient likewise gathers by the values each value is the upper neighbour of, where
    autograd scattered into three neighbours (``index_add``, 3 of the 15 ms of a 640x360
    I-frame's rate term and its gradient). The values are the same bit for bit, up to the
    sign of a zero, and the gradient's sums are added in the order autograd's were.
    """

    @staticmethod
    def forward(ctx: Any, flat: torch.Tensor, prediction: tuple[torch.Tensor, ...]) -> torch.Tensor:  # noqa: D102
        up, _, weights, scale, inside = prediction
        ctx.prediction = prediction
        upper = _padded(flat).index_select(0, up)
        guess = _after_zero(flat) * weights[0] + upper * weights[1]
        return flat - (guess - _after_zero(upper) * inside) * scale

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # noqa: D102
        _, down, weights, scale, inside = ctx.prediction
        guessed = -grad * scale  # the gradient of the guess (3 left + 2 up - upper-left) / 4
        from_corners_ups = _padded(_before_zero(-guessed * inside) + guessed * weights[1]).index_select(0, down)
        return grad + (from_corners_ups + _before_zero(guessed * weights[0])), None


class _RateOnRows(torch.autograd.Function):
    """:meth:`RatedTensors.cost_on_rows` with its gradient made in the forward pass: the rows'
    residuals and their bits differentiated by hand (the prediction is three products), the other
    tensors' rate by autograd on a leaf of their own, and the whole gradient laid out once. Through
    autograd, the gathers of the rows and of the rows above them, the residuals' pads and
    concatenations and the slices of the flat values each made a gradient of every value; this
    was the longest of a large I-frame's terms (:func:`~.optimise.sum_of_terms`), which the
    others wait for. On the CPU, where it is built, the kernel of ``rate.c`` makes both
    (:func:`_rate_on_rows_compiled`)."""

    @staticmethod
    def forward(ctx: Any, flat: torch.Tensor, rated: RatedTensors, rows: torch.Tensor) -> torch.Tensor:  # noqa: D102
        library = _rate_library() if flat.device.type == "cpu" and flat.dtype == torch.float32 else None
        if library is not None and rated.rate.predicted >= 1 and not rated.rate.contexts:  # an I-frame's tensors
            value, gradient = _rate_on_rows_compiled(library, flat.detach().contiguous(), rated, rows)
            ctx.save_for_backward(gradient)
            return flat.new_tensor(value)
        height, width = rated.shapes[0]
        first = height * width
        grid = flat[:first].view(height, width)
        above = (rows - 1).clamp_min(0)
        residuals = _row_residuals(grid.index_select(0, rows), grid.index_select(0, above), rows)
        step = rated.rate.steps[0]
        v = (residuals / step).abs().reshape(-1)
        mean = total(v) / len(v)
        log_p, d_v, d_scale = _log_mass(v, mean.clamp_min(_MIN_SCALE).reshape(1), rows.new_zeros(1))
        weight = rated.rate.per_pixel * height / len(rows)  # per pixel, and the rows' share of the grid
        bits = -total(log_p) / math.log(2.0) * (height / len(rows))
        others = flat[first:].detach().requires_grad_()
        with torch.enable_grad():
            rest = rated._others.cost(others)
            (rest_gradient,) = torch.autograd.grad(rest, [others])
        through_mean = total(d_scale) * (mean >= _MIN_SCALE).to(v.dtype) / len(v)
        d_residuals = (d_v + through_mean).mul_(-weight / math.log(2.0)).view_as(residuals) * torch.sgn(residuals) / step
        d_values, d_above = _row_residuals_gradient(d_residuals, rows)
        gradient = torch.empty_like(flat)
        rows_part = gradient[:first].zero_().view(height, width)
        rows_part.index_add_(0, rows, d_values).index_add_(0, above, d_above)
        gradient[first:] = rest_gradient
        ctx.save_for_backward(gradient)
        return rated.rate.per_pixel * bits + rest.detach()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:  # noqa: D102
        (gradient,) = ctx.saved_tensors
        return grad * gradient, None, None


def _rate_library() -> ctypes.CDLL | None:
    """The kernel of ``rate.c`` (:func:`~nfcodec.field.fused.compiled`), its function's C types declared."""
    library = compiled(RATE_SOURCE)
    if library is not None:
        pointer, int64, single = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float
        library.nf_rate.argtypes = [pointer, int64, int64, pointer, int64, ctypes.c_int, single, single, single,
                                    ctypes.c_double, pointer, ctypes.POINTER(ctypes.c_double)]
        library.nf_rate.restype = ctypes.c_int
    return library


def _rate_on_rows_compiled(library: ctypes.CDLL, flat: torch.Tensor, rated: RatedTensors, rows: torch.Tensor
                           ) -> tuple[float, torch.Tensor]:
    """:class:`_RateOnRows`'s value and gradient by the kernel of ``rate.c``: each tensor (as a
    matrix of its first dimension's rows) in three passes, the first one's rows ``rows`` only,
    where torch's operators made about a hundred (docs/notes.md#fused-distortion)."""
    grid_rows = rated.shapes[0][0]
    rows = rows.to(torch.int64).contiguous()
    if len(rows) == 0 or int(rows.min()) < 0 or int(rows.max()) >= grid_rows:
        raise ValueError(f"the rate on rows: rows {rows.tolist()[:8]}... of a grid of {grid_rows} rows")
    gradient = torch.zeros_like(flat)
    value, start = 0.0, 0
    for k, (shape, size) in enumerate(zip(rated.shapes, rated.sizes)):
        height = shape[0] if shape else 1
        part, some = slice(start, start + size), k == 0
        share = height / len(rows) if some else 1.0  # the rows' share of the grid
        made = ctypes.c_double()
        status = library.nf_rate(
            flat[part].data_ptr(), height, size // max(height, 1), rows.data_ptr() if some else None,
            len(rows) if some else height, int(k < rated.rate.predicted), rated.rate.steps[k], _MIN_SCALE, _FLOOR,
            -rated.rate.per_pixel * share / math.log(2.0), gradient[part].data_ptr(), ctypes.byref(made))
        if status != 0:
            raise MemoryError("the rate term's kernel could not allocate its buffers")
        value += made.value
        start += size
    return value, gradient


def _row_residuals(values: torch.Tensor, uppers: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """The prediction residuals (:meth:`RatedTensors._coded`) of grid rows ``rows`` holding
    ``values``, below rows holding ``uppers`` (anything for row 0, which has none): the left
    neighbour along row 0 (0 at its start), else the upper one at a row's start and
    (3 left + 2 up - upper-left) / 4 along it."""
    left = torch.nn.functional.pad(values[:, :-1], (1, 0))
    along = torch.cat([uppers[:, :1], (3 * left[:, 1:] + 2 * uppers[:, 1:] - uppers[:, :-1]) / 4], dim=1)
    first = torch.eq(rows, 0).to(values.dtype)[:, None]
    return values - (first * left + (1 - first) * along)


def _row_residuals_gradient(d_residuals: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of :func:`_row_residuals` in its ``values`` and in its ``uppers``, from its
    gradient ``d_residuals``: a residual is its value less the guess, which on row 0 is the left
    value and elsewhere the upper one at a row's start, (3 left + 2 up - upper-left) / 4 along it."""
    first = torch.eq(rows, 0).to(d_residuals.dtype)[:, None]
    guess = -d_residuals
    inside = guess * (1 - first)  # below row 0
    d_left = first * guess[:, 1:] + 0.75 * inside[:, 1:]  # the left value of columns 1 on
    d_values = d_residuals + torch.nn.functional.pad(d_left, (0, 1))
    d_above = torch.cat([inside[:, :1], 0.5 * inside[:, 1:]], dim=1)
    d_above[:, :-1] -= 0.25 * inside[:, 1:]
    return d_values, d_above


def _padded(flat: torch.Tensor) -> torch.Tensor:
    """``flat`` and a zero after it: what an index one past the values reads."""
    return torch.cat([flat, flat.new_zeros(1)])


def _after_zero(flat: torch.Tensor) -> torch.Tensor:
    """``flat`` moved on by one, a zero first: each value's predecessor."""
    return torch.cat([flat.new_zeros(1), flat[:-1]])


def _before_zero(flat: torch.Tensor) -> torch.Tensor:
    """``flat`` moved back by one, a zero last: each value's successor."""
    return torch.cat([flat[1:], flat.new_zeros(1)])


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
                ) -> tuple[torch.Tensor, ...]:
    """What :class:`_Residuals` reads to find the first ``predicted`` grids' residuals in the values
    laid end to end: each value's upper neighbour and the value it is the upper neighbour of (the
    zero one past them all where there is none, or outside those grids), the weights of the left
    and upper neighbours (3 and 2 inside a grid, 1 on its first row and column, 0 where the rule
    takes none), the scale of the guess (1/4 inside, 1 on the edges, 0 outside the grids) and
    whether the upper-left neighbour counts (1.0 inside a grid)."""
    total_size = sum(math.prod(shape) for shape in shapes)
    up, down, weights, scale, inside = [], [], [], [], []
    start = 0
    for k, shape in enumerate(shapes):
        size = math.prod(shape)
        if k < predicted:
            rows, columns = shape
            i, j = np.divmod(np.arange(size), columns)
            within = (i > 0) & (j > 0)
            up.append(np.where(i > 0, start + np.arange(size) - columns, total_size))
            down.append(np.where(i < rows - 1, start + np.arange(size) + columns, total_size))
            weights.append(np.stack([np.where(within, 3.0, j > 0), np.where(within, 2.0, (i > 0) & (j == 0))]))
            scale.append(np.where(within, 0.25, 1.0))
            inside.append(within.astype(np.float64))
        else:
            up.append(np.full(size, total_size))
            down.append(np.full(size, total_size))
            weights.append(np.zeros((2, size)))
            scale.append(np.zeros(size))
            inside.append(np.zeros(size))
        start += size
    return (*(torch.from_numpy(np.concatenate(part)).to(device) for part in (up, down)),
            torch.from_numpy(np.concatenate(weights, axis=1)).float().to(device),
            *(torch.from_numpy(np.concatenate(part)).float().to(device) for part in (scale, inside)))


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
