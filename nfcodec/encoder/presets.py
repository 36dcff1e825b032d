"""Presets: a field architecture with the schedules that fit its frames and the steps it codes on.

A :class:`Schedule` says how one fit runs (its optimiser, its budget, its rounded
phase); a :class:`Preset` names a field architecture, the schedules of its I- and
P-frames and the quantisation step codes of every tensor it stores. :data:`PRESETS`
holds the named ones the command line offers. What was measured to choose their
numbers is in docs/notes.md; the comments here keep the reason in a line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from ..coding import step_code
from ..errors import SettingsError
from ..format import Architecture, FieldArchitecture, LatentArchitecture, StepCodes

#: The weight of bits against distortion: loss = MSE (colours in [0, 1]) + lambda x bits / pixels.
DEFAULT_RD_LAMBDA = 1e-4
#: Step codes (``nfcodec.coding``) of P-frame factors A and B.
PFRAME_STEPS = (step_code(2**-5), step_code(0.02))
#: The default of :attr:`Schedule.rounded_phase`: after its iterations a fit trains this fraction more on
#: values rounded to their grids, so the weights it ends on are the ones the stream stores.
ROUNDED_PHASE = 0.1


@dataclass(frozen=True)
class Schedule:
    """How one fit runs: Adam at ``lr`` (second-moment decay ``beta2``) with cosine decay
    to ``lr * final_lr`` over ``max_iterations``, stopped early once the mean loss of a window of
    ``patience`` iterations improves on the window before by less than ``tolerance``
    (relative), but never before ``min_iterations``. A fit under a rate term then
    trains ``rounded_phase`` times the iterations it took more, at the final rate, on
    values rounded to their grids, and on every pixel ends on the values of the
    lowest loss that phase saw (see :func:`~.optimise.optimise`). ``batch_size`` pixels are drawn
    at random per iteration; ``None`` trains on every pixel each iteration. ``large``,
    when given, replaces this schedule for frames of more pixels than its
    batch size (see :meth:`for_pixels`). A fit from fresh matrices (an I-frame) first
    trains ``candidates`` fresh draws for :func:`trial_iterations` iterations each, on values as
    they are, and goes on from the trial that ends at the lowest loss."""

    lr: float
    max_iterations: int
    min_iterations: int = 0
    patience: int = 25
    tolerance: float = 1e-3
    final_lr: float = 0.05
    beta2: float = 0.999
    batch_size: int | None = None
    large: Schedule | None = None
    rounded_phase: float = ROUNDED_PHASE
    candidates: int = 1
    trial: float = 0.0
    #: The share of the rounded phase that a fit whose grids a context model codes (a version 11
    #: I-frame's) runs under the model's rate, once the model is fitted to the values the rest ended on.
    modelled: float = 0.0
    #: Whether a fit under a rate term sees its values with noise of one step before the rounded
    #: phase (:meth:`~.rate.RatedTensors.view`), as rounding will move them.
    noise: bool = False

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.lr) and self.lr > 0):
            problems.append(f"lr must be a positive number, got {self.lr!r}")
        if not 1 <= self.max_iterations:
            problems.append(f"max_iterations must be at least 1, got {self.max_iterations!r}")
        if not 0 <= self.min_iterations <= self.max_iterations:
            problems.append(f"min_iterations must be in [0, max_iterations = {self.max_iterations}], got {self.min_iterations!r}")
        if not 1 <= self.patience:
            problems.append(f"patience must be at least 1 iteration, got {self.patience!r}")
        if not (math.isfinite(self.tolerance) and self.tolerance >= 0):
            problems.append(f"tolerance must be a number >= 0, got {self.tolerance!r}")
        if not 0 <= self.final_lr <= 1:
            problems.append(f"final_lr must be a fraction in [0, 1], got {self.final_lr!r}")
        if not 0 < self.beta2 < 1:
            problems.append(f"beta2 must be in (0, 1), got {self.beta2!r}")
        if not (math.isfinite(self.rounded_phase) and 0 <= self.rounded_phase <= 10):
            problems.append(f"rounded_phase must be a fraction of the iterations in [0, 10], got {self.rounded_phase!r}")
        if self.batch_size is not None and not 1 <= self.batch_size:
            problems.append(f"batch_size must be at least 1 pixel, got {self.batch_size!r}")
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or self.candidates < 1:
            problems.append(f"candidates must be an integer of at least 1, got {self.candidates!r}")
        if not (math.isfinite(self.trial) and 0 <= self.trial <= 1):
            problems.append(f"trial must be a fraction of max_iterations in [0, 1], got {self.trial!r}")
        if not (math.isfinite(self.modelled) and 0 <= self.modelled <= 1):
            problems.append(f"modelled must be a share of the rounded phase in [0, 1], got {self.modelled!r}")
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
    rank a P-frame is fitted at first and the largest it may climb to (the header's rank)
    unless ``--rank`` says (None: the first), and how frames are coded: the step
    codes of an I-frame's latent grids and of its layers, the fraction of lambda an
    I-frame fits under (less than 1: every frame of the group is built on it),
    the step codes of the factors A and B of a P-frame's grids and of its layers,
    the step code of its motion grid (in pixels), where its field has one, the
    scale of a P-frame's first draw of A (:func:`~nfcodec.field.init_lora`), the most
    vectors a motion grid holds (:meth:`architecture_at`; None: the architecture's block
    at every size), the step code of a P-frame's residual of its finest grid, where its field
    has motion (format 12), how many B-frames lie between two P-frames by default (format 13,
    a field with motion only), and how much more their rate weighs than a P-frame's."""

    name: str
    architecture: FieldArchitecture
    iframe: Schedule
    pframe: Schedule
    description: str
    rank: int = 16
    largest_rank: int | None = None
    grid_step: int = step_code(2**-3)
    layer_step: int = step_code(2**-8)
    iframe_rd_lambda_scale: float = 0.1
    grid_factor_steps: tuple[int, int] = PFRAME_STEPS
    layer_factor_steps: tuple[int, int] = PFRAME_STEPS
    motion_step: int = step_code(2**-3)
    factor_init: float = 1.0
    motion_vectors: int | None = None
    residual_step: int = step_code(2**-4)
    bframes: int = 0
    bframe_rd_lambda_scale: float = 3.0

    @property
    def cap(self) -> int:
        """The largest rank a P-frame may take where ``--rank`` does not say: the header's rank."""
        return self.largest_rank or self.rank

    def architecture_at(self, width: int, height: int) -> FieldArchitecture:
        """The field of a ``width`` x ``height`` stream: the architecture, its motion block
        doubled until the motion grid holds at most :attr:`motion_vectors` vectors."""
        arch = self.architecture
        if self.motion_vectors is None or not isinstance(arch, LatentArchitecture) or not arch.motion_block:
            return arch
        block = arch.motion_block
        while math.ceil(width / block) * math.ceil(height / block) > self.motion_vectors:
            block *= 2
        return replace(arch, motion_block=block)

    def step_codes(self, width: int, height: int) -> StepCodes:
        """The step codes of every tensor a ``width`` x ``height`` stream codes (the header's
        ``steps``): an I-frame's grids then layers; a P-frame's motion grid (if its field
        has one), then factors A, then B, then the residual of its finest grid (where it has motion)."""
        grids = len(self.architecture.grid_shapes(width, height))
        layers = len(self.architecture.layer_shapes())
        (grid_a, grid_b), (layer_a, layer_b) = self.grid_factor_steps, self.layer_factor_steps
        moves = self.architecture.motion_shape(width, height) is not None
        motion, residual = ((self.motion_step,), (self.residual_step,)) if moves else ((), ())
        return StepCodes((self.grid_step,) * grids + (self.layer_step,) * layers,
                         motion + (grid_a,) * grids + (layer_a,) * layers + (grid_b,) * grids + (layer_b,) * layers
                         + residual)


#: Past this many pixels the latent field's fits (and the draft preset's) train on random batches
#: of this size, so an iteration costs the same at 720p as at 256x256.
LARGE_BATCH = 1 << 16


def _with_large(schedule: Schedule, batch_size: int, rounded_phase: float | None = None,
                modelled: float | None = None, iterations: int | None = None) -> Schedule:
    """``schedule``, and the same on random batches of ``batch_size`` for frames of more pixels
    (with a rounded phase of ``rounded_phase``, its ``modelled`` share and a budget of ``iterations``,
    all of them run, when given), without noise: measured on frames under the batch size only
    (docs/notes.md#noise)."""
    large = replace(schedule, batch_size=batch_size,
                    rounded_phase=schedule.rounded_phase if rounded_phase is None else rounded_phase,
                    modelled=schedule.modelled if modelled is None else modelled, noise=False)
    if iterations is not None:
        large = replace(large, max_iterations=iterations, min_iterations=iterations)
    return replace(schedule, large=large)


#: The 0.4 default: the frequency-encoded MLP, its P-frames on random half-frame batches.
MLP_PFRAME = Schedule(lr=1.5e-2, max_iterations=140, min_iterations=100, tolerance=2e-3, batch_size=4608,
                      large=Schedule(lr=1e-2, max_iterations=280, min_iterations=25, tolerance=2e-3, batch_size=1 << 14))

PRESETS: dict[str, Preset] = {
    preset.name: preset
    for preset in (
        Preset(
            "default",
            LatentArchitecture(levels=7, hidden_width=16, hidden_layers=2, motion_block=4),
            # I-frames: latents start at zero and need a large learning rate, so all iterations run; then as
            # many on rounded values, which win back what rounding costs latents driven under half a step; first
            # two trials of 300 iterations, as one draw in four ended 2 to 4 dB low (docs/notes.md#release-0.9.4).
            # 2 000 iterations and 3 x where 1 000 and 1.5 x had run: the bikes clip's I-frame 11 952 B at 46.22 dB in place of
            # 11 080 B at 44.38 dB (docs/notes.md#longer-fits). On row batches of LARGE_BATCH past it 1 000 and
            # 0.6 x, to keep a 720p I-frame within 3 minutes.
            # The last three quarters of the rounded phase run under the grids' context model, fitted to where the
            # first quarter ended: the bikes clip's BD-rate against libx264 +198.2 % where it was +211.0 %. Not on
            # batches: there the rounded phase ends on its first values, and so did the share under the model, for
            # 4 to 8 s more at 640x360 (docs/notes.md#modelled-phase).
            # Both fits see their values with noise of one step before the rounded phase (not on batches): at
            # --lambda 1e-3 to 1e-4, 1.6 to 15.8 % fewer bytes at equal PSNR on bikes, calm and action (docs/notes.md#noise).
            # After the noise a rounded phase of 1 x in place of 3 x: calm's and bikes' I-frames within 1 % of the
            # bytes and 0.08 dB, their fits half as long (docs/notes.md#shorter-rounding).
            _with_large(Schedule(lr=3e-2, max_iterations=2000, min_iterations=2000, rounded_phase=1.0, candidates=2, trial=0.15,
                                 modelled=0.75, noise=True), LARGE_BATCH, 0.6, modelled=0.0, iterations=1000),
            # P-frames: 200 iterations at 4e-2, with Adam's second moment over about 100 iterations (beta2 0.99). On
            # the bikes clip 100 at 2e-2 had stopped its factors short: 20 frames 29 554 B at 41.49 dB after 100 at
            # 4e-2, 31 220 B at 42.59 dB after 200; on the calm sample 4e-2 was 0.1 dB better than 2e-2 and 200
            # iterations the same as 100 (docs/notes.md#longer-fits).
            _with_large(Schedule(lr=4e-2, max_iterations=200, min_iterations=200, beta2=0.99, noise=True), LARGE_BATCH),
            "latent grids (7 levels) moved by 4 x 4-pixel motion, and a 2 x 16 MLP, rank 1 to 16 updates: the codec's field",
            # Rank 1, these grid and factor steps, and motion on 4 x 4 blocks of 2^-2 pixels (coded by
            # contexts since format 9) gave the lowest BD-rate on the calm sample (docs/notes.md#release-0.9.6).
            rank=1,
            # Up to rank 16 where the rate pays for it: at --lambda 1e-7 the calm sample's frames took
            # rank 16 and reached 38.79 dB, above x264's CRF 18, where rank 1 stopped at 35.16 dB
            # (docs/notes.md#rank-ladder).
            largest_rank=16,
            grid_step=step_code(2**-5),
            layer_step=step_code(2**-7),
            iframe_rd_lambda_scale=0.3,
            grid_factor_steps=(step_code(2**-4), step_code(2**-3)),
            layer_factor_steps=(step_code(2**-4), step_code(0.04)),
            # A drawn at a quarter of LoRA's scale: fewer bytes at about equal PSNR (docs/notes.md#release-0.9).
            factor_init=0.25,
            motion_step=step_code(2**-2),
            # 4 x 4 blocks up to 1024 vectors (128x72: 576), larger blocks past that: on the bikes clip
            # at 320x136, 8 x 8 blocks took 58 % fewer P-frame bytes for 0.5 dB (docs/notes.md#release-0.9.8).
            motion_vectors=1024,
            # One B-frame between P-frames: calm −3.0 % and action −10.5 % of the frames' bytes (docs/notes.md#bframes).
            # Its rate weighs 3x (2x before format 14's two motion grids): BD-rate −1.1 % on calm, −0.5 % on action,
            # bikes the same streams (docs/notes.md#bframe-lambda).
            bframes=1,
        ),
        Preset(
            "draft",
            Architecture(frequencies=8, hidden_width=32, hidden_layers=2),
            _with_large(Schedule(lr=5e-3, max_iterations=300, min_iterations=50), LARGE_BATCH),
            _with_large(Schedule(lr=1e-2, max_iterations=40, min_iterations=10), LARGE_BATCH),
            "tiny frequency MLP, few iterations, for previews and tests",
        ),
        Preset(
            "mlp",
            Architecture(frequencies=10, hidden_width=128, hidden_layers=4),
            # I-frames run all their iterations: under the rate term the loss flattens while the fit still gains.
            # P-frames on random half-frame batches, 2^14 pixels past that: more quality per second (docs/notes.md#large-frames).
            _with_large(Schedule(lr=2e-3, max_iterations=1000, min_iterations=1000), 1 << 14),
            MLP_PFRAME,
            "nfcodec 0.4's default: frequency MLP of width 128, 4 hidden layers, L = 10",
        ),
        Preset(
            "paper",
            Architecture(frequencies=10, hidden_width=256, hidden_layers=6),
            Schedule(lr=1e-4, max_iterations=30000, min_iterations=1000, patience=250, tolerance=1e-4, final_lr=1.0,
                     batch_size=1 << 18),
            Schedule(lr=5e-3, max_iterations=30000, min_iterations=1000, patience=250, tolerance=1e-4, final_lr=1.0,
                     batch_size=1 << 18),
            "the paper's video setup: width 256, 6 hidden layers, L = 10, its learning rates",
        ),
    )
}


def trial_iterations(schedule: Schedule) -> int:
    """How many iterations each candidate's trial of a fit from fresh matrices takes under
    ``schedule`` (0: one draw, no trials)."""
    return 0 if schedule.candidates == 1 else max(1, round(schedule.max_iterations * schedule.trial))


def most_iterations(schedule: Schedule) -> int:
    """The most iterations a fit from fresh matrices runs under ``schedule``: its trials, its
    ``max_iterations`` and the rounded phase that follows them."""
    trials = schedule.candidates * trial_iterations(schedule)
    return trials + schedule.max_iterations + rounded_iterations(schedule.max_iterations, schedule)


def rounded_iterations(iterations: int, schedule: Schedule) -> int:
    """How many iterations on rounded values follow a fit of ``iterations`` under ``schedule`` (at least
    one, unless its ``rounded_phase`` is 0)."""
    return 0 if schedule.rounded_phase == 0 else max(1, round(iterations * schedule.rounded_phase))


def modelled_iterations(schedule: Schedule) -> int:
    """The last iterations of a rounded phase under ``schedule`` that run under a context model
    (:attr:`Schedule.modelled`), after a first phase of all its iterations (an I-frame's)."""
    return round(schedule.modelled * rounded_iterations(schedule.max_iterations, schedule))


def with_iterations(preset: Preset, iframe_iterations: int | None = None, pframe_iterations: int | None = None) -> Preset:
    """``preset`` with its iteration budgets replaced where given (for large frames too)."""
    for iterations in (iframe_iterations, pframe_iterations):
        if iterations is not None and iterations < 1:
            raise SettingsError(f"an iteration budget must be at least 1, got {iterations}")

    def budget(schedule: Schedule, iterations: int | None) -> Schedule:
        if iterations is None:
            return schedule
        large = None if schedule.large is None else budget(schedule.large, iterations)
        return replace(schedule, max_iterations=iterations, min_iterations=min(schedule.min_iterations, iterations),
                       large=large)

    return replace(preset, iframe=budget(preset.iframe, iframe_iterations), pframe=budget(preset.pframe, pframe_iterations))
