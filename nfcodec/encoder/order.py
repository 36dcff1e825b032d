"""The order frames are fitted in: with B-frames (format 13), each P-frame before the B-frames
that lie between it and the P-frame before it.

:class:`FrameOrder` takes frames in display order and gives their fitted records back in
display order, the order a stream stores them in. With ``bframes`` N it holds N frames until
the P-frame after them arrives: that P-frame is fitted first, on the one N + 1 frames before
it, then the N B-frames on the two. Frames held when a group ends (the next frame is an
I-frame) or the clip ends are fitted as P-frames on the frame before, so no B-frame refers
across an I-frame and every group is coded on its own, as :mod:`.jobs` needs.

Whether a group has B-frames at all is tried on its first N + 1 frames after the I-frame: fitted
both ways, and B-frames kept for the rest of the group unless they cost more than
:data:`BFRAME_MARGIN` times the low delay's (MSE + lambda x bits, the P-frames' lambda for every
frame; ``adapt_bframes`` False: every group has B-frames). On the action cartoon B-frames took
10.5 % fewer bytes, on the bikes clip's camera footage 21 % more for 1.6 dB less (docs/notes.md#bframes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..format import BFrame, Header, IndexEntry, stored_with_size
from .frames import FrameFitter, FrameRecord

#: B-frames are kept where a group's trial finds them at most this many times the low delay's cost:
#: their gain grows along a group. On the action sample at ``--lambda 1e-4`` they cost 1.016x over
#: its first two frames and 1.008x over eight, and took 10.5 % fewer bytes over its 50; on the bikes
#: clip they cost about 1.5x over two frames, and 1.095x at ``--lambda 1e-5``, where they wrote the
#: same bytes for 0.25 dB less: 1.1 let that through (docs/notes.md#bframes, #bframe-margin).
BFRAME_MARGIN = 1.05


@dataclass(frozen=True)
class Fitted:
    """A fitted frame: its record (before storage), the iterations and seconds of its fit, the
    PSNR of its stored record's frame and the bytes that record takes."""

    record: FrameRecord
    iterations: int
    psnr: float
    seconds: float
    bytes: int


def group_order(entries: list[IndexEntry], bframes: int, adapt: bool = True) -> bool | None:
    """Whether the last group of ``entries`` (a stream being resumed) has B-frames: True where it has
    one or B-frames are not tried (``adapt`` False), False where its first ``bframes`` + 1 frames after
    the I-frame are P-frames, None before that."""
    if bframes and not adapt:
        return True
    key = max(e.frame for e in entries if e.kind == "iframe")
    group = entries[key + 1:]
    if any(e.kind == BFrame.type for e in group):
        return True
    return False if len(group) > bframes or not bframes else None


class FrameOrder:
    """Fits the frames ``first``, ``first + 1``, ... shown to :meth:`push` with ``fitter``, B-frames
    where its plan has them, and takes every stored record into ``fitter`` in the order fitted."""

    def __init__(self, fitter: FrameFitter, header: Header, first: int, bidirectional: bool | None = None) -> None:
        self.fitter = fitter
        self.header = header
        self.next = first
        self._held: list[tuple[int, np.ndarray]] = []
        #: Whether this group has B-frames; None until its first frames have tried (:func:`group_order`).
        self._bidirectional = bidirectional

    @property
    def held(self) -> int:
        """Frames shown but not yet fitted: they wait for the P-frame after them."""
        return len(self._held)

    def push(self, image: np.ndarray) -> list[Fitted]:
        """Show the next frame; the frames this lets it fit, in display order (none while it holds them)."""
        frame, self.next = self.next, self.next + 1
        span = self.fitter.plan.bframes + 1
        if self.fitter.key is None or self.fitter.plan.starts_group(frame):
            fitted = self.flush() + [self._fit(frame, image)]
            self._bidirectional = None if self.fitter.plan.adapt_bframes else True
            return fitted
        if span == 1 or self._bidirectional is False:
            return [self._fit(frame, image)]
        self._held.append((frame, image))
        if len(self._held) < span:
            return []
        held, self._held = self._held, []
        if self._bidirectional:
            return self._segment(held)
        return self._tried(held)

    def _segment(self, held: list[tuple[int, np.ndarray]]) -> list[Fitted]:
        """The frames ``held``, the last a P-frame on the frame before them, the others B-frames."""
        (anchor, anchor_image), between = held[-1], held[:-1]
        fitted = [self._fit(anchor, anchor_image, len(held))]
        fitted += [self._fit_b(frame, image, anchor - len(held), anchor) for frame, image in between]
        return sorted(fitted, key=lambda f: f.record.frame)

    def _tried(self, held: list[tuple[int, np.ndarray]]) -> list[Fitted]:
        """The frames ``held`` fitted as P-frames and as a segment with B-frames, the segment kept unless
        it costs more than :data:`BFRAME_MARGIN` times the P-frames (and the group's order with it)."""
        before = self.fitter.checkpoint()
        low_delay = [self._fit(frame, image) for frame, image in held]
        after = self.fitter.checkpoint()
        self.fitter.restore(before)
        segment = self._segment(held)
        self._bidirectional = self._cost(segment) <= BFRAME_MARGIN * self._cost(low_delay)
        if not self._bidirectional:
            self.fitter.restore(after)
            return low_delay
        return segment

    def _cost(self, fitted: list[Fitted]) -> float:
        """The sum of the frames' MSE (colours in [0, 1]) and lambda x their bits per pixel, P-frames' lambda."""
        per_pixel = self.fitter.plan.pframe_rate.per_pixel
        return sum(10 ** (-f.psnr / 10) + per_pixel * 8 * f.bytes for f in fitted)

    def flush(self) -> list[Fitted]:
        """Fit the frames held, each a P-frame on the frame before it."""
        held, self._held = self._held, []
        return [self._fit(frame, image) for frame, image in held]

    def _fit(self, frame: int, image: np.ndarray, distance: int = 1) -> Fitted:
        began = time.perf_counter()
        record, iterations = self.fitter.fit(frame, image, distance)
        return self._taken(record, iterations, image, began)

    def _fit_b(self, frame: int, image: np.ndarray, ref: int, forward: int) -> Fitted:
        began = time.perf_counter()
        record, iterations = self.fitter.fit_bframe(frame, image, ref, forward)
        return self._taken(record, iterations, image, began)

    def _taken(self, record: FrameRecord, iterations: int, image: np.ndarray, began: float) -> Fitted:
        stored, size = stored_with_size(record, self.header)
        weights = self.fitter.take(stored)
        return Fitted(record, iterations, self.fitter.score(weights, image), time.perf_counter() - began, size)
