"""The contexts of a version 9 P-frame's tensors (SPEC.md, section 2, "Contexts"), the one
place their rule is written: the coder, its decode loop and the encoder's rate term
(``nfcodec.encoder.rate``, in torch) all ask it here.

An element's context is min(3, min(|left|, 2) + min(|up|, 2)) of its left and upper
neighbours in the tensor seen as a matrix (a neighbour outside it counts as zero); an element
of context c of a tensor whose decay code is b is coded under the decay of code
min(15, b + CONTEXT_SHIFTS[c]).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: How far each context moves a tensor's decay code (towards slower decay: larger values).
CONTEXT_SHIFTS = (0, 2, 4, 5)
#: The neighbour magnitude a context counts at most.
NEAR = 2


def saturated(q: Any) -> Any:
    """min(|q|, :data:`NEAR`) of each element of an integer numpy array or torch tensor ``q``."""
    return abs(q).clip(max=NEAR)


def contexts(q: Any) -> Any:
    """Each element's context in the integer tensor ``q`` (a numpy array or a torch tensor,
    answered in kind) seen as a matrix of ``len(q)`` rows."""
    near = saturated(q.reshape(len(q), -1))
    c = near * 0
    c[:, 1:] += near[:, :-1]
    c[1:, :] += near[:-1, :]
    return c.clip(max=len(CONTEXT_SHIFTS) - 1)


def neighbour_contexts() -> list[list[int]]:
    """The context of an element, ``table[left][up]``, by the :func:`saturated` magnitudes of its
    left and upper neighbours: :func:`contexts` read off, for a decoder going element by element."""
    return [[int(contexts(np.array([[0, up], [left, 0]]))[1, 1]) for up in range(NEAR + 1)]
            for left in range(NEAR + 1)]
