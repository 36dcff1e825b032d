"""The network of a stored frame: the one rule that rebuilds it from its record.

The decoder, the encoder's reference and a resumed encode all call
:func:`rebuild`, so they cannot disagree on a frame's weights (SPEC.md,
section 4).
"""

from __future__ import annotations

import numpy as np
import torch

from ..format import BFrame, Header, IFrame, PFrame
from .blend import Blend
from .kinds import kind_of
from .lora import LoRA, merge


def rebuild(record: IFrame | PFrame, reference: list[torch.Tensor] | None, device: torch.device,
            where: str = "update", header: Header | None = None,
            forward: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
    """The parameter matrices of the frame that ``record`` stores, on ``device``.

    An I-frame is its matrices; a P-frame is ``reference`` (the matrices of its
    ``ref`` frame), its grids warped by its motion when it has one (which needs
    the stream's ``header``), plus its update B·A/r on every matrix and its residual, where
    it has one, on the first (version 12). A B-frame (version 13) starts from the
    :func:`~.blend.blend` of ``reference`` and ``forward`` (its ``forward`` frame's matrices), moved
    by its motion; in version 14 each of the two is moved by its own motion grid before they are
    blended (:meth:`~.blend.Blend.moved`). Raises
    :class:`~nfcodec.errors.NonFiniteWeightsError`, naming ``where``, when
    the update makes a weight non-finite.
    """
    if isinstance(record, IFrame):
        return _tensors(record.matrices, device)
    if reference is None:
        raise ValueError(f"{where}: a P-frame needs the weights of its reference, frame {record.ref}")
    if record.motion is not None and header is None:
        raise ValueError(f"{where}: a P-frame with motion needs its stream's header")
    motion = None if record.motion is None else torch.from_numpy(record.motion).to(device)
    if isinstance(record, BFrame):
        if forward is None:
            raise ValueError(f"{where}: a B-frame needs the weights of its later reference, frame {record.forward}")
        pair = Blend(reference, forward, record.frame - record.ref, record.forward - record.frame)
        if motion is not None and header is not None and record.moves_each(header):
            architecture, width, height = header.architecture, header.width, header.height
            reference = pair.moved(lambda matrices, grid: kind_of(architecture).moved(matrices, grid, width, height),
                                   motion)
            motion = None
        else:
            reference = pair.matrices
    if motion is not None and header is not None:
        reference = kind_of(header.architecture).moved(reference, motion, header.width, header.height)
    residual = None if record.residual is None else torch.from_numpy(record.residual).to(device)
    lora = LoRA(_tensors(record.lora_A, device), _tensors(record.lora_B, device), record.rank, residual)
    return merge(reference, lora, where)


def _tensors(arrays: list[np.ndarray], device: torch.device) -> list[torch.Tensor]:
    """``arrays`` as tensors on ``device``, one conversion each: views of one concatenated
    tensor took 49 µs a record against 17 in a decode at 128x72 (docs/notes.md#tried-0.9.3)."""
    return [torch.from_numpy(a).to(device) for a in arrays]
