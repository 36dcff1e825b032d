"""The optimiser loop every fit runs: Adam on a cosine schedule, stopped early, then a rounded phase.

A fit hands :func:`optimise` its trained tensors and a loss over pixel rows
(:func:`loss_function`); the loop draws the batches, decays the learning rate,
stops once the loss flattens (or a target distortion is reached) and, under a
rate term, trains on values rounded to their grids so that it ends on what the
stream stores.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, cast

import torch

from ..field import FramePixels, average, run_concurrently, squared_error
from .presets import Schedule, rounded_iterations
from .rate import RatedTensors

#: A fit on random batches with a target checks the whole frame's distortion every this many iterations.
TARGET_CHECK_ITERATIONS = 10
#: A rounded phase on random batches scores its values on every pixel every this many iterations, and
#: stops once this many more have passed without a lower score (:func:`_rounded_phase`).
ROUNDED_CHECK_ITERATIONS, ROUNDED_PATIENCE = 10, 200

#: ``on_iteration(iteration, iterations, mse)``: a fit's report after each iteration (see :class:`~.frames.FitProgress`).
IterationCallback = Callable[[int, int, torch.Tensor], None]
#: ``loss_of(rows, rounding)``: (loss, distortion) on pixel ``rows`` (None: all), the tensors rounded when ``rounding``.
LossFunction = Callable[[torch.Tensor | None, bool], tuple[torch.Tensor, torch.Tensor]]


class _Adam:
    """Adam iterations on ``params`` under ``schedule``, each on a batch of ``pixels`` (or on
    every pixel), reported to ``on_iteration``."""

    def __init__(self, params: list[torch.Tensor], loss_of: LossFunction, pixels: FramePixels, schedule: Schedule,
                 generator: torch.Generator, on_iteration: IterationCallback | None) -> None:
        self.optimizer = _adam(params, schedule)
        self.loss_of = loss_of
        self.pixels = pixels
        self.schedule = schedule
        self.generator = generator
        self.on_iteration = on_iteration
        self.floor = schedule.lr * schedule.final_lr
        self.batched = schedule.batch_size is not None and schedule.batch_size < pixels.width * pixels.height

    def iterate(self, lr: float, rounding: bool, iteration: int, planned: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One Adam step (an iteration) at ``lr``; its loss, and its distortion when it saw every pixel."""
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        rows = self.pixels.sample(cast(int, self.schedule.batch_size), self.generator) if self.batched else None
        loss, distortion = self.loss_of(rows, rounding)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.on_iteration is not None:
            self.on_iteration(iteration, planned, distortion.detach())
        return loss.detach(), distortion.detach() if rows is None else None


def _adam(params: list[torch.Tensor], schedule: Schedule) -> FusedAdam | torch.optim.Adam:
    """Adam on ``params`` at the schedule's rate and beta2: torch's fused kernel where this torch
    has it for their device (:class:`FusedAdam`; CPU from torch 2.4), one operator a step where
    the default made a dozen (2.8 against 0.25 ms a step for a 640x360 I-frame's 307 000 values
    on one core); else ``torch.optim.Adam``'s default implementation."""
    if FusedAdam.runs_on(params[0].device):
        return FusedAdam(params, schedule.lr, (0.9, schedule.beta2))
    return torch.optim.Adam(params, lr=schedule.lr, betas=(0.9, schedule.beta2))


class FusedAdam:
    """What ``torch.optim.Adam(params, lr, betas, fused=True)`` does, bit for bit, by calling its
    kernel (``torch._fused_adam_``) directly: ``torch.optim``'s optimisers import TorchDynamo on
    first use (1.1 s a process here, 3 % of a 640x360 encode) and wrap each step and
    ``zero_grad`` in it (about 0.1 ms an iteration). ``param_groups[0]["lr"]`` is the rate of
    the next steps; ``zero_grad`` and ``step`` are Adam's."""

    EPS = 1e-8

    def __init__(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float]) -> None:
        self.params = params
        self.param_groups = [{"lr": lr}]
        self.betas = betas
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in params]

    @staticmethod
    @functools.cache
    def runs_on(device: torch.device) -> bool:
        """Whether this torch has Adam's fused kernel for ``device`` (tried once on a value there)."""
        value = torch.zeros(1, device=device)
        try:
            FusedAdam._kernel([value], [value.clone()], [value.clone()], [value.clone()], [value.new_zeros(())],
                              0.0, (0.9, 0.999))
        except (AttributeError, RuntimeError, NotImplementedError):
            return False
        return True

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Forget the gradients (always set to None, as Adam's default does)."""
        for param in self.params:
            param.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every parameter that has a gradient, at the group's rate."""
        trained = [k for k, param in enumerate(self.params) if param.grad is not None]
        if not trained:
            return
        steps = [self.steps[k] for k in trained]
        torch._foreach_add_(steps, 1)
        self._kernel([self.params[k] for k in trained], [cast(torch.Tensor, self.params[k].grad) for k in trained],
                     [self.exp_avgs[k] for k in trained], [self.exp_avg_sqs[k] for k in trained], steps,
                     self.param_groups[0]["lr"], self.betas)

    @staticmethod
    def _kernel(params: list[torch.Tensor], grads: list[torch.Tensor], exp_avgs: list[torch.Tensor],
                exp_avg_sqs: list[torch.Tensor], steps: list[torch.Tensor], lr: float, betas: tuple[float, float]) -> None:
        """Adam's fused update, as ``torch.optim.Adam`` calls it (no weight decay, no AMSGrad)."""
        torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=lr, beta1=betas[0],
                           beta2=betas[1], weight_decay=0.0, eps=FusedAdam.EPS, maximize=False,
                           grad_scale=None, found_inf=None)


def optimise(
    params: list[torch.Tensor],
    loss_of: LossFunction,
    pixels: FramePixels,
    schedule: Schedule,
    generator: torch.Generator,
    *,
    target_loss: float | None = None,
    with_rounded_phase: bool = False,
    on_iteration: IterationCallback | None = None,
    handover: Handover | None = None,
) -> int:
    """Run Adam on ``params`` per ``schedule``; return the number of iterations taken.

    ``loss_of(rows, rounding)`` gives (loss, distortion) on pixel rows ``rows``
    (``None``: all pixels; past the batch size, batches that ``pixels`` draws),
    the tensors seen rounded when ``rounding``. With ``target_loss`` the fit also
    stops as soon as a full-batch distortion reaches it (on random batches,
    checked every :data:`TARGET_CHECK_ITERATIONS`). With ``with_rounded_phase``, the
    schedule's rounded phase follows (:func:`~.presets.rounded_iterations`,
    :func:`_rounded_phase`), its last iterations under the loss of a ``handover``, when
    given. ``on_iteration`` hears of every iteration.
    """
    adam = _Adam(params, loss_of, pixels, schedule, generator, on_iteration)
    planned = schedule.max_iterations + (rounded_iterations(schedule.max_iterations, schedule) if with_rounded_phase else 0)
    taken = _first_phase(adam, planned, target_loss)
    extra = rounded_iterations(taken, schedule) if with_rounded_phase else 0
    later = 0 if handover is None else min(handover.iterations, extra)
    if handover is None or later == 0:
        return taken + _rounded_phase(adam, params, taken, extra)
    ran = _rounded_phase(adam, params, taken, extra - later, taken + extra)
    loss_then = handover.loss()
    if loss_then is not None:
        adam.loss_of = loss_then
    return taken + ran + _rounded_phase(adam, params, taken + ran, later)


@dataclass(frozen=True)
class Handover:
    """The loss that the last ``iterations`` of a fit's rounded phase run under: ``loss()``, asked
    once the iterations before them have ended on their best values (None: the loss stays). The
    same Adam goes on, its moments carried over: a fresh one's first steps move every value by
    the whole rate, and the bikes clip's encode at ``--lambda 1e-5`` whose I-frame restarted Adam
    for the last three quarters ended 0.2 dB lower (docs/notes.md#modelled-phase)."""

    iterations: int
    loss: Callable[[], LossFunction | None]


def _first_phase(adam: _Adam, planned: int, target_loss: float | None) -> int:
    """The iterations on values as they are, at a cosine-decayed rate, until the schedule's budget,
    its early stop or ``target_loss`` ends them; return how many ran (of ``planned`` in all)."""
    schedule = adam.schedule
    window = torch.zeros((), device=adam.pixels.device)
    previous = math.inf
    for iteration in range(schedule.max_iterations):
        progress = iteration / max(schedule.max_iterations - 1, 1)
        lr = adam.floor + (schedule.lr - adam.floor) * 0.5 * (1 + math.cos(math.pi * progress))
        loss, distortion = adam.iterate(lr, False, iteration + 1, planned)
        if target_loss is not None and distortion is None and (iteration + 1) % TARGET_CHECK_ITERATIONS == 0:
            with torch.no_grad():
                distortion = adam.loss_of(None, False)[1]
        if target_loss is not None and distortion is not None and float(distortion) <= target_loss:
            return iteration + 1
        window += loss
        if (iteration + 1) % schedule.patience == 0:
            current = float(window) / schedule.patience
            window.zero_()
            if iteration + 1 >= schedule.min_iterations and previous - current < schedule.tolerance * previous:
                return iteration + 1
            previous = current
    return schedule.max_iterations


def _rounded_phase(adam: _Adam, params: list[torch.Tensor], taken: int, extra: int, planned: int | None = None) -> int:
    """At most ``extra`` iterations on rounded values at the final rate, after ``taken`` (of
    ``planned`` in all, default ``taken + extra``); return how many ran.

    The fit ends on the values whose rounded loss on every pixel was the lowest this phase saw:
    under the straight-through gradient the rounded values jump from iteration to iteration,
    and an I-frame of the calm sample ended 1.8 dB under the best of them (docs/notes.md#release-0.9.5).
    Where every iteration sees every pixel, each iteration's loss is that of the values before
    its update. On random batches the losses of different iterations are not comparable, so the
    values before every :data:`ROUNDED_CHECK_ITERATIONS`-th update (the first included) are scored
    on every pixel, and the phase stops once :data:`ROUNDED_PATIENCE` iterations bring no lower
    score. Ending on its last iteration, a 640x360 I-frame ended 0.7 to 2.4 dB under the best of
    its scored values, most often those before the first update; at 352x288 the phase gained
    until its end (docs/notes.md#batched-rounding).
    """
    best: tuple[float, list[torch.Tensor]] = (math.inf, [])
    best_at = 0
    for iteration in range(extra):
        checked = not adam.batched or iteration % ROUNDED_CHECK_ITERATIONS == 0
        if checked and adam.batched and iteration - best_at >= ROUNDED_PATIENCE:
            extra = iteration
            break
        before = [p.detach().clone() for p in params] if checked else []
        score = _rounded_loss(adam) if checked and adam.batched else None
        loss, _ = adam.iterate(adam.floor, True, taken + iteration + 1, taken + extra if planned is None else planned)
        if checked:
            score = float(loss) if score is None else score  # the loss of the values before this update
            if score < best[0]:
                best, best_at = (score, before), iteration
    if best[1]:
        with torch.no_grad():
            if best[0] < _rounded_loss(adam):
                for param, kept in zip(params, best[1]):
                    param.copy_(kept)
    return extra


def _rounded_loss(adam: _Adam) -> float:
    """The loss of the fit's values as they are now, rounded, on every pixel: in a fit on batches
    where the compiled kernels run, as one batch of every pixel, so that they make its distortion
    (a 640x360 P-frame's score took 47 ms under torch's operators, 25 by the kernels)."""
    pixels = adam.pixels
    every = torch.arange(pixels.width * pixels.height, device=pixels.device) if adam.batched and pixels.fused else None
    with torch.no_grad():
        return float(adam.loss_of(every, True)[0])


#: A term of a loss that a split loss (:func:`loss_function`) makes apart from the others: of the
#: trained values, its value and the part of the distortion it holds (None for the rate term).
Term = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor | None]]
#: ``errors(values, rows, wanted)``: the sum of squared errors of pixel ``rows`` of the trained values
#: against ``wanted`` (3, len(rows)), as :meth:`~nfcodec.field.FramePixels.squared_error` (an I-frame's)
#: or :meth:`~nfcodec.field.FramePixels.adapted_squared_error` (a P-frame's) makes it.
SquaredErrors = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
#: The least pixels of a batch whose loss is split (:func:`loss_function`): a large frame's batches.
SPLIT_PIXELS = 1 << 15


def loss_function(values_of: Callable[[bool], torch.Tensor],
                  colours: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor], target: torch.Tensor,
                  rate: RatedTensors | None = None, row_length: int = 1, split: Split | None = None,
                  rate_rows: Callable[[torch.Tensor], torch.Tensor] | None = None,
                  errors: SquaredErrors | None = None) -> LossFunction:
    """(MSE + rate, MSE) on all pixel rows, or on the rows asked for, of the trained values.

    ``values_of(rounding)`` gives the trained values as the loss sees them (rounded or not),
    ``colours(values, rows)`` the colours of pixel ``rows`` and ``rate`` their rate term, the
    whole frame's, so that it weighs the same on a batch as on every pixel. The MSE is
    taken a channel per row, the layout of the MLP's output underneath
    (:func:`~nfcodec.field.network.mlp`): against an (N, 3) target it read a transposed
    view, and took 2.5x as long with its gradient (1.25 ms against 0.49 at 2^16 pixels).

    With a ``split``, on a batch of :data:`SPLIT_PIXELS` or more, with a rate, the loss is split
    into terms (:func:`sum_of_terms`): the rate, and the distortion of the split's parts of the
    batch (whole runs of ``row_length`` pixels), each made with its own gradient, on as many
    threads as the fit runs on, by ``errors`` when given (else from ``colours``). The split does
    not depend on the thread count, so neither do the bytes. Without a split (a P-frame: its parts
    would each warp every coarse grid again, which made a 640x360 P-frame slower), or without a
    gradient (a batched fit's score of every pixel), the distortion of such a batch is made by
    ``errors`` when given, whole. With ``rate_rows``, a batch's rate term is
    estimated from the rows of the first tensor (a grid of the frame's pixels) that
    ``rate_rows(rows)`` gives, the rows the batch reads (:meth:`~.rate.RatedTensors.cost_on_rows`), unless it
    is every pixel (a batched fit's score, :func:`_rounded_loss`).
    """
    channels = target.t().contiguous()

    def loss_of(rows: torch.Tensor | None, rounding: bool) -> tuple[torch.Tensor, torch.Tensor]:
        values = values_of(rounding)
        read = None if rows is None or rate_rows is None or len(rows) == len(target) else rate_rows(rows)
        if split and rows is not None and rate is not None and len(rows) >= SPLIT_PIXELS and torch.is_grad_enabled():
            count = 3 * len(rows)
            part_errors = errors or (lambda values, part, wanted: squared_error(colours(values, part), wanted))
            terms: list[Term] = [functools.partial(_distortion_part, part_errors, part, channels.index_select(1, part), count)
                                 for part in split.parts(rows, row_length)]
            terms.insert(split.rate_at, functools.partial(_rate_term, rate, read))
            return sum_of_terms(values, terms, torch.get_num_threads() if values.device.type == "cpu" else 1)
        wanted = channels if rows is None else channels.index_select(1, rows)
        if errors and rows is not None and len(rows) >= SPLIT_PIXELS:
            distortion = errors(values, rows, wanted) / (3 * len(rows))
        else:
            distortion = average((colours(values, rows).t() - wanted) ** 2)
        return (distortion if rate is None else distortion + _rate_term(rate, read, values)[0]), distortion

    return loss_of


@dataclass(frozen=True)
class Split:
    """How a large I-frame's batch loss splits into terms made at once (:func:`loss_function`): the
    distortion's parts, each a share of the batch's runs of rows (in order; each but the last
    rounded up), and the rate term's place among them. The threads take the terms in order, each
    the next as it comes free, so the longest goes first."""

    shares: tuple[Fraction, ...]
    rate_at: int

    def parts(self, rows: torch.Tensor, row_length: int) -> list[torch.Tensor]:
        """``rows`` in the split's parts of whole runs of ``row_length`` (the last may end short; none empty)."""
        runs = -(-len(rows) // row_length)
        sizes, left = [], len(rows)
        for share in self.shares[:-1]:
            sizes.append(min(left, math.ceil(share * runs) * row_length))
            left -= sizes[-1]
        return [part for part in rows.split(sizes + [left]) if len(part)]


#: The split when torch's operators make the distortion: the rate term first (the longest), then
#: three equal parts, so that two threads share the work about evenly.
SPLIT_BY_OPERATORS = Split((Fraction(1, 3),) * 3, rate_at=0)
#: The split when the compiled kernels make the terms (:mod:`nfcodec.field.fused`): the rate term
#: takes about a third of the distortion's time, so two parts of two thirds and one third with the
#: rate term between them, one thread making the larger while the other makes the rate term, then
#: the smaller; each part's own gradient of all the values costs too much for more
#: (docs/notes.md#fused-distortion).
SPLIT_BY_KERNELS = Split((Fraction(2, 3), Fraction(1, 3)), rate_at=1)


def split_for(fused: bool) -> Split:
    """:data:`SPLIT_BY_KERNELS` where the fit's squared error is ``fused``, else :data:`SPLIT_BY_OPERATORS`."""
    return SPLIT_BY_KERNELS if fused else SPLIT_BY_OPERATORS


def _distortion_part(errors: SquaredErrors, rows: torch.Tensor, wanted: torch.Tensor, count: int,
                     values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The squared errors of pixel ``rows`` of ``values`` over ``count`` (the batch's channel values): its part of the MSE."""
    part = errors(values, rows, wanted) / count
    return part, part


def _rate_term(rate: RatedTensors, read: torch.Tensor | None, values: torch.Tensor) -> tuple[torch.Tensor, None]:
    """The rate term of ``values`` (estimated from rows ``read`` of the first tensor, when given),
    which holds no distortion."""
    return (rate.cost(values) if read is None else rate.cost_on_rows(values, read)), None


def sum_of_terms(values: torch.Tensor, terms: list[Term], workers: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The sum of ``terms`` of ``values`` and the sum of their distortion parts, the terms made
    with their gradients on ``workers`` threads (:func:`~nfcodec.field.run_concurrently`); the
    gradient of the first sum reaches ``values`` as the sum of theirs. Values and gradients
    are added in the terms' order."""
    return cast(tuple[torch.Tensor, torch.Tensor], _SumOfTerms.apply(values, terms, workers))


class _SumOfTerms(torch.autograd.Function):
    """:func:`sum_of_terms`: each term's value and gradient made in the forward pass, from a
    leaf of its own on the values, so that the terms can be made at once; the backward pass
    is one product."""

    @staticmethod
    def forward(ctx: Any, values: torch.Tensor, terms: list[Term], workers: int  # noqa: D102
                ) -> tuple[torch.Tensor, torch.Tensor]:
        made = run_concurrently([functools.partial(_with_gradient, term, values) for term in terms], workers)
        loss, _, gradient = made[0]  # the first term's own gradient: the others are added into it
        for value, _, term_gradient in made[1:]:
            loss = loss + value
            gradient.add_(term_gradient)
        parts = [part for _, part, _ in made if part is not None]
        distortion = parts[0] if parts else loss.new_zeros(())
        for part in parts[1:]:
            distortion = distortion + part
        ctx.save_for_backward(gradient)
        ctx.mark_non_differentiable(distortion)
        return loss, distortion

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor, _: torch.Tensor) -> tuple[torch.Tensor, None, None]:  # noqa: D102
        (gradient,) = ctx.saved_tensors
        return grad * gradient, None, None


def _with_gradient(term: Term, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """``term``'s value, distortion part and gradient in ``values``, from a leaf of its own on them."""
    leaf = values.detach().requires_grad_()
    with torch.enable_grad():
        value, part = term(leaf)
        (gradient,) = torch.autograd.grad(value, [leaf])
    return value.detach(), None if part is None else part.detach(), gradient
