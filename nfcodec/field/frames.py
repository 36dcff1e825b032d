"""The network of a stored frame: the one rule that rebuilds it from its record.

The decoder, the encoder's reference and a resumed encode all call
:func:`rebuild`, so they cannot disagree on a frame's weights (SPEC.md,
section 4).
"""

from __future__ import annotations

import numpy as np
import torch

from ..format import BFrame, Header, IFrame, PFrame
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
    :func:`blend` of ``reference`` and ``forward`` (its ``forward`` frame's matrices). Raises
    :class:`~nfcodec.errors.NonFiniteWeightsError`, naming ``where``, when
    the update makes a weight non-finite.
    """
    if isinstance(record, IFrame):
        return _tensors(record.matrices, device)
    if reference is None:
        raise ValueError(f"{where}: a P-frame needs the weights of its reference, frame {record.ref}")
    if isinstance(record, BFrame):
        if forward is None:
            raise ValueError(f"{where}: a B-frame needs the weights of its later reference, frame {record.forward}")
        reference = blend(reference, forward, record.frame - record.ref, record.forward - record.frame)
    if record.motion is not None:
        if header is None:
            raise ValueError(f"{where}: a P-frame with motion needs its stream's header")
        motion = torch.from_numpy(record.motion).to(device)
        reference = kind_of(header.architecture).moved(reference, motion, header.width, header.height)
    residual = None if record.residual is None else torch.from_numpy(record.residual).to(device)
    lora = LoRA(_tensors(record.lora_A, device), _tensors(record.lora_B, device), record.rank, residual)
    return merge(reference, lora, where)


def blend(before: list[torch.Tensor], after: list[torch.Tensor], back: int, ahead: int) -> list[torch.Tensor]:
    """The reference of a B-frame ``back`` frames after the network ``before`` and ``ahead``
    frames before ``after``: each weight ``before`` x a + ``after`` x b, a = ahead / (back + ahead)
    and b = back / (back + ahead) rounded to binary32, the nearer network weighed more, every
    product and sum rounded to binary32 as SPEC.md's section 4 has it."""
    a, b = (torch.tensor(v, dtype=torch.float32) for v in (ahead / (back + ahead), back / (back + ahead)))
    return [torch.add(torch.mul(x, a.to(x.device)), torch.mul(y, b.to(y.device))) for x, y in zip(before, after)]


def _tensors(arrays: list[np.ndarray], device: torch.device) -> list[torch.Tensor]:
    """``arrays`` as tensors on ``device``, one conversion each: views of one concatenated
    tensor took 49 µs a record against 17 in a decode at 128x72 (docs/notes.md#tried-0.9.3)."""
    return [torch.from_numpy(a).to(device) for a in arrays]
