"""The per-frame decisions: which frames are I- or P-frames, the rate control, and how long an iteration takes.

:class:`FrameFitter` decides which a frame is (group starts, rate control,
scene cuts), runs its fit (:mod:`.fits`) and always fits against the network a
decoder rebuilds from the stored records, so encoder and decoder never drift apart.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Concatenate, ParamSpec, TypeVar, cast

import numpy as np
import torch

from ..coding.context_model import ContextModel
from ..coding.steps import quantised
from ..field import Blend, LoRA, field_of, frame_extent, frame_pixels, rebuild, reproducible_threads, truncate, useful_threads
from ..format import BFrame, Header, IFrame, PFrame, as_stored, residual_shape, stored_with_size
from .context_fit import DRAWS, FEWEST_LATENTS, ITERATIONS, REFIT_ITERATIONS, fit_context_model, grid_bits
from .fits import RateSwitch, fit_base, fit_lora
from .motion import estimate_motion
from .optimise import IterationCallback
from .plan import FitPlan
from .presets import Schedule, modelled_iterations, most_iterations
from .rate import Rate
from .settings import EncodeSettings

FrameRecord = IFrame | PFrame
Arguments = ParamSpec("Arguments")
Result = TypeVar("Result")


@dataclass(frozen=True)
class FrameReport:
    """What encoding one frame gave: its kind, quality, size and cost."""

    frame: int
    kind: str
    psnr: float
    bytes: int
    iterations: int
    seconds: float
    rank: int | None = None  #: a P-frame's rank (0: a repeat of its reference)


@dataclass(frozen=True)
class FitProgress:
    """Where a frame's fit stands, after each of its iterations: iteration ``iteration`` of the ``iterations``
    it plans (fewer when it stops early), and ``mse``, the distortion of that iteration on the
    pixels it trained on (a random batch past the batch size)."""

    frame: int
    kind: str
    iteration: int
    iterations: int
    mse: torch.Tensor  #: a 0-d tensor: reading it costs a device sync, so read it only to show it

    @property
    def psnr(self) -> float:
        """``mse`` as PSNR in dB (colours in [0, 1])."""
        mse = float(self.mse)
        return math.inf if mse <= 0 else -10.0 * math.log10(mse)


#: Rate control trains P-frames to this much above the target: headroom that lets the
#: SVD truncation to a smaller rank, and quantisation, still meet it (1 dB gave the
#: fewest bytes on the calm sample of 0.3, 1 and 2 dB).
TARGET_MARGIN_DB = 1.0
#: Rate control makes a frame an I-frame when its best P-frame misses the target by more than this.
SCENE_CUT_DB = 3.0
#: Every this many frames of a group, from its first P-frame on, a P-frame climbs the ladder of
#: ranks; the others try its first rank and the one the frame before kept (:meth:`FrameFitter._ladder`).
#: 4 where it was 8, with the time the I-frames' shorter rounded phase saves: the calm sample's BD-rate
#: against libx264 +28.1 % where the shorter phase alone gave +30.8 % (docs/notes.md#shorter-rounding).
CLIMB_EVERY = 4


def psnr(decoded: np.ndarray, source: np.ndarray) -> float:
    """PSNR in dB between two uint8 images (infinite when they are equal)."""
    mse = float(np.mean((decoded.astype(np.float64) - source.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def frame_generator(seed: int, frame: int) -> torch.Generator:
    """The random source of one frame's fit: depends on the seed and the frame only,
    so any frame can be re-encoded alone and give the same bytes."""
    return torch.Generator().manual_seed(seed * 1_000_003 + frame)


def _on_fit_threads(method: Callable[Concatenate[FrameFitter, Arguments], Result]
                    ) -> Callable[Concatenate[FrameFitter, Arguments], Result]:
    """``method`` of a :class:`FrameFitter` run under ``reproducible_threads(fitter.threads)``."""

    @functools.wraps(method)
    def run(fitter: FrameFitter, *args: Arguments.args, **kwargs: Arguments.kwargs) -> Result:
        with reproducible_threads(fitter.threads):
            return method(fitter, *args, **kwargs)

    return run


class FrameFitter:
    """Fits the frames of a stream with ``header`` under ``settings``, one after another.

    Every knob it reads is in :attr:`plan` (:class:`~.plan.FitPlan`), made once from
    ``header`` and ``settings``; the header itself serves only to store and rebuild records.
    A frame starts a group (an I-frame) when :meth:`~.plan.FitPlan.starts_group` says so,
    or when rate control finds that no update of the last network comes
    within :data:`SCENE_CUT_DB` of the target PSNR; otherwise it is a P-frame
    on its reference: the previous frame (sequential; with B-frames the P-frame
    :attr:`~.plan.FitPlan.bframes` + 1 frames before) or the group's I-frame
    (independent), and a B-frame (:meth:`fit_bframe`) is fitted on the blend of
    the P- or I-frames either side of it. It keeps the decoded networks of the
    group's I-frame and of the last two I- or P-frames, so it must be shown each
    frame's record as stored (:meth:`take`), in the order they were fitted. Its tensor maths run on :attr:`threads` threads at
    most (fewer where the caller allows fewer), rounding the same on any number
    (:func:`~nfcodec.field.reproducible_threads`), so its records do not depend on
    the thread count.
    """

    def __init__(self, header: Header, settings: EncodeSettings, device: torch.device) -> None:
        self.header = header
        self.plan = FitPlan.of(header, settings)
        self.device = device
        self._extent = frame_extent(header.width, header.height)
        self._pixels = frame_pixels(self.plan.architecture, self.plan.width, self.plan.height, self._extent, device)
        self._key: tuple[int, list[torch.Tensor]] | None = None
        self._previous: list[torch.Tensor] | None = None
        #: The last two I- or P-frames taken, by frame: a B-frame's references.
        self._anchors: dict[int, list[torch.Tensor]] = {}
        #: The rank of the last P-frame taken (the ladder's first after an I-frame): :meth:`_ladder`.
        self._kept = self.plan.ranks[0]
        #: Whether the last P-frame taken kept a residual (not after an I-frame): :meth:`_residual_options`.
        self._dense = False
        batch = self.plan.iframe.for_pixels(self.plan.pixels).batch_size or self.plan.pixels
        #: The most threads its fits run on: what the pixels of one iteration are worth.
        self.threads = useful_threads(min(batch, self.plan.pixels))
        #: Hears of every iteration of every fit, to show progress inside a frame.
        self.on_iteration: Callable[[FitProgress], None] | None = None

    @property
    def key(self) -> tuple[int, list[torch.Tensor]] | None:
        """The current group's I-frame: its number and decoded network (None before frame 0)."""
        return self._key

    @property
    def previous(self) -> list[torch.Tensor] | None:
        """The decoded network of the last frame taken (None before frame 0)."""
        return self._previous

    @_on_fit_threads
    def fit(self, frame: int, image: np.ndarray, distance: int = 1) -> tuple[FrameRecord, int]:
        """The record of ``frame`` (before storage) and the iterations its fit took; a sequential
        P-frame refers to the frame ``distance`` before it (the last I- or P-frame taken)."""
        target = _target(image, self.device)
        if self._key is None or self.plan.starts_group(frame):
            return self._fit_iframe(frame, target)
        record: FrameRecord
        record, iterations, score = self._fit_pframe(frame, target, image, distance)
        target_psnr = self.plan.target_psnr
        if target_psnr is not None and score < target_psnr - SCENE_CUT_DB:
            candidate, more = self._fit_iframe(frame, target)  # a scene cut: no update of the last network fits
            iterations += more
            if self._score(self._weights_of(as_stored(candidate, self.header)), image) > score:
                record = candidate
        return record, iterations

    @_on_fit_threads
    def fit_bframe(self, frame: int, image: np.ndarray, ref: int, forward: int) -> tuple[BFrame, int]:
        """The B-frame of ``frame`` on the blend of I- or P-frames ``ref`` and ``forward``, both taken,
        and the iterations its fit took: the ladder's first rank under the B-frames' rate
        (:attr:`~.plan.FitPlan.bframe_rate`), with a residual where the last P-frame kept one, or a
        repeat of the blend (rank 0), whichever costs less."""
        reference = Blend(self._anchors[ref], self._anchors[forward], frame - ref, forward - frame)
        record, iterations = self._cheapest_pframe(frame, ref, _target(image, self.device), image, reference,
                                                   self._reporter(frame, BFrame.type), forward)
        return cast(BFrame, record), iterations

    @_on_fit_threads
    def take(self, stored: FrameRecord) -> list[torch.Tensor]:
        """Move on past ``stored`` (a record as a reader decodes it); return its network.
        A B-frame changes nothing the frames after it are fitted on."""
        weights = self._weights_of(stored)
        if isinstance(stored, BFrame):
            return weights
        last = max(self._anchors, default=None)
        if isinstance(stored, IFrame) or last is None:  # no frame refers across an I-frame
            self._anchors = {stored.frame: weights}
        else:
            self._anchors = {last: self._anchors[last], stored.frame: weights}
        if isinstance(stored, IFrame):
            self._key = (stored.frame, weights)
        self._kept = stored.rank if isinstance(stored, PFrame) and stored.rank else self.plan.ranks[0]
        self._dense = isinstance(stored, PFrame) and stored.residual is not None and bool(np.any(stored.residual))
        self._previous = weights
        return weights

    def checkpoint(self) -> tuple:
        """What the frames taken so far have left in this fitter, for :meth:`restore`."""
        return self._key, self._previous, dict(self._anchors), self._kept, self._dense

    def restore(self, checkpoint: tuple) -> None:
        """Go back to where :meth:`checkpoint` was taken: the frames taken since are forgotten."""
        self._key, self._previous, anchors, self._kept, self._dense = checkpoint
        self._anchors = dict(anchors)

    @_on_fit_threads
    def score(self, weights: list[torch.Tensor], image: np.ndarray) -> float:
        """PSNR of the network ``weights`` rendered at the stream size, against ``image``."""
        return self._score(weights, image)

    def _score(self, weights: list[torch.Tensor], image: np.ndarray) -> float:
        return psnr(self._render(weights), image)

    def _render(self, weights: list[torch.Tensor]) -> np.ndarray:
        """The field of ``weights`` at the stream size, as decoded frames show it."""
        return field_of(self.plan.architecture, weights, self._extent).render(self.plan.width, self.plan.height)

    def _motion_start(self, reference: list[torch.Tensor] | Blend, image: np.ndarray,
                      shown: np.ndarray | None = None) -> torch.Tensor | None:
        """Where a P-frame's motion grid starts: the flow from the frame of the network
        ``reference`` (``shown``, when already rendered) to ``image``; None for a field without motion.
        A B-frame's two grids start from the flows from each of its references."""
        shape = self.plan.architecture.motion_shape(self.plan.width, self.plan.height)
        if shape is None:
            return None
        if isinstance(reference, Blend):
            flows = [estimate_motion(self._render(weights), image, shape) for weights in (reference.before, reference.after)]
            return torch.from_numpy(np.concatenate(flows)).to(self.device)
        shown = self._render(reference) if shown is None else shown
        return torch.from_numpy(estimate_motion(shown, image, shape)).to(self.device)

    def _fit_iframe(self, frame: int, target: torch.Tensor) -> tuple[IFrame, int]:
        """The I-frame of ``frame`` and the iterations its fit took. Where its grids have a context
        model (:meth:`_models_grids`), the model is fitted to where the fit's rounded phase stands
        before its last share (:attr:`~.presets.Schedule.modelled`), which then runs under the
        model's rate, and the model is fitted on from where the grids moved to
        (docs/notes.md#modelled-phase); without that share, to where the fit ended. The model's
        fit reports as iterations of the frame's, after those before it."""
        reporter = self._reporter(frame, IFrame.type)
        models = self._models_grids()
        progress = _IFrameProgress(reporter, DRAWS * self._model_iterations() if models else 0)
        fitted: list[ContextModel] = []

        def rate_of(weights: list[torch.Tensor]) -> Rate | None:
            model = self._context_model(frame, [t.cpu().numpy() for t in weights], progress.model())
            fitted[:] = [] if model is None else [model]
            return None if model is None else replace(self.plan.iframe_rate, model=model)

        modelled = modelled_iterations(self.plan.iframe.for_pixels(self.plan.pixels)) if models else 0
        weights, iterations = fit_base(self._pixels, target, self.plan.iframe, frame_generator(self.plan.seed, frame),
                                       rate=self.plan.iframe_rate, on_iteration=progress.fit,
                                       switch=RateSwitch(modelled, rate_of) if modelled else None)
        matrices = [t.cpu().numpy() for t in weights]
        if fitted:
            model = self._context_model(frame, matrices, start=fitted[0])
        else:
            model = self._context_model(frame, matrices, progress.model())
        return IFrame(frame, matrices, list(self.plan.iframe_codes), model), iterations

    def _models_grids(self) -> bool:
        """Whether this stream's I-frames fit a context model of their grids: its version has them,
        and the grids have :data:`~.context_fit.FEWEST_LATENTS` or more latents."""
        grids = self.plan.architecture.grid_shapes(self.plan.width, self.plan.height)[:self.plan.modelled_grids]
        return sum(h * w for h, w in grids) >= FEWEST_LATENTS

    def _context_model(self, frame: int, matrices: list[np.ndarray],
                       on_iteration: Callable[[int, int], None] | None = None,
                       start: ContextModel | None = None) -> ContextModel | None:
        """The context model fitted to the latent grids of ``frame``'s I-frame ``matrices``, as
        stored (None where :meth:`_models_grids` says none is); from ``start``, when given, a fit of
        :data:`~.context_fit.REFIT_ITERATIONS` on from it. The record keeps it only where it codes the
        grids in fewer bytes. Its iterations report to ``on_iteration`` as the frame's, after its fit's."""
        if not self._models_grids():
            return None
        grids = self.plan.modelled_grids
        latents = quantised(matrices[:grids], list(self.plan.iframe_codes[:grids]))
        seed = self.plan.seed * 1_000_003 + frame
        if start is not None:
            return fit_context_model(latents, seed, on_iteration, iterations=REFIT_ITERATIONS, draws=1, start=start)
        return fit_context_model(latents, seed, on_iteration, iterations=self._model_iterations())

    def _model_iterations(self) -> int:
        """The iterations of each draw of an I-frame's context model fit: :data:`~.context_fit.ITERATIONS`,
        or as many as the I-frame's own fit plans where that is fewer (a preview's budget of a few
        iterations, as the tests run, would otherwise spend seconds on a model of grids still near zero)."""
        return min(ITERATIONS, most_iterations(self.plan.iframe.for_pixels(self.plan.pixels)))

    def _fit_factors(self, target: torch.Tensor, reference: list[torch.Tensor] | Blend, schedule: Schedule,
                     generator: torch.Generator, motion: torch.Tensor | None, *, goal: float | None = None,
                     on_iteration: IterationCallback | None = None, rank: int | None = None,
                     residual: bool | None = None, rate: Rate | None = None) -> tuple[LoRA, torch.Tensor | None, int]:
        """:func:`~.fits.fit_lora` of a P-frame of this stream on the network ``reference`` at
        ``rank`` (default: the header's), its motion grid (if any) from ``motion``, with a residual
        of its finest grid where ``residual`` says (default: where the stream's P-frames have one),
        under ``rate`` (default: the P-frames'), stopping at the MSE ``goal`` when given."""
        rank = self.plan.rank if rank is None else rank
        return fit_lora(self._pixels, target, reference, rank, schedule, generator, target_loss=goal,
                        rate=rate or self.plan.pframe_rate, ranks=self._ranks(rank), on_iteration=on_iteration, motion=motion,
                        init_scale=self.plan.factor_init, residual=self.plan.residual if residual is None else residual)

    def _cheapest_pframe(self, frame: int, ref: int, target: torch.Tensor, image: np.ndarray,
                         reference: list[torch.Tensor] | Blend, on_iteration: IterationCallback | None,
                         forward: int | None = None, distance: int = 1) -> tuple[PFrame, int]:
        """The P-frame of ``frame`` on ``reference`` fitted at the ranks of its :meth:`_ladder` in
        turn, each with and without a residual where :meth:`_residual_options` says, the one of the
        lowest cost kept: the MSE of its stored record's frame plus lambda x its bits per pixel.
        Every ladder starts at the preset's rank, so a larger ``--rank`` never gives a frame a
        higher cost than the preset's rank does; the climb stops at the first rank whose best
        record costs more than the one below. Each fit starts from the frame's own draw; returns
        the record and all fits' iterations. ``distance`` is the P-frames' spacing, whose ladder
        climbs as :meth:`_climbs` says. With ``forward``, the B-frame on ``ref`` and ``forward``
        (``reference`` their blend): the ladder's first rank and the last P-frame's residual choice,
        under the B-frames' rate, or the blend repeated, whichever costs less."""
        start = self._motion_start(reference, image)
        best: tuple[float, PFrame] | None = None
        iterations = 0
        if forward is None:
            ladder, options = self._ladder(frame, distance), self._residual_options(frame, distance)
            rate = self.plan.pframe_rate
        else:
            assert self.plan.bframe_rate is not None
            ladder, options, rate = self.plan.ranks[:1], (self._dense,), self.plan.bframe_rate
            repeat = self._pframe(frame, ref, LoRA([], [], 0), forward=forward)
            best = (self._cost(repeat, image, rate), repeat)
        for rank in ladder:
            at_rank: tuple[float, PFrame] | None = None
            for residual in options:
                lora, motion, taken = self._fit_factors(target, reference, self.plan.pframe,
                                                        frame_generator(self.plan.seed, frame), start,
                                                        on_iteration=on_iteration, rank=rank, residual=residual,
                                                        rate=rate)
                iterations += taken
                record = self._pframe(frame, ref, lora, motion, forward)
                if best is None and len(ladder) == 1 and len(options) == 1:
                    return record, iterations
                cost = self._cost(record, image, rate)
                if at_rank is None or cost < at_rank[0]:
                    at_rank = (cost, record)
            assert at_rank is not None
            if best is not None and at_rank[0] >= best[0]:
                break
            best = at_rank
        assert best is not None
        return best[1], iterations

    def _cost(self, record: PFrame, image: np.ndarray, rate: Rate) -> float:
        """The cost a P-frame's choices minimise: the MSE of its stored record's frame against
        ``image`` (colours in [0, 1]) plus lambda x its bits per pixel, under ``rate``."""
        stored, size = stored_with_size(record, self.header)
        shown = self._render(self._weights_of(stored)).astype(np.float64)
        return float(np.mean((shown - image) ** 2)) / 255.0**2 + rate.per_pixel * 8 * size

    def _climbs(self, frame: int, distance: int) -> bool:
        """Whether the P-frame of ``frame``, ``distance`` frames after the P-frame before it, climbs the
        rank ladder and tries both residual choices: its group's first P-frame and every
        :data:`CLIMB_EVERY` frames after it."""
        assert self._key is not None
        return (frame - distance - self._key[0]) % CLIMB_EVERY == 0

    def _residual_options(self, frame: int, distance: int) -> tuple[bool, ...]:
        """Whether the P-frame of ``frame`` is fitted without a residual of its finest grid, with
        one, or both (the cheaper kept): both where the ladder climbs (:meth:`_ladder`), else what
        the frame before kept; without one where the stream's P-frames have none. On the calm
        sample a residual took 39 816 B at 38.81 dB where the curve without gives about 111 000 B,
        but on the bikes clip at ``--lambda 1e-4`` it cost 0.95 dB at equal bytes when every frame
        had one (docs/notes.md#residual)."""
        if not self.plan.residual:
            return (False,)
        return (False, True) if self._climbs(frame, distance) else (self._dense,)

    def _ladder(self, frame: int, distance: int) -> tuple[int, ...]:
        """The ranks the P-frame of ``frame`` climbs: the plan's whole ladder on its group's first
        P-frame and every :data:`CLIMB_EVERY` frames after it; else the ladder's first rank and
        the rank the frame before it kept, when that is larger. The rank that pays moves slowly
        along a clip (on the calm sample no P-frame climbed at ``--lambda 1e-4``, every one at
        1e-7), and climbing wherever the frame before had climbed made the bikes clip's default
        encode 1.7x as long (docs/notes.md#rank-ladder). A resumed encode has taken the same records, so it climbs
        where the first run did."""
        if self._climbs(frame, distance):
            return self.plan.ranks
        return tuple(sorted({self.plan.ranks[0], self._kept}))

    def _fit_pframe(self, frame: int, target: torch.Tensor, image: np.ndarray,
                    distance: int = 1) -> tuple[PFrame, int, float]:
        """The P-frame of ``frame`` (in sequential mode on the frame ``distance`` before it), its
        iterations and (under rate control) its PSNR.

        With a target PSNR: a frame the reference already explains costs a
        rank-0 record; otherwise training stops once the target is reached,
        and the record keeps the smallest rank (truncating the update by SVD)
        whose stored form still reaches it. Its fit has no residual: one stopped at
        the target before the rate term had pruned it took the action sample's
        ``--target-psnr 27`` from 408 B a frame to 1 670 (docs/notes.md#residual).
        """
        assert self._key is not None
        ref = frame - distance if self.plan.mode == "sequential" else self._key[0]
        reference = self._reference_weights(ref)
        generator = frame_generator(self.plan.seed, frame)
        target_psnr = self.plan.target_psnr
        on_iteration = self._reporter(frame, PFrame.type)
        if target_psnr is None:
            record, iterations = self._cheapest_pframe(frame, ref, target, image, reference, on_iteration,
                                                       distance=distance)
            return record, iterations, math.nan
        shown = self._render(reference)
        score = psnr(shown, image)
        if score >= target_psnr:
            return self._pframe(frame, ref, LoRA([], [], 0)), 0, score
        start = self._motion_start(reference, image, shown)
        goal = 10 ** (-(target_psnr + TARGET_MARGIN_DB) / 10)
        lora, motion, iterations = self._fit_factors(target, reference, self.plan.pframe, generator, start, goal=goal,
                                                     on_iteration=on_iteration, residual=False)
        for rank in [r for r in (1, 2, 4, 8, 16, 32, 64, 128) if r < lora.rank] + [lora.rank]:
            cut = truncate(lora, rank, self._ranks(rank)) if rank < lora.rank else lora
            record = self._pframe(frame, ref, cut, motion)
            score = self._score(self._weights_of(as_stored(record, self.header)), image)
            if score >= target_psnr:
                break
        return record, iterations, score

    def planned_iterations(self) -> tuple[int, int]:
        """The most iterations an I-frame's and a P-frame's fit run at this stream's size,
        their rounded phase included (the default presets run them all, but for the rounded
        phase on random batches, which stops once it stops gaining)."""
        schedules = [schedule.for_pixels(self.plan.pixels) for schedule in (self.plan.iframe, self.plan.pframe)]
        iframe, pframe = (most_iterations(s) for s in schedules)
        return iframe, pframe

    @_on_fit_threads
    def time_iterations(self, iterations: int = 3) -> tuple[float, float, float]:
        """Seconds an iteration of this stream's I-frame fit and of its P-frame fit take here,
        and the render that scores a frame, for estimating an encode's duration.

        Timed on throwaway fits of a grey frame under the stream's own rate terms, each
        after an untimed one, without their rounded phase (its iterations cost as much, and
        on random batches its scores on every pixel, a tenth of its iterations, would weigh
        on three); nothing here touches the stream or the random state of its fits.
        """
        pixels = self.plan.pixels
        target = torch.full((pixels, 3), 0.5, device=self.device)
        generator = torch.Generator().manual_seed(0)

        def only(schedule: Schedule, count: int) -> Schedule:
            return replace(schedule.for_pixels(pixels), max_iterations=count, min_iterations=count, large=None, candidates=1,
                           rounded_phase=0.0)

        def iframe(count: int) -> list[torch.Tensor]:
            return fit_base(self._pixels, target, only(self.plan.iframe, count), generator, rate=self.plan.iframe_rate)[0]

        weights = iframe(1)

        grey = np.full((self.plan.height, self.plan.width, 3), 128, np.uint8)
        start = self._motion_start(weights, grey)

        def pframe(count: int) -> None:
            self._fit_factors(target, weights, only(self.plan.pframe, count), generator, start)

        return (_seconds(lambda: iframe(iterations), self.device) / iterations,
                _seconds(lambda: pframe(iterations), self.device, warm=lambda: pframe(1)) / iterations,
                _seconds(lambda: self._score(weights, grey), self.device))

    @_on_fit_threads
    def time_context_model(self, iterations: int = 6) -> float:
        """Seconds an I-frame's context model adds here (0 where none is fitted): its two fits, from
        throwaway fits on random grids of this stream's shapes (one of 1 iteration after an untimed
        one, then one of ``iterations`` more: their difference an iteration's cost, the first the
        fit's set-up), and what its rate adds to each iteration of the phase under it (timed on
        those grids, after an untimed one)."""
        if not self._models_grids():
            return 0.0
        grids = self.plan.architecture.grid_shapes(self.plan.width, self.plan.height)[:self.plan.modelled_grids]
        latents = [np.random.default_rng(0).integers(-8, 9, shape) for shape in grids]
        model = fit_context_model(latents, 0, iterations=1, draws=1)
        one = _seconds(lambda: fit_context_model(latents, 0, iterations=1, draws=1), self.device)
        more = _seconds(lambda: fit_context_model(latents, 0, iterations=1 + iterations, draws=1), self.device)
        each = max(more - one, 0.0) / iterations
        values = [torch.from_numpy(g.astype(np.float32)).to(self.device).requires_grad_() for g in latents]
        rate = _seconds(lambda: grid_bits(model, values).backward(), self.device,
                        warm=lambda: grid_bits(model, values).backward())
        modelled = modelled_iterations(self.plan.iframe.for_pixels(self.plan.pixels))
        fits = 2 * max(one - each, 0.0) + each * (self._model_iterations() * DRAWS + (REFIT_ITERATIONS if modelled else 0))
        return fits + rate * modelled

    def _reporter(self, frame: int, kind: str) -> IterationCallback | None:
        """The iteration callback of a fit of ``frame`` as a ``kind`` record, feeding :attr:`on_iteration`."""
        on_iteration = self.on_iteration
        if on_iteration is None:
            return None
        return lambda iteration, iterations, mse: on_iteration(
            FitProgress(frame=frame, kind=kind, iteration=iteration, iterations=iterations, mse=mse))

    def _ranks(self, rank: int) -> list[int]:
        """The factor rank of every matrix in a P-frame of ``rank`` (``factor_shapes``: A's rows)."""
        shapes = self.plan.architecture.factor_shapes(rank, self.plan.width, self.plan.height)
        return [rows for rows, _ in shapes[:len(shapes) // 2]]

    def _pframe(self, frame: int, ref: int, lora: LoRA, motion: torch.Tensor | None = None,
                forward: int | None = None) -> PFrame:
        """The record of ``lora`` (and ``motion``) on ``ref``: a P-frame, or with ``forward`` a B-frame."""
        made = PFrame if forward is None else functools.partial(BFrame, forward=forward)
        if lora.rank == 0:
            return cast(PFrame, as_stored(made(frame, ref, 0, [], []), self.header))
        finest, residual = residual_shape(self.header), None
        if finest is not None:
            residual = np.zeros(finest, np.float32) if lora.residual is None else lora.residual.cpu().numpy()
        return made(frame, ref, lora.rank, [a.cpu().numpy() for a in lora.lora_A], [b.cpu().numpy() for b in lora.lora_B],
                    list(self.plan.pframe_codes), None if motion is None else motion.cpu().numpy(), residual)

    def _reference_weights(self, ref: int) -> list[torch.Tensor]:
        """The decoded network of frame ``ref``: the group's I-frame, or one of the last two I- or P-frames."""
        assert self._key is not None
        return self._key[1] if ref == self._key[0] else self._anchors[ref]

    def _weights_of(self, record: FrameRecord) -> list[torch.Tensor]:
        """The network a decoder builds from the stored ``record``."""
        reference = None if isinstance(record, IFrame) else self._reference_weights(record.ref)
        forward = self._anchors[record.forward] if isinstance(record, BFrame) else None
        return rebuild(record, reference, self.device, f"frame {record.frame}", self.header, forward)


class _IFrameProgress:
    """An I-frame's reports to ``reporter`` (None: none): its fit's iterations, and ``model_iterations`` of
    its context model's fit among them, wherever that runs (:meth:`FrameFitter._fit_iframe`)."""

    def __init__(self, reporter: IterationCallback | None, model_iterations: int) -> None:
        self.reporter = reporter
        self.model_iterations = model_iterations
        self.shift = 0  #: the model's iterations, once it has been fitted
        self.at, self.planned = 0, model_iterations
        self.mse: torch.Tensor | None = None

    def fit(self, iteration: int, iterations: int, mse: torch.Tensor) -> None:
        """After an iteration of the field's fit (``iteration`` of ``iterations``)."""
        self.at, self.planned, self.mse = iteration + self.shift, iterations + self.model_iterations, mse
        if self.reporter is not None:
            self.reporter(self.at, self.planned, mse)

    def model(self) -> Callable[[int, int], None] | None:
        """The callback of the model's fit, which runs now: its iterations follow the last reported."""
        self.shift = self.model_iterations
        reporter, mse, at, planned = self.reporter, self.mse, self.at, self.planned
        if reporter is None or mse is None:
            return None
        return lambda k, _: reporter(at + k, planned, mse)


def _target(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """The (pixels, 3) colours in [0, 1] a fit of ``image`` (uint8 RGB) trains on."""
    return torch.from_numpy(image).to(device).reshape(-1, 3).to(torch.float32) / 255.0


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
