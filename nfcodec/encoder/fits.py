"""The three fits: a fresh field for an I-frame, full fine-tuning, and LoRA factors for a P-frame.

An I-frame is a fresh field overfit to its frame (:func:`fit_base`); a P-frame
is LoRA factors trained on its reference field's matrices (:func:`fit_lora`).
The fits see a field only through its :class:`~nfcodec.field.FramePixels`, so
they train the latent-grid field and the frequency-encoded MLP alike; each runs
:func:`~.optimise.optimise`, under a :class:`~.rate.Rate` when its bits count.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import cast

import torch

from ..field import Blend, FramePixels, LatentPixels, LoRA, init_lora, matrices_of
from .optimise import Handover, IterationCallback, LossFunction, loss_function, optimise, split_for
from .presets import Schedule, most_iterations, trial_iterations
from .rate import Rate, RatedTensors


def fit_base(
    pixels: FramePixels,
    target: torch.Tensor,
    schedule: Schedule,
    generator: torch.Generator,
    *,
    rate: Rate | None = None,
    on_iteration: IterationCallback | None = None,
    switch: RateSwitch | None = None,
) -> tuple[list[torch.Tensor], int]:
    """Overfit a fresh field to ``target`` (N, 3), the colours of ``pixels``
    (under ``rate``, when given: their bits in the loss, a final phase on rounded values, its
    last iterations under the rate of a ``switch``, when given).

    Under a schedule with ``candidates`` the fit goes on from the best of that many
    trials (:class:`Schedule`): on the calm and action samples, seeds 0 to 3 at lambda
    1e-4 and 1e-3, seed 1's single draw ended 2.3 to 4.3 dB under the best of the other
    seeds' I-frames (docs/notes.md#release-0.9.4).

    Returns the field's matrices and the number of iterations taken, the trials' included.
    """
    schedule = schedule.for_pixels(len(target))
    trials = trial_iterations(schedule)
    if trials == 0:
        return fit_full(pixels, target, pixels.fresh(generator), schedule, generator, rate=rate, on_iteration=on_iteration,
                        switch=switch)
    trial = replace(schedule, max_iterations=trials, min_iterations=trials, rounded_phase=0.0, large=None, candidates=1)
    batched = schedule.batch_size is not None and schedule.batch_size < len(target)
    rows = pixels.sample(cast(int, schedule.batch_size), generator) if batched else None  # one batch scores every trial
    tried = schedule.candidates * trials
    planned = most_iterations(schedule)
    best: tuple[float, list[torch.Tensor]] | None = None
    for k in range(schedule.candidates):
        weights, _ = fit_full(pixels, target, pixels.fresh(generator), trial, generator, rate=rate,
                              on_iteration=_shifted(on_iteration, k * trials, planned))
        loss = _loss_now(pixels, target, weights, rows, rate)
        if best is None or loss < best[0]:
            best = (loss, weights)
    assert best is not None
    weights, iterations = fit_full(pixels, target, best[1], schedule, generator, rate=rate,
                                   on_iteration=_shifted(on_iteration, tried, planned), switch=switch)
    return weights, tried + iterations


def _shifted(on_iteration: IterationCallback | None, before: int, planned: int) -> IterationCallback | None:
    """``on_iteration`` for a fit that follows ``before`` iterations of one of ``planned`` in all."""
    if on_iteration is None:
        return None
    return lambda iteration, _, mse: on_iteration(before + iteration, planned, mse)


def _loss_now(pixels: FramePixels, target: torch.Tensor, weights: list[torch.Tensor], rows: torch.Tensor | None,
              rate: Rate | None) -> float:
    """The loss a fit of ``weights`` minimises (distortion, plus the rate under ``rate``), on pixel ``rows``."""
    packed = Packed(weights)
    rated = None if rate is None else rate.of(packed.shapes, packed.flat.device)
    with torch.no_grad():
        loss = loss_function(lambda rounding: packed.flat, lambda values, r: pixels.colours(packed.unpack(values), r),
                             target, rated)(rows, False)[0]
    return float(loss)


def fit_full(
    pixels: FramePixels,
    target: torch.Tensor,
    weights: list[torch.Tensor],
    schedule: Schedule,
    generator: torch.Generator,
    *,
    rate: Rate | None = None,
    on_iteration: IterationCallback | None = None,
    switch: RateSwitch | None = None,
) -> tuple[list[torch.Tensor], int]:
    """Train every matrix, starting from ``weights`` (left untouched), towards ``target``:
    an I-frame fit from fresh matrices, or the paper's full fine-tuning from a base (the last
    iterations of its rounded phase under the rate of a ``switch``, when given)."""
    packed = Packed(weights)

    def switched() -> LossFunction | None:
        assert switch is not None
        then = switch.rate_of([w.detach() for w in packed.unpack()])
        return None if then is None else _field_loss(pixels, target, packed, then)

    schedule = schedule.for_pixels(len(target))
    noise = generator if schedule.noise else None
    iterations = optimise([packed.flat], _field_loss(pixels, target, packed, rate, noise), pixels,
                          schedule, generator, with_rounded_phase=rate is not None,
                          on_iteration=on_iteration, handover=None if switch is None else Handover(switch.iterations, switched))
    return [w.detach() for w in packed.unpack()], iterations


@dataclass(frozen=True)
class RateSwitch:
    """The rate that the last ``iterations`` of a fit's rounded phase run under (an I-frame's grids
    under their context model): ``rate_of(weights)``, made from the values the iterations before
    them ended on (None: the rate stays)."""

    iterations: int
    rate_of: Callable[[list[torch.Tensor]], Rate | None]


def _field_loss(pixels: FramePixels, target: torch.Tensor, packed: Packed, rate: Rate | None,
                noise: torch.Generator | None = None) -> LossFunction:
    """The loss of a fit of every matrix of a field, ``packed``, towards ``target`` (under ``rate``, when
    given, its values seen with the ``noise`` it draws before the rounded phase)."""
    rated = None if rate is None else rate.of(packed.shapes, packed.flat.device)
    return loss_function(_seen(packed, rated, noise), lambda values, rows: pixels.colours(packed.unpack(values), rows),
                         target, rated, pixels.width, split_for(pixels.fused), _grid_rows(pixels, packed, rate),
                         lambda values, rows, wanted: pixels.squared_error(packed.unpack(values), rows, wanted))


def fit_lora(
    pixels: FramePixels,
    target: torch.Tensor,
    weights: list[torch.Tensor] | Blend,
    rank: int,
    schedule: Schedule,
    generator: torch.Generator,
    *,
    target_loss: float | None = None,
    rate: Rate | None = None,
    ranks: list[int] | None = None,
    on_iteration: IterationCallback | None = None,
    motion: torch.Tensor | None = None,
    init_scale: float = 1.0,
    residual: bool = False,
) -> tuple[LoRA, torch.Tensor | None, int]:
    """Train factors on every matrix of the frozen ``weights`` towards ``target``, of rank
    ``rank`` (matrix i of ``ranks[i]``, when given), stopping early once the MSE reaches
    ``target_loss``, when given; under ``rate``, when given, the bits of A then B of every
    matrix in the loss, a final phase on rounded values. With ``motion``, a start for the
    latent field's motion grid, the grids are warped by a motion grid trained along
    (first among the tensors ``rate`` iterations). With ``residual``, a dense update of matrix 0
    (the latent field's finest grid) is trained along from zero, last among the tensors ``rate``
    sees. A starts at ``init_scale`` times LoRA's draw. A B-frame's ``weights`` are the
    :class:`~nfcodec.field.Blend` of its references, each moved by its half of the motion grid.

    Returns the factors (and the residual), the motion grid (None without one) and the number of
    iterations taken.
    """
    matrices = matrices_of(weights)
    lora = init_lora(matrices, rank, generator, ranks, init_scale)
    moving = 0 if motion is None else 1
    dense = [torch.zeros_like(matrices[0])] if residual else []
    packed = Packed(([] if motion is None else [motion]) + lora.parameters() + dense)
    rated = None if rate is None else rate.of(packed.shapes, packed.flat.device)

    def update(tensors: list[torch.Tensor]) -> LoRA:
        """The update of the fit's ``tensors``: the factors after the motion grid, the residual last."""
        factors = tensors[moving:len(tensors) - len(dense)]
        half = len(factors) // 2
        return LoRA(factors[:half], factors[half:], rank, tensors[-1] if dense else None)

    def colours(values: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        tensors = packed.unpack(values)
        return pixels.adapted(weights, update(tensors), rows, tensors[0] if moving else None)

    def errors(values: torch.Tensor, rows: torch.Tensor, wanted: torch.Tensor) -> torch.Tensor:
        tensors = packed.unpack(values)
        return pixels.adapted_squared_error(weights, update(tensors), rows, wanted, tensors[0] if moving else None)

    schedule = schedule.for_pixels(len(target))
    loss_of = loss_function(_seen(packed, rated, generator if schedule.noise else None), colours, target, rated,
                            pixels.width, errors=errors)
    iterations = optimise([packed.flat], loss_of, pixels, schedule, generator, target_loss=target_loss,
                     with_rounded_phase=rate is not None, on_iteration=on_iteration)
    tensors = [t.detach() for t in packed.unpack()]
    return update(tensors), tensors[0] if moving else None, iterations


def _grid_rows(pixels: FramePixels, packed: Packed, rate: Rate | None) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """Where the first tensor is a predicted grid of the frame's pixels (the latent field's level 0):
    the rows of it that a batch of whole pixel rows reads, for the batch's estimate of the rate term."""
    if rate is None or rate.predicted == 0 or not isinstance(pixels, LatentPixels):
        return None
    return pixels.image_rows


def _seen(packed: Packed, rated: RatedTensors | None, noise: torch.Generator | None = None) -> Callable[[bool], torch.Tensor]:
    """``packed``'s values as its fit's loss sees them, ``rounding`` or not: as they are, or
    through the rate term's :meth:`~.rate.RatedTensors.view` (with the ``noise`` it draws, when given)."""
    return lambda rounding: packed.flat if rated is None else rated.view(packed.flat, rounding, noise)


class Packed:
    """A fit's tensors laid end to end in one trained leaf tensor (:attr:`flat`), seen as the
    tensors through :meth:`unpack`: one rounding, one rate term (:class:`~.rate.RatedTensors`)
    and one Adam update for all of them, where each tensor had its own operators. Adam is
    elementwise, so it trains them as it would train them one by one."""

    def __init__(self, tensors: list[torch.Tensor]) -> None:
        self.shapes = tuple(tuple(t.shape) for t in tensors)
        self.sizes = [t.numel() for t in tensors]
        self.flat = torch.cat([t.detach().reshape(-1) for t in tensors]).requires_grad_()

    def unpack(self, flat: torch.Tensor | None = None) -> list[torch.Tensor]:
        """The tensors of ``flat`` (default :attr:`flat`), views in their shapes; a gradient flows back as one."""
        parts = (self.flat if flat is None else flat).split(self.sizes)
        return [part.view(shape) for part, shape in zip(parts, self.shapes)]
