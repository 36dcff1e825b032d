"""Entropy coding of quantised tensors (SPEC.md, section 2, "Coded tensors").

A tensor is stored as integers ``q`` with ``value = q * step``. Each tensor
has a prior, a two-sided geometric distribution over ``[-peak, peak]`` with a
decay per step (from format version 5 the tensors of a record share one
peak; from version 7 a P-frame's decays are 4-bit codes into :data:`DECAY_CODES`, which
version 8 codes at the head of the record's rANS stream, and version 9 lets a code ask for
each element's decay by the magnitudes of its causal neighbours),
turned into integer frequencies by integer arithmetic only (:func:`frequencies`), so
any decoder rebuilds exactly the encoder's tables.
All the tensors of a record share one rANS stream (constriction's
``AnsCoder``: 32-bit words, 64-bit state, 24-bit precision), so a record pays
the coder's final-state overhead once. Decoding never reads past the words
given and never makes more symbols than the record's shapes ask for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any

import constriction
import numpy as np

from ..errors import CorruptRecordError
from .context_model import MODEL_DECAYS, ContextModel, restore_modelled
from .contexts import CONTEXT_SHIFTS, contexts, neighbour_contexts, saturated

#: constriction's entropy models and rANS coder (the package ships no type information).
Model = Any
Coder = Any

#: Bits of precision of the coder's probabilities: frequencies sum to 2^24.
PRECISION = 24
#: Largest |q| a tensor may hold: tables stay at most 65537 symbols.
MAX_PEAK = 1 << 15
#: Decays are u8: the ratio of neighbouring weights is decay / 256.
DECAYS = 256
#: Version 7 P-frames' decays, by 4-bit code: their Laplace scales spaced evenly in log from 0.12
#: to 60 steps (d = 256 exp(-1 / scale)). On the calm sample's default P-frames they cost 1.0 byte of
#: code more than free u8 decays and save 10.5 bytes of priors (docs/notes.md#release-0.9).
DECAY_CODES = (0, 1, 7, 23, 52, 90, 128, 162, 189, 210, 224, 235, 242, 246, 250, 252)
#: Version 8 P-frames code each tensor's decay code k inside the record's rANS stream, at frequency
#: 4096 x DECAY_CODE_WEIGHTS[k] of 2^24: the codes' shares in the calm and action samples' default
#: streams, one added to every count (2.6 bits a code where the 4-bit codes took 4; docs/notes.md#format-8).
DECAY_CODE_WEIGHTS = (1490, 5, 81, 212, 408, 670, 726, 353, 109, 24, 4, 4, 5, 1, 1, 3)
#: Version 9's frequencies of its 32 decay codes, 4096 x weight of 2^24 (docs/notes.md#release-0.9.6).
CONTEXT_CODE_WEIGHTS = (715, 4, 2, 157, 65, 461, 1633, 133, 4, 2, 2, 2, 2, 2, 2, 2,
                        2, 2, 78, 214, 439, 141, 14, 2, 2, 2, 2, 2, 2, 2, 2, 2)
def frequencies(peak: int, decay: int) -> np.ndarray:
    """Integer frequencies of the symbols -peak ... peak (index q + peak), summing to 2^24.

    Weights: w_0 = 2^32, w_k = floor(w_(k-1) x decay / 256); symbol q weighs w_|q|.
    Each symbol gets 1 + floor(w_|q| x F / W) with F = 2^24 - (2 peak + 1) and W the
    sum of all weights; what the floors leave of F goes to symbol 0.
    """
    half = _tables(peak, np.array([decay], np.int64))[0]
    return np.concatenate([half[:0:-1], half])


def split_frequencies(peak: int, decay: int) -> np.ndarray:
    """Integer frequencies of the symbols -peak ... peak of a table centred half a step above 0
    (version 11's modelled grids): symbol e weighs w_(e - 1) for e >= 1 and w_(-e) for e <= 0,
    the weights of :func:`frequencies`; each gets 1 + floor(w x F / W) and what the floors leave
    of F goes to symbol 0."""
    weights = _weights(peak, np.array([decay], np.int64))[0]
    both = np.concatenate([weights[::-1], weights[:-1]])
    free = (1 << PRECISION) - (2 * peak + 1)
    shares = both * free // both.sum()
    shares[peak] += free - shares.sum()
    return shares + 1


def _weights(peak: int, decays: np.ndarray) -> np.ndarray:
    """The weights w_0 = 2^32, w_k = floor(w_(k-1) x decay / 256) of |q| = 0 ... peak, a row per decay."""
    weights = np.zeros((len(decays), peak + 1), np.int64)
    weights[:, 0] = 1 << 32
    for k in range(1, peak + 1):
        weights[:, k] = (weights[:, k - 1] * decays) >> 8
        if not weights[:, k].any():  # every later weight is 0 too: at most ~5700 steps at decay 255
            break
    return weights


def _tables(peak: int, decays: np.ndarray) -> np.ndarray:
    """The frequencies of |q| = 0 ... peak under each of ``decays`` (one row per decay)."""
    weights = _weights(peak, decays)
    free = (1 << PRECISION) - (2 * peak + 1)
    total = weights[:, :1] + 2 * weights[:, 1:].sum(axis=1, keepdims=True)
    shares = weights * free // total
    shares[:, 0] += free - shares[:, 0] - 2 * shares[:, 1:].sum(axis=1)
    return shares + 1


@dataclass(frozen=True)
class Prior:
    """One tensor's coding parameters: its step code, peak |q| and decay."""

    step: int
    peak: int
    decay: int = 0
    #: Version 9: each element's decay follows from ``decay`` by its context (:func:`contexts`).
    contexts: bool = False

    @property
    def coded(self) -> bool:
        """Whether the tensor has symbols in the stream (a tensor of peak 0 is all zeros)."""
        return self.peak > 0

    def context_decays(self) -> tuple[int, ...]:
        """The decays of contexts 0 to 3 of a prior coded by contexts."""
        base = DECAY_CODES.index(self.decay)
        return tuple(DECAY_CODES[min(len(DECAY_CODES) - 1, base + shift)] for shift in CONTEXT_SHIFTS)


@dataclass(frozen=True)
class DecayCodes:
    """How a P-frame codes its decays in its rANS stream: the frequency weights (summing to
    4096) of codes 0 ... 15 (:data:`DECAY_CODES`) and, in version 9, of codes 16 ... 31, the
    same decays by contexts."""

    weights: tuple[int, ...]

    @property
    def contexts(self) -> bool:
        return len(self.weights) > len(DECAY_CODES)

    def index(self, prior: Prior) -> int:
        """The code of ``prior``."""
        return DECAY_CODES.index(prior.decay) + len(DECAY_CODES) * prior.contexts

    def prior(self, step: int, peak: int, code: int) -> Prior:
        """The prior code ``code`` stands for."""
        return Prior(step, peak, DECAY_CODES[code % len(DECAY_CODES)], code >= len(DECAY_CODES))


#: Version 8 P-frames' codes.
PLAIN_CODES = DecayCodes(DECAY_CODE_WEIGHTS)
#: Version 9 P-frames' codes.
CONTEXT_CODES = DecayCodes(CONTEXT_CODE_WEIGHTS)


def code_bits(counts: np.ndarray, peak: int, decay: int) -> float:
    """Bits the coder spends on symbols whose |q| histogram is ``counts`` under (peak, decay)."""
    return float(_bits(counts, peak, np.array([decay], np.int64))[0])


def _bits(counts: np.ndarray, peak: int, decays: np.ndarray) -> np.ndarray:
    return (counts * (PRECISION - np.log2(_tables(peak, decays).astype(np.float64)))).sum(axis=1)


def fit_prior(q: np.ndarray, step: int) -> Prior:
    """The prior of integers ``q``: their peak, and the decay that codes them in the fewest bits."""
    return fit_shared_priors([q], [step])[0]


def fit_shared_priors(tensors: list[np.ndarray], steps: list[int], codes: DecayCodes | None = None) -> list[Prior]:
    """The priors of integer tensors (of step codes ``steps``) under one peak, the largest |q|
    of them all (format version 5), each with the decay that codes it in the fewest bits:
    any u8; with ``codes`` (version 8
    and 9 P-frames, whose decay codes are coded too) the code of ``codes`` whose decays, by
    contexts where it has them, and own bits code the tensor in the fewest bits."""
    peak = max((int(np.abs(q).max()) for q in tensors if q.size), default=0)
    if peak > MAX_PEAK:
        raise ValueError(f"|q| up to {peak} exceeds the largest peak a stream allows, {MAX_PEAK}: use a larger step")
    if peak == 0:
        return [Prior(step, 0) for step in steps]
    if codes is not None:
        costs = PRECISION - np.log2(_tables(peak, np.array(DECAY_CODES, np.int64)).astype(np.float64))
        own = np.log2(sum(codes.weights) / np.array(codes.weights, np.float64))
        return [_cheapest_code(q, step, peak, codes, costs, own) for q, step in zip(tensors, steps)]
    allowed = np.arange(DECAYS, dtype=np.int64)
    costs = PRECISION - np.log2(_tables(peak, allowed).astype(np.float64))
    return [Prior(step, peak, int(allowed[np.argmin(costs @ np.bincount(np.abs(q).ravel(), minlength=peak + 1))]))
            for q, step in zip(tensors, steps)]


def _cheapest_code(q: np.ndarray, step: int, peak: int, codes: DecayCodes, costs: np.ndarray,
                   own: np.ndarray) -> Prior:
    """The prior of the code of ``codes`` that codes ``q`` (and itself) in the fewest bits, given
    the bits ``costs[k, |q|]`` of each value under code k's decay and each code's ``own`` bits."""
    counts = np.zeros((len(CONTEXT_SHIFTS), peak + 1), np.int64)
    np.add.at(counts, (contexts(q).ravel(), np.abs(q).ravel()), 1)
    bits = costs @ counts.T  # bits[k, c]: the elements of context c under code k's decay
    plain = bits.sum(axis=1)
    if codes.contexts:
        last = len(DECAY_CODES) - 1
        shifted = [bits[np.minimum(last, np.arange(len(DECAY_CODES)) + shift), c] for c, shift in enumerate(CONTEXT_SHIFTS)]
        plain = np.concatenate([plain, sum(shifted)])
    return codes.prior(step, peak, int(np.argmin(plain + own)))


#: Priors of peaks up to this keep their model for the next record (most records repeat a few priors).
CACHED_PEAK = 255


def _model(prior: Prior) -> Model:
    """The coder's model of ``prior``; built once per (peak, decay) for small peaks."""
    return _cached_model(prior.peak, prior.decay) if prior.peak <= CACHED_PEAK else _new_model(prior.peak, prior.decay)


def _new_model(peak: int, decay: int) -> Model:
    return _categorical(frequencies(peak, decay))


def _categorical(frequencies: np.ndarray) -> Model:
    """The coder's model of integer ``frequencies`` (each at least 1) summing to 2^24."""
    # Float "probabilities" f - 1 summing to 2^24 - n: constriction's fast quantisation gives each
    # symbol exactly 1 + (f - 1) = f (its scale is exactly 1.0 and every sum is an exact integer).
    return constriction.stream.model.Categorical((frequencies - 1).astype(np.float64), perfect=False)


_cached_model = lru_cache(maxsize=1024)(_new_model)


@lru_cache(maxsize=2)
def _decay_code_model(codes: DecayCodes) -> Model:
    return _categorical(np.array(codes.weights, np.int64) << 12)


def encode(tensors: list[np.ndarray], priors: list[Prior], codes: DecayCodes | None = None,
           tables: Sequence[np.ndarray | None] = ()) -> bytes:
    """One rANS stream of every coded tensor's integers, tensor 0 first, each in C order.

    With ``codes`` (version 8 and 9 P-frames) the stream starts with every tensor's decay
    code (when the peak is not 0) and ends without the zero bytes at the top of its last word.
    A tensor given ``tables`` (version 11's modelled grids) is the residuals in coding order,
    each coded under its own table of :func:`modelled_models`.
    """
    coder = constriction.stream.stack.AnsCoder()
    padded = list(tables) + [None] * (len(tensors) - len(tables))
    for q, prior, table in reversed(list(zip(tensors, priors, padded))):
        if prior.coded and q.size:
            symbols = (q.ravel() + prior.peak).astype(np.int32)
            if table is not None:
                models = modelled_models(prior.peak)
                for symbol, t in zip(symbols[::-1].tolist(), table[::-1].tolist()):
                    coder.encode_reverse(symbol, models[t])
            elif prior.contexts:
                models = _context_models(prior)
                for symbol, c in zip(symbols[::-1].tolist(), contexts(q).ravel()[::-1].tolist()):
                    coder.encode_reverse(symbol, models[c])
            else:
                coder.encode_reverse(symbols, _model(prior))
    if codes is not None and priors and priors[0].coded:
        coder.encode_reverse(np.array([codes.index(p) for p in priors], np.int32), _decay_code_model(codes))
    code = coder.get_compressed().astype("<u4").tobytes()
    return code.rstrip(b"\0") if codes is not None else code


@lru_cache(maxsize=8)
def modelled_models(peak: int) -> list[Model]:
    """The coder's models of a modelled grid's tables under ``peak``: table 2 k + s is decay
    code k of :data:`~.context_model.MODEL_DECAYS`, centred on the prediction (s = 0) or half a step above it."""
    return [_categorical(split_frequencies(peak, decay) if split else frequencies(peak, decay))
            for decay in MODEL_DECAYS for split in (0, 1)]


def decode(shapes: Sequence[tuple[int, ...]], priors: list[Prior], code: bytes, where: str,
           model: ContextModel | None = None, modelled: int = 0) -> list[np.ndarray]:
    """The integers of tensors of ``shapes`` from the rANS stream ``code``; the first ``modelled``
    coded by ``model`` (:func:`~.context_model.restore_modelled`: their integers, not residuals).

    Raises :class:`CorruptRecordError` unless ``code`` is whole 32-bit words
    that decode to exactly these symbols with every word used.
    """
    if len(code) % 4:
        raise CorruptRecordError(f"{where}: coded data of {len(code)} bytes is not whole 32-bit words")
    return _decode_tensors(shapes, priors, _coder(code, _codes_symbols(shapes, priors), where), where, model, modelled)


def decode_with_decays(shapes: Sequence[tuple[int, ...]], steps: tuple[int, ...], peak: int, code: bytes,
                       where: str, codes: DecayCodes = PLAIN_CODES) -> tuple[list[np.ndarray], list[Prior]]:
    """The integers of tensors of ``shapes`` (step codes ``steps``) under ``peak``, and their
    priors, from a version 8 or 9 P-frame's rANS stream ``code`` (decay codes ``codes``): the
    decay codes first (when peak is not 0), then the tensors; the top bytes of its last word
    may be left out (zeros)."""
    if not peak:
        priors = [Prior(step, 0) for step in steps]
        return _decode_tensors(shapes, priors, _coder(code, _codes_symbols(shapes, priors), where), where), priors
    if code.endswith(b"\0"):
        raise CorruptRecordError(f"{where}: coded data ends in a zero byte")
    words = code + bytes(-len(code) % 4)
    coder = _coder(words, True, where)  # the decay codes at least
    priors = [codes.prior(step, peak, k) for step, k in zip(steps, coder.decode(_decay_code_model(codes), len(steps)).tolist())]
    return _decode_tensors(shapes, priors, coder, where), priors


def _codes_symbols(shapes: Sequence[tuple[int, ...]], priors: list[Prior]) -> bool:
    """Whether tensors of ``shapes`` under ``priors`` have any symbols in the stream."""
    return any(p.coded and math.prod(shape) for shape, p in zip(shapes, priors))


def _coder(code: bytes, symbols_coded: bool, where: str) -> Coder:
    """A rANS decoder of the whole words ``code``, which must be empty exactly when no symbols are coded."""
    if symbols_coded != bool(code):
        raise CorruptRecordError(f"{where}: expected {'coded data' if symbols_coded else 'no coded data'} for these priors")
    try:
        return constriction.stream.stack.AnsCoder(np.frombuffer(code, "<u4").astype(np.uint32))
    except ValueError:
        raise CorruptRecordError(f"{where}: coded data ends in a zero word") from None


def _decode_tensors(shapes: Sequence[tuple[int, ...]], priors: list[Prior], coder: Coder, where: str,
                    model: ContextModel | None = None, modelled: int = 0) -> list[np.ndarray]:
    """The integers of tensors of ``shapes`` under ``priors`` from ``coder``, which they must empty;
    the first ``modelled`` coded by ``model``."""
    counts = [math.prod(shape) for shape in shapes]
    starts = np.cumsum([0] + counts).tolist()
    symbols = np.zeros(starts[-1], np.int64)  # one array for the record, every tensor a view of it
    peaks = np.zeros(len(counts), np.int64)
    for k, (prior, count) in enumerate(zip(priors, counts)):
        if k < modelled and model is not None:  # rebuilt from the model even where every residual is 0 (peak 0)
            grid = _decode_modelled(coder, model, prior.peak, (shapes[k][0], shapes[k][1]), f"{where}, grid {k}")
            symbols[starts[k]:starts[k + 1]] = grid.reshape(-1) + prior.peak
            peaks[k] = prior.peak
        elif prior.coded and count:
            if prior.contexts:
                _decode_by_contexts(coder, prior, shapes[k], symbols[starts[k]:starts[k + 1]])
            else:
                symbols[starts[k]:starts[k + 1]] = coder.decode(_model(prior), count)
            peaks[k] = prior.peak
    if not coder.is_empty() or coder.num_words():  # a zero state with words left is hostile, not a stream's end
        raise CorruptRecordError(f"{where}: coded data does not end with the last symbol")
    symbols -= np.repeat(peaks, counts)
    return [symbols[start:end].reshape(shape) for start, end, shape in zip(starts, starts[1:], shapes)]


def _decode_modelled(coder: Coder, model: ContextModel, peak: int, shape: tuple[int, int], where: str) -> np.ndarray:
    """The integers of a grid of ``shape`` coded by ``model`` under ``peak``, a front at a time
    (:func:`~.context_model.restore_modelled`), each residual under its own table."""
    models, decode = (modelled_models(peak) if peak else []), coder.decode

    def residuals_of(tables: np.ndarray) -> np.ndarray:
        if not peak:
            return np.zeros(len(tables), np.int64)
        return np.array([decode(models[t]) for t in tables.tolist()], np.int64) - peak

    return restore_modelled(model, shape, residuals_of, where)


def _decode_by_contexts(coder: Coder, prior: Prior, shape: tuple[int, ...], out: np.ndarray) -> None:
    """The symbols (q + peak) of a tensor of ``shape`` coded by contexts, into ``out`` in C
    order: one at a time, as each element's context needs the elements left of and above it;
    row by row into ``out``, so a large tensor never lives as Python integers."""
    models = _context_models(prior)
    by_left = [[models[c] for c in row] for row in neighbour_contexts()]  # by_left[left][up]: the model
    near = saturated(np.arange(-prior.peak, prior.peak + 1)).tolist()  # by symbol q + peak
    decode, columns = coder.decode, math.prod(shape[1:])
    above = [0] * columns
    for start in range(0, out.size, max(columns, 1)):
        left, row = 0, []
        for up in above:
            symbol = decode(by_left[left][up])
            row.append(symbol)
            left = near[symbol]
        out[start:start + columns] = row
        above = [near[symbol] for symbol in row]


def _context_models(prior: Prior) -> list[Model]:
    """The coder's models of contexts 0 to 3 of ``prior``."""
    return [_model(replace(prior, decay=decay, contexts=False)) for decay in prior.context_decays()]
