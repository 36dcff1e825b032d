"""How long an encode will take on this machine, told before it starts.

A few steps of the stream's own fits are timed at its size on its device
(:meth:`~.frames.FrameFitter.time_steps`) and multiplied out by the steps each
frame plans: the presets' budgets are fixed step counts, so what varies
between machines and sizes is the cost of a step, and that is what is measured.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..format import IFrame, PFrame
from .frames import FrameFitter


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

    def steps(self, kind: str) -> int:
        """The steps a frame of ``kind`` (``"iframe"`` or ``"pframe"``) plans."""
        return self.iframe_steps if kind == IFrame.type else self.pframe_steps

    def step_seconds(self, kind: str) -> float:
        """The seconds a step of a ``kind`` frame's fit took when timed."""
        return self.iframe_step_s if kind == IFrame.type else self.pframe_step_s

    def frame_seconds(self, kind: str, step_s: float | None = None) -> float:
        """Seconds a frame of ``kind`` should take, at ``step_s`` a step when given
        (a pace measured since), else at the timed one."""
        return self.steps(kind) * (self.step_seconds(kind) if step_s is None else step_s) + self.render_s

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
    iframes = sum(fitter.plan.starts_group(k) for k in range(first, first + count))
    return EncodeEstimate(first=first, frames=frames, iframes=iframes, iframe_steps=iframe_steps,
                          pframe_steps=pframe_steps, iframe_step_s=iframe_step_s, pframe_step_s=pframe_step_s,
                          render_s=render_s)
