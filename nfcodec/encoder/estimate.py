"""How long an encode will take on this machine, told before it starts.

A few iterations of the stream's own fits are timed at its size on its device
(:meth:`~.frames.FrameFitter.time_iterations`) and multiplied out by the iterations each
frame plans: the presets' budgets are fixed iteration counts, so what varies
between machines and sizes is the cost of an iteration, and that is what is measured.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..format import IFrame, PFrame
from .frames import FrameFitter


@dataclass(frozen=True)
class EncodeEstimate:
    """An encode's expected duration: ``frames`` to encode from frame number ``first``
    (None when the clip's length is unknown), ``iframes`` of them I-frames by the group rule, the iterations
    each kind of frame plans and the seconds an iteration of each takes here, the
    seconds of the render that scores every frame, and those of an I-frame's context model fit."""

    first: int
    frames: int | None
    iframes: int
    iframe_iterations: int
    pframe_iterations: int
    iframe_iteration_s: float
    pframe_iteration_s: float
    render_s: float
    model_s: float = 0.0

    def iterations(self, kind: str) -> int:
        """The iterations a frame of ``kind`` (``"iframe"`` or ``"pframe"``) plans."""
        return self.iframe_iterations if kind == IFrame.type else self.pframe_iterations

    def iteration_seconds(self, kind: str) -> float:
        """The seconds an iteration of a ``kind`` frame's fit took when timed."""
        return self.iframe_iteration_s if kind == IFrame.type else self.pframe_iteration_s

    def frame_seconds(self, kind: str, iteration_s: float | None = None) -> float:
        """Seconds a frame of ``kind`` should take, at ``iteration_s`` an iteration when given
        (a pace measured since), else at the timed one."""
        fit = self.iterations(kind) * (self.iteration_seconds(kind) if iteration_s is None else iteration_s)
        return fit + self.render_s + (self.model_s if kind == IFrame.type else 0.0)

    @property
    def seconds(self) -> float | None:
        """Seconds the whole encode should take (None when the frame count is unknown)."""
        if self.frames is None:
            return None
        return self.iframes * self.frame_seconds(IFrame.type) + (self.frames - self.iframes) * self.frame_seconds(PFrame.type)


def estimate_encode(fitter: FrameFitter, first: int, frames: int | None) -> EncodeEstimate:
    """The estimate for encoding ``frames`` frames (None: unknown) from frame number ``first``."""
    iframe_iteration_s, pframe_iteration_s, render_s = fitter.time_iterations()
    iframe_iterations, pframe_iterations = fitter.planned_iterations()
    count = frames if frames is not None else 1
    iframes = sum(fitter.plan.starts_group(k) for k in range(first, first + count))
    return EncodeEstimate(first=first, frames=frames, iframes=iframes, iframe_iterations=iframe_iterations,
                          pframe_iterations=pframe_iterations, iframe_iteration_s=iframe_iteration_s,
                          pframe_iteration_s=pframe_iteration_s, render_s=render_s,
                          model_s=fitter.time_context_model())
