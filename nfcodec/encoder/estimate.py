"""How long an encode will take on this machine, told before it starts.

A few steps of the stream's own fits are timed at its size on its device
(:meth:`~.fit.FrameFitter.time_steps`) and multiplied out by the steps each
frame plans: the presets' budgets are fixed step counts, so what varies
between machines and sizes is the cost of a step, and that is what is measured.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..format import IFrame, PFrame
from .fit import FrameFitter


@dataclass(frozen=True)
class EncodeEstimate:
    """An encode's expected duration: ``frames`` to encode from frame number ``first``
    (None when the clip's length is unknown), ``iframes`` of them I-frames by the group rule, the steps
    each kind of frame plans and the seconds a step of each takes here, and the
    seconds of the render that scores every frame."""

    first: int
    frames: int | None
    iframes: int
    iframe_steps: int
    pframe_steps: int
    iframe_step_s: float
    pframe_step_s: float
    render_s: float

    def frame_seconds(self, kind: str) -> float:
        """Seconds a frame of ``kind`` (``"iframe"`` or ``"pframe"``) should take."""
        if kind == IFrame.type:
            return self.iframe_steps * self.iframe_step_s + self.render_s
        return self.pframe_steps * self.pframe_step_s + self.render_s

    @property
    def seconds(self) -> float | None:
        """Seconds the whole encode should take (None when the frame count is unknown)."""
        if self.frames is None:
            return None
        return self.iframes * self.frame_seconds(IFrame.type) + (self.frames - self.iframes) * self.frame_seconds(PFrame.type)


def estimate_encode(fitter: FrameFitter, first: int, frames: int | None) -> EncodeEstimate:
    """The estimate for encoding ``frames`` frames (None: unknown) from frame number ``first``."""
    iframe_step_s, pframe_step_s, render_s = fitter.time_steps()
    iframe_steps, pframe_steps = fitter.planned_steps()
    count = frames if frames is not None else 1
    iframes = sum(fitter.settings.starts_group(k) for k in range(first, first + count))
    return EncodeEstimate(first, frames, iframes, iframe_steps, pframe_steps, iframe_step_s, pframe_step_s, render_s)
