"""A B-frame's two references: the blend of their networks, and since version 14 each
reference's grids moved by its own motion grid before they are blended (SPEC.md, section 4)."""

from __future__ import annotations

from collections.abc import Callable

import torch

#: How a field moves a frame's matrices by a motion grid: its kind's ``moved`` at the stream's size.
Move = Callable[[list[torch.Tensor], torch.Tensor], list[torch.Tensor]]


def blend(before: list[torch.Tensor], after: list[torch.Tensor], back: int, ahead: int) -> list[torch.Tensor]:
    """The reference of a B-frame ``back`` frames after the network ``before`` and ``ahead``
    frames before ``after``: each weight ``before`` x a + ``after`` x b, a = ahead / (back + ahead)
    and b = back / (back + ahead) rounded to binary32, the nearer network weighed more, every
    product and sum rounded to binary32 as SPEC.md's section 4 has it."""
    a, b = (torch.tensor(v, dtype=torch.float32) for v in (ahead / (back + ahead), back / (back + ahead)))
    return [torch.add(torch.mul(x, a.to(x.device)), torch.mul(y, b.to(y.device))) for x, y in zip(before, after)]


class Blend:
    """The two networks a B-frame is coded on, ``before`` it by ``back`` frames and ``after`` it
    by ``ahead``: :attr:`matrices` is their :func:`blend`, and :meth:`moved` blends them each
    moved by its half of a B-frame's motion grid (version 14), so that content moving across the
    three frames lands in both at its place in the B-frame rather than as two half-strength copies."""

    def __init__(self, before: list[torch.Tensor], after: list[torch.Tensor], back: int, ahead: int) -> None:
        self.before, self.after, self.back, self.ahead = before, after, back, ahead
        self.matrices = blend(before, after, back, ahead)

    def moved(self, move: Move, motion: torch.Tensor) -> list[torch.Tensor]:
        """The blend of ``before`` moved by the upper half of the rows of ``motion`` and ``after`` by
        the lower half, each by ``move``."""
        half = motion.shape[0] // 2
        return blend(move(self.before, motion[:half]), move(self.after, motion[half:]), self.back, self.ahead)


def matrices_of(reference: list[torch.Tensor] | Blend) -> list[torch.Tensor]:
    """The matrices an update is added to where nothing moves them: a :class:`Blend`'s blend, or a
    P-frame's ``reference`` itself."""
    return reference.matrices if isinstance(reference, Blend) else reference


def moved_reference(reference: list[torch.Tensor] | Blend, move: Move, motion: torch.Tensor) -> list[torch.Tensor]:
    """``reference`` moved by ``motion`` through ``move``: a :class:`Blend`'s two networks each by its
    half of the grid, then blended (:meth:`Blend.moved`), a P-frame's reference by the whole grid."""
    return reference.moved(move, motion) if isinstance(reference, Blend) else move(reference, motion)
