"""Fitting frames: schedules, presets, the three fits, and the per-frame decisions.

An I-frame is a fresh field overfit to its frame (:func:`fit_base`); a P-frame
is LoRA factors trained on its reference field's matrices (:func:`fit_lora`).
The fits see a field only through its :class:`~nfcodec.field.FramePixels`, so
they train the latent-grid field and the frequency-encoded MLP alike.
:class:`FrameFitter` decides which a frame is (group starts, rate control,
scene cuts) and always fits against the network a decoder rebuilds from the
stored records, so encoder and decoder never drift apart.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..coding import step_code, step_size
from ..errors import SettingsError
from ..field import (
    FramePixels,
    LoRA,
    field_of,
    frame_extent,
    frame_pixels,
    init_lora,
    rebuild,
    reproducible_threads,
    truncate,
)
from ..field.rate import context_bits, laplace_bits, prediction_residuals, rounded
from ..format import (
    Architecture,
    FieldArchitecture,
    Header,
    IFrame,
    LatentArchitecture,
    PFrame,
    StepCodes,
    as_stored,
    pframe_contexts,
    predicted_grids,
)
from .motion import estimate_motion

if TYPE_CHECKING:
    from .settings import EncodeSettings

FrameRecord = IFrame | PFrame

#: The weight of bits against distortion: loss = MSE (colours in [0, 1]) + lambda x bits / pixels.
DEFAULT_LAMBDA = 1e-4
#: Step codes (``nfcodec.coding``) of P-frame factors A and B.
PFRAME_STEPS = (step_code(2**-5), step_code(0.02))
#: The default of :attr:`Schedule.hard_phase`: after its steps a fit trains this fraction more on
#: values rounded to their grids, so the weights it ends on are the ones the stream stores.
HARD_PHASE = 0.1
#: A fit on random batches with a target checks the whole frame's distortion every this many steps.
TARGET_CHECK_STEPS = 10


@dataclass(frozen=True)
class Rate:
    """How a fit sees its tensors stored: a quantisation step per tensor, the
    weight ``per_pixel`` (lambda / pixels) of their bits in the loss, and how many
    leading tensors are coded as prediction residuals (a version 7 I-frame's grids)."""

    steps: tuple[float, ...]
    per_pixel: float
    predicted: int = 0
    #: Whether the tensors are coded by contexts (a version 9 P-frame's): their rate is :func:`context_bits`.
    contexts: bool = False

    def view(self, tensors: list[torch.Tensor], hard: bool) -> list[torch.Tensor]:
        """``tensors`` for the forward pass: as they are, or rounded to their grids in the hard phase."""
        return [rounded(t, s) for t, s in zip(tensors, self.steps)] if hard else tensors

    def cost(self, stored: list[torch.Tensor]) -> torch.Tensor:
        """The rate term of tensors seen through :meth:`view`."""
        return self.per_pixel * sum(laplace_bits(prediction_residuals(t), s) if i < self.predicted
                                    else context_bits(t, s) if self.contexts else laplace_bits(t, s)
                                    for i, (t, s) in enumerate(zip(stored, self.steps)))


@dataclass(frozen=True)
class Schedule:
    """How one fit runs: Adam at ``lr`` (second-moment decay ``beta2``) with cosine decay
    to ``lr * final_lr`` over ``max_steps``, stopped early once the mean loss of a window of
    ``patience`` steps improves on the window before by less than ``tolerance``
    (relative), but never before ``min_steps``. A fit under a rate term then
    trains ``hard_phase`` times the steps it took more, at the final rate, on
    values rounded to their grids, and on every pixel ends on the values of the
    lowest loss that phase saw (see :func:`_optimize`). ``batch_size`` pixels are drawn
    at random per step; ``None`` trains on every pixel each step. ``large``,
    when given, replaces this schedule for frames of more pixels than its
    batch size (see :meth:`for_pixels`). A fit from fresh matrices (an I-frame) first
    trains ``candidates`` fresh draws for :func:`trial_steps` steps each, on values as
    they are, and goes on from the trial that ends at the lowest loss."""

    lr: float
    max_steps: int
    min_steps: int = 0
    patience: int = 25
    tolerance: float = 1e-3
    final_lr: float = 0.05
    beta2: float = 0.999
    batch_size: int | None = None
    large: Schedule | None = None
    hard_phase: float = HARD_PHASE
    candidates: int = 1
    trial: float = 0.0

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.lr) and self.lr > 0):
            problems.append(f"lr must be a positive number, got {self.lr!r}")
        if not 1 <= self.max_steps:
            problems.append(f"max_steps must be at least 1, got {self.max_steps!r}")
        if not 0 <= self.min_steps <= self.max_steps:
            problems.append(f"min_steps must be in [0, max_steps = {self.max_steps}], got {self.min_steps!r}")
        if not 1 <= self.patience:
            problems.append(f"patience must be at least 1 step, got {self.patience!r}")
        if not (math.isfinite(self.tolerance) and self.tolerance >= 0):
            problems.append(f"tolerance must be a number >= 0, got {self.tolerance!r}")
        if not 0 <= self.final_lr <= 1:
            problems.append(f"final_lr must be a fraction in [0, 1], got {self.final_lr!r}")
        if not 0 < self.beta2 < 1:
            problems.append(f"beta2 must be in (0, 1), got {self.beta2!r}")
        if not (math.isfinite(self.hard_phase) and 0 <= self.hard_phase <= 10):
            problems.append(f"hard_phase must be a fraction of the steps in [0, 10], got {self.hard_phase!r}")
        if self.batch_size is not None and not 1 <= self.batch_size:
            problems.append(f"batch_size must be at least 1 pixel, got {self.batch_size!r}")
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or self.candidates < 1:
            problems.append(f"candidates must be an integer of at least 1, got {self.candidates!r}")
        if not (math.isfinite(self.trial) and 0 <= self.trial <= 1):
            problems.append(f"trial must be a fraction of max_steps in [0, 1], got {self.trial!r}")
        if self.large is not None and self.large.batch_size is None:
            problems.append("a large-frame schedule needs a batch_size: it applies to frames of more pixels")
        if problems:
            raise SettingsError("schedule: " + "; ".join(problems))

    def for_pixels(self, pixels: int) -> Schedule:
        """The schedule for a frame of ``pixels``: ``large`` once the frame outgrows its batches."""
        if self.large is not None and self.large.batch_size is not None and pixels > self.large.batch_size:
            return self.large
        return self


@dataclass(frozen=True)
class Preset:
    """A named field architecture with the schedules that fit its I- and P-frames, the
    rank a P-frame gets unless asked otherwise, and how frames are coded: the step
    codes of an I-frame's latent grids and of its layers, the fraction of lambda an
    I-frame fits under (less than 1: every frame of the group is built on it),
    the step codes of the factors A and B of a P-frame's grids and of its layers,
    the step code of its motion grid (in pixels), where its field has one, and the
    scale of a P-frame's first draw of A (:func:`~nfcodec.field.init_lora`)."""

    name: str
    architecture: FieldArchitecture
    iframe: Schedule
    pframe: Schedule
    description: str
    rank: int = 16
    grid_step: int = step_code(2**-3)
    layer_step: int = step_code(2**-8)
    iframe_lambda_scale: float = 0.1
    grid_factor_steps: tuple[int, int] = PFRAME_STEPS
    layer_factor_steps: tuple[int, int] = PFRAME_STEPS
    motion_step: int = step_code(2**-3)
    factor_init: float = 1.0

    def step_codes(self, width: int, height: int) -> StepCodes:
        """The step codes of every tensor a ``width`` x ``height`` stream codes (the header's
        ``steps``): an I-frame's grids then layers; a P-frame's motion grid (if its field
        has one), then factors A, then B."""
        grids = len(self.architecture.grid_shapes(width, height))
        layers = len(self.architecture.layer_shapes())
        (grid_a, grid_b), (layer_a, layer_b) = self.grid_factor_steps, self.layer_factor_steps
        motion = (self.motion_step,) if self.architecture.motion_shape(width, height) else ()
        return StepCodes((self.grid_step,) * grids + (self.layer_step,) * layers,
                         motion + (grid_a,) * grids + (layer_a,) * layers + (grid_b,) * grids + (layer_b,) * layers)


#: Past this many pixels the latent field's fits (and the draft preset's) train on random batches
#: of this size, so a step costs the same at 720p as at 256x256.
LARGE_BATCH = 1 << 16


def _with_large(schedule: Schedule, batch_size: int, hard_phase: float | None = None) -> Schedule:
    """``schedule``, and the same on random batches of ``batch_size`` for frames of more pixels
    (with a rounded phase of ``hard_phase``, when given)."""
    large = replace(schedule, batch_size=batch_size, hard_phase=schedule.hard_phase if hard_phase is None else hard_phase)
    return replace(schedule, large=large)


#: The 0.4 default: the frequency-encoded MLP, its P-frames on random half-frame batches.
MLP_PFRAME = Schedule(lr=1.5e-2, max_steps=140, min_steps=100, tolerance=2e-3, batch_size=4608,
                      large=Schedule(lr=1e-2, max_steps=280, min_steps=25, tolerance=2e-3, batch_size=1 << 14))

PRESETS: dict[str, Preset] = {
    preset.name: preset
    for preset in (
        Preset(
            "default",
            LatentArchitecture(levels=7, hidden_width=16, hidden_layers=2, motion_block=4),
            # Latents start at zero and need a large step size; all steps run, on every pixel up to
            # 2^16 (a step costs about 7 ms at 128x72). Past that, on 2^16 pixels of whole rows: at
            # 640x360 that reached 33.20 dB and 109 kB in 35 s where full steps reached 33.26 dB and
            # 123 kB in 122 s (README, "Large frames"). Then 1500 steps on rounded values: the rate
            # term drives latents under half a step, where the unrounded fit still reads them, and
            # rounding lost 2 to 5 dB that 100 steps could not win back. On 20 frames of the calm
            # sample 1500 gave 32.02 dB for 8 141 B where 100 gave 29.52 dB for 8 078 B (README, "Latent").
            # Large frames round for 600, so a 720p I-frame stays well inside 3 minutes.
            # First two trials of 150 steps, from two draws of the layers: one seed in four drew an I-frame
            # that ended 2.3 to 4.3 dB lower (README, "The latent-grid field").
            _with_large(Schedule(lr=3e-2, max_steps=1000, min_steps=1000, hard_phase=1.5, candidates=2, trial=0.15),
                        LARGE_BATCH, 0.6),
            # P-frames: 100 steps, as 150 gave the same (19 264 B at 33.75 dB against 19 214 B at
            # 33.71 dB on the calm sample) once motion moves the grids, and a step through the warp
            # costs about twice a plain one (16 ms at 128x72). At 2e-2, where 1e-2 gave 14 794 B at
            # 33.59 dB: 15 114 B at 33.74 dB (3e-2: 15 195 B at 33.66 dB; 150 steps at 2e-2: 15 623 B
            # at 33.60 dB); with Adam's second moment over about 100 steps (beta2 0.99, where 0.999
            # barely forgets the first steps of so short a fit) 14 955 B at 33.76 dB (0.95: 14 960 B
            # at 33.77 dB). The RD bench: -2.4 % BD-rate against 1e-2 and 0.999 (README, "Latent").
            _with_large(Schedule(lr=2e-2, max_steps=100, min_steps=100, beta2=0.99), LARGE_BATCH),
            "latent grids (7 levels) moved by 4 x 4-pixel motion, and a 2 x 16 MLP, rank 1 updates: the codec's field",
            # On 20 frames of the calm sample rank 1 gave 0.6 dB more than rank 2 at equal bytes, and
            # these factor steps 0.5 dB more at 2 % fewer bytes than 2^-5 and 2^-4 (README, "Latent").
            # With the long rounded phase, latents on 2^-4 gave 0.2 to 0.5 dB more at equal bytes than
            # on 2^-3 (2^-2: 1.2 dB less; 2^-5: within 0.3 dB of 2^-4 either way). Motion on 4 x 4
            # blocks and 2^-2 pixels: once coded by contexts (format 9), the calm sample's RD settings
            # gave -10 % BD-rate against 8 x 8 blocks on 2^-3 (at --lambda 1e-4 14 003 B at 34.43 dB
            # against 12 845 B at 33.71 dB; 4 x 4 on 2^-3 14 864 B at 34.48 dB, on 2^-1 13 349 B at
            # 33.79 dB; README, "nfcodec 0.9.6"). Before format 9, 8 x 8 on 2^-3 had won (README, "Motion").
            # With that motion, latents on 2^-5: -2.6 % BD-rate against 2^-4 on the calm sample (at
            # --lambda 1e-3 8 386 B at 31.17 dB against 7 973 B at 30.52 dB; at 1e-4 14 882 B at
            # 34.61 dB against 14 003 B at 34.43 dB), and above 0.9.5's curve on the action sample.
            rank=1,
            grid_step=step_code(2**-5),
            layer_step=step_code(2**-7),
            iframe_lambda_scale=0.3,
            grid_factor_steps=(step_code(2**-4), step_code(2**-3)),
            layer_factor_steps=(step_code(2**-4), step_code(0.04)),
            # A drawn at a quarter of LoRA's scale: on the calm sample (50 frames, one core) 14 770 B at
            # 33.61 dB where the full draw gave 16 420 B at 33.67 dB (README, "The latent-grid field").
            factor_init=0.25,
            motion_step=step_code(2**-2),
        ),
        Preset(
            "draft",
            Architecture(frequencies=8, hidden_width=32, hidden_layers=2),
            _with_large(Schedule(lr=5e-3, max_steps=300, min_steps=50), LARGE_BATCH),
            _with_large(Schedule(lr=1e-2, max_steps=40, min_steps=10), LARGE_BATCH),
            "tiny frequency MLP, few steps, for previews and tests",
        ),
        Preset(
            "mlp",
            Architecture(frequencies=10, hidden_width=128, hidden_layers=4),
            # I-frames run all their steps: under the rate term the loss flattens while the fit still gains.
            # P-frames train on random batches of 4608 pixels (half a 128x72 frame): 140 such steps cost
            # about what 70 full ones did; under the rate term 140 steps gave 0.1 dB more and a third
            # fewer bytes than 70 on the calm sample. Past 2^14 pixels, batches of 2^14: at 512x512 that
            # reached 24.5 dB in 13 s where 70 full-batch steps reached 22.5 dB in 110 s (README, "Speed").
            _with_large(Schedule(lr=2e-3, max_steps=1000, min_steps=1000), 1 << 14),
            MLP_PFRAME,
            "nfcodec 0.4's default: frequency MLP of width 128, 4 hidden layers, L = 10",
        ),
        Preset(
            "paper",
            Architecture(frequencies=10, hidden_width=256, hidden_layers=6),
            Schedule(lr=1e-4, max_steps=30000, min_steps=1000, patience=250, tolerance=1e-4, final_lr=1.0,
                     batch_size=1 << 18),
            Schedule(lr=5e-3, max_steps=30000, min_steps=1000, patience=250, tolerance=1e-4, final_lr=1.0,
                     batch_size=1 << 18),
            "the paper's video setup: width 256, 6 hidden layers, L = 10, its learning rates",
        ),
    )
}


@dataclass(frozen=True)
class FrameReport:
    """What encoding one frame gave: its kind, quality, size and cost."""

    frame: int
    kind: str
    psnr: float
    bytes: int
    steps: int
    seconds: float
    rank: int | None = None  #: a P-frame's rank (0: a repeat of its reference)


@dataclass(frozen=True)
class FitProgress:
    """Where a frame's fit stands, after each of its steps: step ``step`` of the ``steps``
    it plans (fewer when it stops early), and ``mse``, the distortion of that step on the
    pixels it trained on (a random batch past the batch size)."""

    frame: int
    kind: str
    step: int
    steps: int
    mse: torch.Tensor  #: a 0-d tensor: reading it costs a device sync, so read it only to show it

    @property
    def psnr(self) -> float:
        """``mse`` as PSNR in dB (colours in [0, 1])."""
        mse = float(self.mse)
        return math.inf if mse <= 0 else -10.0 * math.log10(mse)


#: ``on_step(step, steps, mse)``: a fit's report after each step (see :class:`FitProgress`).
StepCallback = Callable[[int, int, torch.Tensor], None]


#: Rate control trains P-frames to this much above the target: headroom that lets the
#: SVD truncation to a smaller rank, and quantisation, still meet it (1 dB gave the
#: fewest bytes on the calm sample of 0.3, 1 and 2 dB).
TARGET_MARGIN_DB = 1.0
#: Rate control makes a frame an I-frame when its best P-frame misses the target by more than this.
SCENE_CUT_DB = 3.0


def psnr(decoded: np.ndarray, source: np.ndarray) -> float:
    """PSNR in dB between two uint8 images (infinite when they are equal)."""
    mse = float(np.mean((decoded.astype(np.float64) - source.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def frame_generator(seed: int, frame: int) -> torch.Generator:
    """The random source of one frame's fit: depends on the seed and the frame only,
    so any frame can be re-encoded alone and give the same bytes."""
    return torch.Generator().manual_seed(seed * 1_000_003 + frame)


def trial_steps(schedule: Schedule) -> int:
    """How many steps each candidate's trial of a fit from fresh matrices takes under
    ``schedule`` (0: one draw, no trials)."""
    return 0 if schedule.candidates == 1 else max(1, round(schedule.max_steps * schedule.trial))


def most_steps(schedule: Schedule) -> int:
    """The most steps a fit from fresh matrices runs under ``schedule``: its trials, its
    ``max_steps`` and the rounded phase that follows them."""
    return schedule.candidates * trial_steps(schedule) + schedule.max_steps + hard_steps(schedule.max_steps, schedule)


def hard_steps(steps: int, schedule: Schedule) -> int:
    """How many steps on rounded values follow a fit of ``steps`` under ``schedule`` (at least
    one, unless its ``hard_phase`` is 0)."""
    return 0 if schedule.hard_phase == 0 else max(1, round(steps * schedule.hard_phase))


def _optimize(
    params: list[torch.Tensor],
    loss_of: Callable[[torch.Tensor | None, bool], tuple[torch.Tensor, torch.Tensor]],
    pixels: FramePixels,
    schedule: Schedule,
    generator: torch.Generator,
    target_loss: float | None = None,
    hard_phase: bool = False,
    on_step: StepCallback | None = None,
) -> int:
    """Run Adam on ``params`` per ``schedule``; return the number of steps taken.

    ``loss_of(rows, hard)`` gives (loss, distortion) on pixel rows ``rows``
    (``None``: all pixels; past the batch size, batches that ``pixels`` draws),
    the tensors seen rounded when ``hard``. With
    ``target_loss`` the fit also stops as soon as a full-batch distortion
    reaches it (on random batches, checked every :data:`TARGET_CHECK_STEPS`).
    With ``hard_phase``, the schedule's rounded phase follows (:func:`hard_steps`). Where every
    step sees every pixel, the fit ends on the values whose rounded loss was the lowest of that
    phase: under the straight-through gradient the rounded values jump from step to step, and
    an I-frame of the calm sample ended 1.8 dB under the best of them (34.71 dB, where the
    lowest loss gave 36.51 dB for 2 % fewer bytes; README, "The latent-grid field"). On random
    batches the losses of different steps are not comparable, and it ends on its last step.
    ``on_step`` hears of every step.
    """
    optimizer = torch.optim.Adam(params, lr=schedule.lr, betas=(0.9, schedule.beta2))
    floor = schedule.lr * schedule.final_lr
    batched = schedule.batch_size is not None and schedule.batch_size < pixels.width * pixels.height
    window = torch.zeros((), device=pixels.device)
    previous = math.inf

    def extra_steps(taken: int) -> int:
        return hard_steps(taken, schedule) if hard_phase else 0

    def step_once(lr: float, hard: bool, step: int, planned: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One Adam step; its loss, and its distortion when it saw every pixel."""
        for group in optimizer.param_groups:
            group["lr"] = lr
        rows = pixels.sample(schedule.batch_size, generator) if batched else None
        loss, distortion = loss_of(rows, hard)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if on_step is not None:
            on_step(step, planned, distortion.detach())
        return loss.detach(), distortion.detach() if rows is None else None

    taken = schedule.max_steps
    planned = schedule.max_steps + extra_steps(schedule.max_steps)
    for step in range(schedule.max_steps):
        progress = step / max(schedule.max_steps - 1, 1)
        loss, distortion = step_once(floor + (schedule.lr - floor) * 0.5 * (1 + math.cos(math.pi * progress)), False,
                                     step + 1, planned)
        if target_loss is not None and distortion is None and (step + 1) % TARGET_CHECK_STEPS == 0:
            with torch.no_grad():
                distortion = loss_of(None, False)[1]
        if target_loss is not None and distortion is not None and float(distortion) <= target_loss:
            taken = step + 1
            break
        window += loss
        if (step + 1) % schedule.patience == 0:
            current = float(window) / schedule.patience
            window.zero_()
            if step + 1 >= schedule.min_steps and previous - current < schedule.tolerance * previous:
                taken = step + 1
                break
            previous = current
    extra = extra_steps(taken)
    best: tuple[float, list[torch.Tensor]] = (math.inf, [])
    for step in range(extra):
        before = [] if batched else [p.detach().clone() for p in params]
        loss, _ = step_once(floor, True, taken + step + 1, taken + extra)
        if before and float(loss) < best[0]:  # the loss of the values before this step's update
            best = (float(loss), before)
    if best[1]:
        with torch.no_grad():
            if best[0] < float(loss_of(None, True)[0]):
                for param, kept in zip(params, best[1]):
                    param.copy_(kept)
    return taken + extra


def _mse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return torch.mean((prediction - target) ** 2)


def _loss(forward: Callable[[torch.Tensor | None, bool], torch.Tensor], target: torch.Tensor,
          rate: Callable[[bool], torch.Tensor] | None = None):
    """(MSE + rate, MSE) of ``forward`` on all pixel rows, or on the rows asked for.

    ``forward(rows, hard)`` and ``rate(hard)`` see the tensors as stored; the
    rate is the whole frame's, so it weighs the same on a batch as on every pixel.
    """

    def loss_of(rows: torch.Tensor | None, hard: bool) -> tuple[torch.Tensor, torch.Tensor]:
        distortion = _mse(forward(rows, hard), target if rows is None else target[rows])
        return (distortion if rate is None else distortion + rate(hard)), distortion

    return loss_of


def fit_base(
    pixels: FramePixels,
    target: torch.Tensor,
    schedule: Schedule,
    generator: torch.Generator,
    rate: Rate | None = None,
    on_step: StepCallback | None = None,
) -> tuple[list[torch.Tensor], int]:
    """Overfit a fresh field to ``target`` (N, 3), the colours of ``pixels``
    (under ``rate``, when given: their bits in the loss, a final phase on rounded values).

    Under a schedule with ``candidates`` the fit goes on from the best of that many
    trials (:class:`Schedule`): on the calm and action samples, seeds 0 to 3 at lambda
    1e-4 and 1e-3, seed 1's single draw ended 2.3 to 4.3 dB under the best of the other
    seeds' I-frames (README, "The latent-grid field").

    Returns the field's matrices and the number of steps taken, the trials' included.
    """
    schedule = schedule.for_pixels(len(target))
    trials = trial_steps(schedule)
    if trials == 0:
        return fit_full(pixels, target, pixels.fresh(generator), schedule, generator, rate, on_step)
    trial = replace(schedule, max_steps=trials, min_steps=trials, hard_phase=0.0, large=None, candidates=1)
    batched = schedule.batch_size is not None and schedule.batch_size < len(target)
    rows = pixels.sample(schedule.batch_size, generator) if batched else None  # one batch scores every trial
    tried = schedule.candidates * trials
    planned = most_steps(schedule)
    best: tuple[float, list[torch.Tensor]] | None = None
    for k in range(schedule.candidates):
        weights, _ = fit_full(pixels, target, pixels.fresh(generator), trial, generator, rate,
                              _shifted(on_step, k * trials, planned))
        loss = _loss_now(pixels, target, weights, rows, rate)
        if best is None or loss < best[0]:
            best = (loss, weights)
    assert best is not None
    weights, steps = fit_full(pixels, target, best[1], schedule, generator, rate, _shifted(on_step, tried, planned))
    return weights, tried + steps


def _shifted(on_step: StepCallback | None, before: int, planned: int) -> StepCallback | None:
    """``on_step`` for a fit that follows ``before`` steps of one of ``planned`` in all."""
    if on_step is None:
        return None
    return lambda step, _, mse: on_step(before + step, planned, mse)


def _loss_now(pixels: FramePixels, target: torch.Tensor, weights: list[torch.Tensor], rows: torch.Tensor | None,
              rate: Rate | None) -> float:
    """The loss a fit of ``weights`` minimises (distortion, plus the rate under ``rate``), on pixel ``rows``."""
    with torch.no_grad():
        loss = _loss(lambda r, hard: pixels.colours(weights, r), target, None if rate is None else
                     lambda hard: rate.cost(weights))(rows, False)[0]
    return float(loss)


def fit_full(
    pixels: FramePixels,
    target: torch.Tensor,
    weights: list[torch.Tensor],
    schedule: Schedule,
    generator: torch.Generator,
    rate: Rate | None = None,
    on_step: StepCallback | None = None,
) -> tuple[list[torch.Tensor], int]:
    """Train every matrix, starting from ``weights`` (left untouched), towards ``target``:
    an I-frame fit from fresh matrices, or the paper's full fine-tuning from a base."""
    trained = [w.detach().clone().requires_grad_() for w in weights]
    if rate is None:
        loss_of = _loss(lambda rows, hard: pixels.colours(trained, rows), target)
    else:
        views: dict[bool, list[torch.Tensor]] = {}

        def forward(rows: torch.Tensor | None, hard: bool) -> torch.Tensor:
            views[hard] = rate.view(trained, hard)
            return pixels.colours(views[hard], rows)

        loss_of = _loss(forward, target, lambda hard: rate.cost(views[hard]))
    steps = _optimize(trained, loss_of, pixels, schedule.for_pixels(len(target)), generator,
                      hard_phase=rate is not None, on_step=on_step)
    return [w.detach() for w in trained], steps


def fit_lora(
    pixels: FramePixels,
    target: torch.Tensor,
    weights: list[torch.Tensor],
    rank: int,
    schedule: Schedule,
    generator: torch.Generator,
    target_loss: float | None = None,
    rate: Rate | None = None,
    ranks: list[int] | None = None,
    on_step: StepCallback | None = None,
    motion: torch.Tensor | None = None,
    init_scale: float = 1.0,
) -> tuple[LoRA, torch.Tensor | None, int]:
    """Train factors on every matrix of the frozen ``weights`` towards ``target``, of rank
    ``rank`` (matrix i of ``ranks[i]``, when given), stopping early once the MSE reaches
    ``target_loss``, when given; under ``rate``, when given, the bits of A then B of every
    matrix in the loss, a final phase on rounded values. With ``motion``, a start for the
    latent field's motion grid, the grids are warped by a motion grid trained along
    (first among the tensors ``rate`` steps). A starts at ``init_scale`` times LoRA's draw.

    Returns the factors, the motion grid (None without one) and the number of steps taken.
    """
    lora = init_lora(weights, rank, generator, ranks, init_scale)
    moving = [] if motion is None else [motion.detach().clone().requires_grad_()]
    trained = moving + lora.parameters()
    views: dict[bool, list[torch.Tensor]] = {}

    def forward(rows: torch.Tensor | None, hard: bool) -> torch.Tensor:
        views[hard] = trained if rate is None else rate.view(trained, hard)
        factors = views[hard][len(moving):]
        update = LoRA(factors[:len(weights)], factors[len(weights):], rank)
        return pixels.adapted(weights, update, rows, views[hard][0] if moving else None)

    cost = None if rate is None else (lambda hard: rate.cost(views[hard]))
    steps = _optimize(trained, _loss(forward, target, cost), pixels,
                      schedule.for_pixels(len(target)), generator, target_loss,
                      hard_phase=rate is not None, on_step=on_step)
    fitted = LoRA([a.detach() for a in lora.lora_A], [b.detach() for b in lora.lora_B], rank)
    return fitted, moving[0].detach() if moving else None, steps


def with_steps(preset: Preset, iframe_steps: int | None = None, pframe_steps: int | None = None) -> Preset:
    """``preset`` with its step budgets replaced where given (for large frames too)."""
    for steps in (iframe_steps, pframe_steps):
        if steps is not None and steps < 1:
            raise SettingsError(f"a step budget must be at least 1, got {steps}")

    def budget(schedule: Schedule, steps: int | None) -> Schedule:
        if steps is None:
            return schedule
        large = None if schedule.large is None else budget(schedule.large, steps)
        return replace(schedule, max_steps=steps, min_steps=min(schedule.min_steps, steps), large=large)

    return replace(preset, iframe=budget(preset.iframe, iframe_steps), pframe=budget(preset.pframe, pframe_steps))


class FrameFitter:
    """Fits the frames of a stream with ``header`` under ``settings``, one after another.

    A frame starts a group (an I-frame) when ``settings.starts_group`` says so,
    or when rate control finds that no update of the last network comes
    within :data:`SCENE_CUT_DB` of the target PSNR; otherwise it is a P-frame
    on its reference: the previous frame (sequential) or the group's I-frame
    (independent). It keeps the decoded networks of the group's I-frame and
    of the last frame, so it must be shown each frame's record as stored
    (:meth:`take`), in order. Its tensor maths run on a fixed number of
    threads (:func:`~nfcodec.field.fit_threads`), so its records do not
    depend on the caller's thread settings.
    """

    def __init__(self, header: Header, settings: EncodeSettings, device: torch.device) -> None:
        self.header = header
        self.settings = settings
        self.preset = settings.fits
        self.device = device
        self._extent = frame_extent(header.width, header.height)
        self._pixels = frame_pixels(header.architecture, header.width, header.height, self._extent, device)
        self._steps = header.steps or self.preset.step_codes(header.width, header.height)
        self._key: tuple[int, list[torch.Tensor]] | None = None
        self._previous: list[torch.Tensor] | None = None
        #: Hears of every step of every fit, to show progress inside a frame.
        self.on_step: Callable[[FitProgress], None] | None = None

    @property
    def key(self) -> tuple[int, list[torch.Tensor]] | None:
        """The current group's I-frame: its number and decoded network (None before frame 0)."""
        return self._key

    @property
    def previous(self) -> list[torch.Tensor] | None:
        """The decoded network of the last frame taken (None before frame 0)."""
        return self._previous

    @reproducible_threads()
    def fit(self, frame: int, image: np.ndarray) -> tuple[FrameRecord, int]:
        """The record of ``frame`` (before storage) and the steps its fit took."""
        target = torch.from_numpy(image).to(self.device).reshape(-1, 3).to(torch.float32) / 255.0
        if self._key is None or self.settings.starts_group(frame):
            return self._fit_iframe(frame, target)
        record, steps, score = self._fit_pframe(frame, target, image)
        target_psnr = self.settings.target_psnr
        if target_psnr is not None and score < target_psnr - SCENE_CUT_DB:
            candidate, more = self._fit_iframe(frame, target)  # a scene cut: no update of the last network fits
            steps += more
            if self._score(self._weights_of(as_stored(candidate, self.header)), image) > score:
                record = candidate
        return record, steps

    @reproducible_threads()
    def take(self, stored: FrameRecord) -> list[torch.Tensor]:
        """Move on past ``stored`` (a record as a reader decodes it); return its network."""
        weights = self._weights_of(stored)
        if isinstance(stored, IFrame):
            self._key = (stored.frame, weights)
        self._previous = weights
        return weights

    @reproducible_threads()
    def score(self, weights: list[torch.Tensor], image: np.ndarray) -> float:
        """PSNR of the network ``weights`` rendered at the stream size, against ``image``."""
        return self._score(weights, image)

    def _score(self, weights: list[torch.Tensor], image: np.ndarray) -> float:
        return psnr(self._render(weights), image)

    def _render(self, weights: list[torch.Tensor]) -> np.ndarray:
        """The field of ``weights`` at the stream size, as decoded frames show it."""
        return field_of(self.header.architecture, weights, self._extent).render(self.header.width, self.header.height)

    def _motion_start(self, reference: list[torch.Tensor], image: np.ndarray,
                      shown: np.ndarray | None = None) -> torch.Tensor | None:
        """Where a P-frame's motion grid starts: the flow from the frame of the network
        ``reference`` (``shown``, when already rendered) to ``image``; None for a field without motion."""
        shape = self.header.architecture.motion_shape(self.header.width, self.header.height)
        if shape is None:
            return None
        shown = self._render(reference) if shown is None else shown
        return torch.from_numpy(estimate_motion(shown, image, shape)).to(self.device)

    def _rate(self, codes: tuple[int, ...], scale: float, predicted: int = 0, contexts: bool = False) -> Rate:
        """The rate term of tensors stored on the grids of step ``codes``, at ``scale`` x lambda,
        the first ``predicted`` coded as prediction residuals, the rest by contexts where asked."""
        pixels = self.header.width * self.header.height
        return Rate(tuple(float(step_size(c)) for c in codes), self.settings.rd_lambda * scale / pixels, predicted,
                    contexts)

    def _iframe_rate(self) -> Rate:
        return self._rate(self._steps.iframe, self.preset.iframe_lambda_scale, predicted_grids(self.header))

    def _pframe_rate(self) -> Rate:
        return self._rate(self._steps.pframe, 1.0, contexts=pframe_contexts(self.header))

    def _fit_iframe(self, frame: int, target: torch.Tensor) -> tuple[IFrame, int]:
        weights, steps = fit_base(self._pixels, target, self.preset.iframe, frame_generator(self.settings.seed, frame),
                                  self._iframe_rate(), self._reporter(frame, IFrame.type))
        return IFrame(frame, [t.cpu().numpy() for t in weights], list(self._steps.iframe)), steps

    def _fit_pframe(self, frame: int, target: torch.Tensor, image: np.ndarray) -> tuple[PFrame, int, float]:
        """The P-frame of ``frame``, its steps and (under rate control) its PSNR.

        With a target PSNR: a frame the reference already explains costs a
        rank-0 record; otherwise training stops once the target is reached,
        and the record keeps the smallest rank (truncating the update by SVD)
        whose stored form still reaches it.
        """
        assert self._key is not None
        ref = frame - 1 if self.header.mode == "sequential" else self._key[0]
        reference = self._reference_weights(ref)
        generator = frame_generator(self.settings.seed, frame)
        target_psnr = self.settings.target_psnr
        rate = self._pframe_rate()
        if target_psnr is None:
            lora, motion, steps = fit_lora(self._pixels, target, reference, self.header.rank, self.preset.pframe,
                                           generator, rate=rate, ranks=self._ranks(self.header.rank),
                                           on_step=self._reporter(frame, PFrame.type),
                                           motion=self._motion_start(reference, image), init_scale=self.preset.factor_init)
            return self._pframe(frame, ref, lora, motion), steps, math.nan
        shown = self._render(reference)
        score = psnr(shown, image)
        if score >= target_psnr:
            return self._pframe(frame, ref, LoRA([], [], 0)), 0, score
        start = self._motion_start(reference, image, shown)
        goal = 10 ** (-(target_psnr + TARGET_MARGIN_DB) / 10)
        lora, motion, steps = fit_lora(self._pixels, target, reference, self.header.rank, self.preset.pframe, generator,
                                       goal, rate, self._ranks(self.header.rank), self._reporter(frame, PFrame.type),
                                       start, self.preset.factor_init)
        for rank in [r for r in (1, 2, 4, 8, 16, 32, 64, 128) if r < lora.rank] + [lora.rank]:
            cut = truncate(lora, rank, self._ranks(rank)) if rank < lora.rank else lora
            record = self._pframe(frame, ref, cut, motion)
            score = self._score(self._weights_of(as_stored(record, self.header)), image)
            if score >= target_psnr:
                break
        return record, steps, score

    def planned_steps(self) -> tuple[int, int]:
        """The most steps an I-frame's and a P-frame's fit run at this stream's size,
        their rounded phase included (the default presets run them all)."""
        pixels = self.header.width * self.header.height
        schedules = [schedule.for_pixels(pixels) for schedule in (self.preset.iframe, self.preset.pframe)]
        return tuple(most_steps(s) for s in schedules)

    @reproducible_threads()
    def time_steps(self, steps: int = 3) -> tuple[float, float, float]:
        """Seconds a step of this stream's I-frame fit and of its P-frame fit take here,
        and the render that scores a frame, for estimating an encode's duration.

        Timed on throwaway fits of a grey frame under the stream's own rate terms, each
        after an untimed one; nothing here touches the stream or the random state of
        its fits.
        """
        pixels = self.header.width * self.header.height
        target = torch.full((pixels, 3), 0.5, device=self.device)
        generator = torch.Generator().manual_seed(0)
        iframe_rate, pframe_rate = self._iframe_rate(), self._pframe_rate()

        def only(schedule: Schedule, count: int) -> Schedule:
            return replace(schedule.for_pixels(pixels), max_steps=count, min_steps=count, large=None, candidates=1)

        def iframe(count: int) -> list[torch.Tensor]:
            return fit_base(self._pixels, target, only(self.preset.iframe, count), generator, iframe_rate)[0]

        weights = iframe(1)

        grey = np.full((self.header.height, self.header.width, 3), 128, np.uint8)
        start = self._motion_start(weights, grey)

        def pframe(count: int) -> None:
            fit_lora(self._pixels, target, weights, self.header.rank, only(self.preset.pframe, count), generator,
                     rate=pframe_rate, ranks=self._ranks(self.header.rank), motion=start,
                     init_scale=self.preset.factor_init)

        taken = [steps + hard_steps(steps, s.for_pixels(pixels)) for s in (self.preset.iframe, self.preset.pframe)]
        return (_seconds(lambda: iframe(steps), self.device) / taken[0],
                _seconds(lambda: pframe(steps), self.device, warm=lambda: pframe(1)) / taken[1],
                _seconds(lambda: self._score(weights, grey), self.device))

    def _reporter(self, frame: int, kind: str) -> StepCallback | None:
        """The step callback of a fit of ``frame`` as a ``kind`` record, feeding :attr:`on_step`."""
        on_step = self.on_step
        if on_step is None:
            return None
        return lambda step, steps, mse: on_step(FitProgress(frame, kind, step, steps, mse))

    def _ranks(self, rank: int) -> list[int]:
        """The factor rank of every matrix in a P-frame of ``rank`` (``factor_shapes``: A's rows)."""
        shapes = self.header.architecture.factor_shapes(rank, self.header.width, self.header.height)
        return [rows for rows, _ in shapes[:len(shapes) // 2]]

    def _pframe(self, frame: int, ref: int, lora: LoRA, motion: torch.Tensor | None = None) -> PFrame:
        if lora.rank == 0:
            return as_stored(PFrame(frame, ref, 0, [], []), self.header)
        return PFrame(frame, ref, lora.rank, [a.cpu().numpy() for a in lora.lora_A], [b.cpu().numpy() for b in lora.lora_B],
                      list(self._steps.pframe), None if motion is None else motion.cpu().numpy())

    def _reference_weights(self, ref: int) -> list[torch.Tensor]:
        """The decoded network of frame ``ref``: the group's I-frame or the previous frame."""
        assert self._key is not None and self._previous is not None
        return self._key[1] if ref == self._key[0] else self._previous

    def _weights_of(self, record: FrameRecord) -> list[torch.Tensor]:
        """The network a decoder builds from the stored ``record``."""
        reference = None if isinstance(record, IFrame) else self._reference_weights(record.ref)
        return rebuild(record, reference, self.device, f"frame {record.frame}", self.header)


def _seconds(work: Callable[[], object], device: torch.device, warm: Callable[[], object] | None = None) -> float:
    """Wall seconds ``work`` takes on ``device`` (after ``warm``, untimed, when given)."""
    if warm is not None:
        warm()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    began = time.perf_counter()
    work()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - began
