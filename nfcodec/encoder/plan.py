"""Everything a :class:`~.frames.FrameFitter` reads to fit a stream's frames, as one value.

The stream header says what a decoder must know (the frame size, the field, the
mode, the largest rank, the step codes and how each record is coded); the
settings say how the fits run (seed, groups of pictures, rate control, the
weight of bits and the preset's schedules). :meth:`FitPlan.of` reads each knob
from the one of the two that decides it, once, so the fitter has one place to
look for every knob.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..coding import step_size
from ..errors import SettingsError
from ..format import FieldArchitecture, Header, features, modelled_grids, pframe_contexts, predicted_grids, residual_shape
from .presets import Schedule
from .rate import Rate
from .settings import EncodeSettings, starts_group

#: Each rung of a P-frame's ladder of ranks is this many times the one below (:func:`rank_ladder`).
RANK_RUNG = 4


def rank_ladder(first: int, cap: int) -> tuple[int, ...]:
    """The ranks a P-frame climbs from ``first`` (the preset's) to ``cap`` (the header's): each
    :data:`RANK_RUNG` times the one before while under the cap, then the cap, so rank 1 under a
    cap of 16 tries 1, 4 and 16."""
    ladder = [first]
    while ladder[-1] * RANK_RUNG < cap:
        ladder.append(ladder[-1] * RANK_RUNG)
    return tuple(ladder + [cap] if cap > first else ladder)


@dataclass(frozen=True)
class FitPlan:
    """The knobs of a stream's fits: its frame size, field, mode and largest rank; the
    step codes of its I- and P-frames' tensors and the rate terms they fit under; the
    schedules of the two fits and the scale of a P-frame's first draw of A; the ranks a
    P-frame tries; the seed,
    the keyframe interval (None: only frame 0) and the target PSNR of rate control; how many
    latent grids an I-frame's context model may code (0: the stream's version has none);
    whether a P-frame fits a residual of its finest grid (the stream's version has them); and how
    many B-frames lie between two P-frames, and the rate term they fit under."""

    width: int
    height: int
    architecture: FieldArchitecture
    mode: str
    rank: int
    iframe_codes: tuple[int, ...]
    pframe_codes: tuple[int, ...]
    iframe_rate: Rate
    pframe_rate: Rate
    iframe: Schedule
    pframe: Schedule
    factor_init: float
    #: The ladder of ranks a P-frame's update climbs, the one of the lowest cost kept (the header's rank
    #: is a cap, not a demand): :func:`rank_ladder` of the preset's rank and the header's.
    ranks: tuple[int, ...]
    seed: int
    keyint: int | None
    target_psnr: float | None
    modelled_grids: int = 0
    residual: bool = False
    bframes: int = 0
    bframe_rate: Rate | None = None
    #: Whether each group tries its first frames with B-frames and without (else it has them).
    adapt_bframes: bool = True

    @classmethod
    def of(cls, header: Header, settings: EncodeSettings) -> FitPlan:
        """The plan of a stream with ``header``, encoded under ``settings``."""
        if header.steps is None:
            raise SettingsError(f"a header of format {header.version} has no step codes; this encoder writes "
                                "only streams that have them")
        fits = settings.fits
        pixels = header.width * header.height

        def rate(codes: tuple[int, ...], scale: float, predicted: int = 0, contexts: bool = False) -> Rate:
            """The rate term of tensors stored on the grids of step ``codes``, at ``scale`` x rd_lambda."""
            return Rate(tuple(float(step_size(c)) for c in codes), settings.rd_lambda * scale / pixels, predicted,
                        contexts)

        return cls(
            width=header.width,
            height=header.height,
            architecture=header.architecture,
            mode=header.mode,
            rank=header.rank,
            iframe_codes=header.steps.iframe,
            pframe_codes=header.steps.pframe,
            iframe_rate=rate(header.steps.iframe, fits.iframe_rd_lambda_scale, predicted_grids(header)),
            pframe_rate=rate(header.steps.pframe, 1.0, contexts=pframe_contexts(header)),
            iframe=fits.iframe,
            pframe=fits.pframe,
            factor_init=fits.factor_init,
            ranks=rank_ladder(min(fits.rank, header.rank), header.rank),
            seed=settings.seed,
            keyint=settings.keyint,
            target_psnr=settings.target_psnr,
            modelled_grids=predicted_grids(header) if modelled_grids(header) else 0,
            residual=residual_shape(header) is not None,
            bframes=settings.bframe_count if features(header.version).bframes else 0,
            bframe_rate=rate(header.steps.pframe, fits.bframe_rd_lambda_scale, contexts=pframe_contexts(header)),
            adapt_bframes=settings.adapt_bframes,
        )

    @property
    def pixels(self) -> int:
        """The pixels of a frame."""
        return self.width * self.height

    def starts_group(self, frame: int) -> bool:
        """Whether ``frame`` is an I-frame by the group rule (rate control may add more)."""
        return starts_group(frame, self.keyint)
