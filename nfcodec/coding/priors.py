"""A record's priors and coded tensors, as the bytes of its body (SPEC.md, section 2, "Priors").

Three forms of priors: each tensor with its own step code, peak and decay (read only:
versions 3 and 4); one peak for the record and a decay per tensor, the step codes given by the
header (from version 5; read only: version 7 P-frames' decays as 4-bit codes into
:data:`~.entropy.DECAY_CODES`); or the peak alone, the decay codes inside the rANS stream
(version 8 and 9 P-frames). Which form a record has is the caller's to say
(``nfcodec.format.versions``): nothing here knows format versions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from . import entropy, prediction
from .checks import expect
from .context_model import ContextModel, modelled_residuals
from .entropy import DecayCodes, Prior
from .leb128 import leb128, read_leb128
from .steps import quantised, scaled


def unpack_priors(data: Any, count: int, where: str) -> list[Prior]:
    """The priors of ``count`` tensors that have their own: each a step code (u8), a peak
    (LEB128) and, when the peak is not 0, a decay (u8)."""
    expect(isinstance(data, bytes), where, "the tensors' priors as bin")
    priors, offset = [], 0
    for i in range(count):
        here = f"{where}, tensor {i}"
        expect(offset < len(data), here, "a step code, found the end of the priors")
        step = data[offset]
        peak, offset = read_leb128(data, offset + 1, 3, here)
        expect(peak <= entropy.MAX_PEAK, here, f"a peak of at most {entropy.MAX_PEAK}, got {peak}")
        decay = 0
        if peak:
            expect(offset < len(data), here, "a decay, found the end of the priors")
            decay, offset = data[offset], offset + 1
        priors.append(Prior(step, peak, decay))
    expect(offset == len(data), where, f"priors of exactly {count} tensors, found {len(data) - offset} bytes more")
    return priors


def pack_shared(peak: int, priors: list[Prior]) -> bytes:
    """Shared priors: the record's peak (LEB128) and, when it is not 0, each tensor's decay (u8)."""
    return leb128(peak) + (bytes(p.decay for p in priors) if peak else b"")


def unpack_shared(data: Any, steps: tuple[int, ...], nibbles: bool, where: str) -> list[Prior]:
    """The priors of a record whose tensors have the step codes ``steps``, as :func:`pack_shared`
    writes them, or with ``nibbles`` (version 7 P-frames) the decays as 4-bit codes into
    :data:`~.entropy.DECAY_CODES`, two to a byte, low nibble first."""
    expect(isinstance(data, bytes), where, "the tensors' priors as bin")
    peak, offset = read_leb128(data, 0, 3, where)
    expect(peak <= entropy.MAX_PEAK, where, f"a peak of at most {entropy.MAX_PEAK}, got {peak}")
    packed = data[offset:]
    if not peak:
        expect(not packed, where, f"no decays after a peak of 0, found {len(packed)} bytes")
        return [Prior(step, 0) for step in steps]
    if not nibbles:
        expect(len(packed) == len(steps), where, f"{len(steps)} decays after a peak of {peak}, found {len(packed)} bytes")
        return [Prior(step, peak, packed[i]) for i, step in enumerate(steps)]
    expect(len(packed) == (len(steps) + 1) // 2, where,
           f"{len(steps)} 4-bit decay codes in {(len(steps) + 1) // 2} bytes after a peak of {peak}, found {len(packed)}")
    codes = [nibble for byte in packed for nibble in (byte & 15, byte >> 4)]
    expect(len(steps) % 2 == 0 or codes[-1] == 0, where, "a zero high nibble after the last decay code")
    return [Prior(step, peak, entropy.DECAY_CODES[codes[i]]) for i, step in enumerate(steps)]


def code_tensors(arrays: list[np.ndarray], steps: list[int], where: str, predicted: int = 0,
                 packed: DecayCodes | None = None, bands: int = 1, flagged: bool | None = None,
                 model: ContextModel | None = None) -> list[bytes]:
    """[priors, code] of ``arrays`` rounded to the grids of their step codes ``steps``, under one
    peak, each with its own u8 decay. The first ``predicted`` tensors are coded as their
    prediction's residuals, each in ``bands`` bands of rows predicted apart, or with ``model``
    as its residuals in coding order, each under its own table (:mod:`.context_model`; their decays 0).
    With ``packed``, the decay codes coded in the rANS stream, [data]: the peak, then the code;
    with ``flagged`` (True or False) the peak is written as 2 x peak + ``flagged``."""
    if len(steps) != len(arrays):
        raise ValueError(f"{where}: a record needs one step code per tensor")
    integers = quantised(arrays, steps)
    tables: list[np.ndarray | None] = []
    if model is not None:
        forms = [modelled_residuals(model, q) for q in integers[:predicted]]
        integers = [e for e, _ in forms] + integers[predicted:]
        tables = [t for _, t in forms]
    else:
        integers = [prediction.band_residuals(q, bands) for q in integers[:predicted]] + integers[predicted:]
    priors = entropy.fit_shared_priors(integers, steps, codes=packed)
    if tables:
        priors = [replace(p, decay=0) if k < len(tables) else p for k, p in enumerate(priors)]
    peak = priors[0].peak if priors else 0
    if packed is not None:
        head = leb128(peak if flagged is None else 2 * peak + (flagged and peak > 0))
        return [head + entropy.encode(integers, priors, codes=packed)]
    return [pack_shared(peak, priors), entropy.encode(integers, priors, tables=tables)]


def decode_tensors(priors_bin: Any, code: Any, shapes: Sequence[tuple[int, ...]], steps: tuple[int, ...] | None,
                   where: str, nibbles: bool = False, predicted: int = 0,
                   model: ContextModel | None = None) -> tuple[list[np.ndarray], list[int]]:
    """The float32 tensors of ``shapes`` (q x step, in float32) and their step codes, under
    shared priors of step codes ``steps`` (``nibbles``: 4-bit decay codes) or, with ``steps``
    None, each tensor's own prior; the first ``predicted`` coded as residuals (by ``model``, when given)."""
    if steps is None:
        priors = unpack_priors(priors_bin, len(shapes), f"{where}, priors")
    else:
        priors = unpack_shared(priors_bin, steps, nibbles, f"{where}, priors")
    expect(isinstance(code, bytes), where, "the coded data as bin")
    if model is not None:
        integers = entropy.decode(shapes, priors, code, f"{where}, coded data", model, predicted)
    else:
        integers = entropy.decode(shapes, priors, code, f"{where}, coded data")
        integers = prediction.restore(integers[:predicted], where) + integers[predicted:]
    codes = [p.step for p in priors]
    return scaled(integers, codes), codes


def decode_packed(data: Any, shapes: Sequence[tuple[int, ...]], steps: tuple[int, ...], where: str,
                  codes: DecayCodes, flagged: int = 0, bands: int = 1) -> tuple[list[np.ndarray], list[int]]:
    """:func:`decode_tensors` of ``data`` that holds the peak (LEB128), then the rANS stream of
    the decay codes (``codes``) and the tensors. With ``flagged`` > 0 the LEB128 is 2 x peak +
    a flag, and the flag set says that the first ``flagged`` tensors are prediction residuals
    in ``bands`` bands of rows (:func:`~.prediction.band_residuals`)."""
    expect(isinstance(data, bytes), where, "the peak and coded data as bin")
    head, offset = read_leb128(data, 0, 3, f"{where}, peak")
    peak, predicted = (head >> 1, flagged if head & 1 else 0) if flagged else (head, 0)
    expect(peak <= entropy.MAX_PEAK, where, f"a peak of at most {entropy.MAX_PEAK}, got {peak}")
    expect(bool(peak) or not predicted, where, "no prediction flag with a peak of 0")
    integers, priors = entropy.decode_with_decays(shapes, steps, peak, data[offset:], f"{where}, coded data", codes)
    integers = prediction.restore_bands(integers[:predicted], bands, where) + integers[predicted:]
    return scaled(integers, [p.step for p in priors]), [p.step for p in priors]
