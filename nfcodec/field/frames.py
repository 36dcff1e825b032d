"""The network of a stored frame: the one rule that rebuilds it from its record.

The decoder, the encoder's reference and a resumed encode all call
:func:`rebuild`, so they cannot disagree on a frame's weights (SPEC.md,
section 4).
"""

from __future__ import annotations

import numpy as np
import torch

from ..format import IFrame, PFrame
from .lora import LoRA, merge


def rebuild(record: IFrame | PFrame, reference: list[torch.Tensor] | None, device: torch.device,
            where: str = "update") -> list[torch.Tensor]:
    """The layer weights of the frame that ``record`` stores, on ``device``.

    An I-frame is its layers; a P-frame is ``reference`` (the weights of its
    ``ref`` frame) plus its update B·A/r on every layer. Raises
    :class:`~nfcodec.errors.NonFiniteWeightsError`, naming ``where``, when
    the update makes a weight non-finite.
    """
    if isinstance(record, IFrame):
        return _tensors(record.layers, device)
    if reference is None:
        raise ValueError(f"{where}: a P-frame needs the weights of its reference, frame {record.ref}")
    lora = LoRA(_tensors(record.lora_A, device), _tensors(record.lora_B, device), record.rank)
    return merge(reference, lora, where)


def _tensors(arrays: list[np.ndarray], device: torch.device) -> list[torch.Tensor]:
    return [torch.from_numpy(a).to(device) for a in arrays]
