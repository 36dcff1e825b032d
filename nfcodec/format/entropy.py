"""Entropy coding of quantised tensors (SPEC.md, section 2, "Coded tensors").

A tensor is stored as integers ``q`` with ``value = q * step``. Each tensor
has a prior, a two-sided geometric distribution over ``[-peak, peak]`` with a
decay per step (from format version 5 the tensors of a record share one
peak; from version 7 a P-frame's decays are 4-bit codes into :data:`DECAY_CODES`, which
version 8 codes at the head of the record's rANS stream),
turned into integer frequencies by integer arithmetic only (:func:`frequencies`), so
any decoder rebuilds exactly the encoder's tables.
All the tensors of a record share one rANS stream (constriction's
``AnsCoder``: 32-bit words, 64-bit state, 24-bit precision), so a record pays
the coder's final-state overhead once. Decoding never reads past the words
given and never makes more symbols than the record's shapes ask for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import constriction
import numpy as np

from ..errors import CorruptRecordError

#: Bits of precision of the coder's probabilities: frequencies sum to 2^24.
PRECISION = 24
#: Largest |q| a tensor may hold: tables stay at most 65537 symbols.
MAX_PEAK = 1 << 15
#: Decays are u8: the ratio of neighbouring weights is decay / 256.
DECAYS = 256
#: Version 7 P-frames' decays, by 4-bit code: their Laplace scales spaced evenly in log from 0.12
#: to 60 steps (d = 256 exp(-1 / scale)). On the calm sample's default P-frames they cost 1.0 byte of
#: code more than free u8 decays and save 10.5 bytes of priors (README, "The latent-grid field").
DECAY_CODES = (0, 1, 7, 23, 52, 90, 128, 162, 189, 210, 224, 235, 242, 246, 250, 252)
#: Version 8 P-frames code each tensor's decay code k inside the record's rANS stream, at frequency
#: 4096 x DECAY_CODE_WEIGHTS[k] of 2^24: the codes' shares in the calm and action samples' default
#: streams, one added to every count (2.6 bits a code where the 4-bit codes took 4; README, "Format 8").
DECAY_CODE_WEIGHTS = (1490, 5, 81, 212, 408, 670, 726, 353, 109, 24, 4, 4, 5, 1, 1, 3)
#: Step codes are u8: step = (4 + code % 4) * 2^-(code // 4 + 2).
STEP_CODES = 256


@lru_cache(maxsize=STEP_CODES)
def step_size(code: int) -> np.float32:
    """The quantisation step of step code ``code``: (4 + code mod 4) x 2^-(code div 4 + 2), exact in float32."""
    return np.float32(np.ldexp(np.float32(4 + code % 4), -(code // 4 + 2)))


def step_code(step: float) -> int:
    """The step code whose step is nearest ``step`` in ratio (the encoder's choice of grid)."""
    steps = np.array([step_size(c) for c in range(STEP_CODES)], np.float64)
    return int(np.argmin(np.abs(np.log2(steps / step))))


def frequencies(peak: int, decay: int) -> np.ndarray:
    """Integer frequencies of the symbols -peak ... peak (index q + peak), summing to 2^24.

    Weights: w_0 = 2^32, w_k = floor(w_(k-1) x decay / 256); symbol q weighs w_|q|.
    Each symbol gets 1 + floor(w_|q| x F / W) with F = 2^24 - (2 peak + 1) and W the
    sum of all weights; what the floors leave of F goes to symbol 0.
    """
    half = _tables(peak, np.array([decay], np.int64))[0]
    return np.concatenate([half[:0:-1], half])


def _tables(peak: int, decays: np.ndarray) -> np.ndarray:
    """The frequencies of |q| = 0 ... peak under each of ``decays`` (one row per decay)."""
    weights = np.zeros((len(decays), peak + 1), np.int64)
    weights[:, 0] = 1 << 32
    for k in range(1, peak + 1):
        weights[:, k] = (weights[:, k - 1] * decays) >> 8
        if not weights[:, k].any():  # every later weight is 0 too: at most ~5700 steps at decay 255
            break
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

    @property
    def coded(self) -> bool:
        """Whether the tensor has symbols in the stream (a tensor of peak 0 is all zeros)."""
        return self.peak > 0


def code_bits(counts: np.ndarray, peak: int, decay: int) -> float:
    """Bits the coder spends on symbols whose |q| histogram is ``counts`` under (peak, decay)."""
    return float(_bits(counts, peak, np.array([decay], np.int64))[0])


def _bits(counts: np.ndarray, peak: int, decays: np.ndarray) -> np.ndarray:
    return (counts * (PRECISION - np.log2(_tables(peak, decays).astype(np.float64)))).sum(axis=1)


def fit_prior(q: np.ndarray, step: int) -> Prior:
    """The prior of integers ``q``: their peak, and the decay that codes them in the fewest bits."""
    return fit_shared_priors([q], [step])[0]


def fit_shared_priors(tensors: list[np.ndarray], steps: list[int],
                      decays: tuple[int, ...] | None = None, coded: bool = False) -> list[Prior]:
    """The priors of integer tensors (of step codes ``steps``) under one peak, the largest |q|
    of them all (format version 5), each with the decay that codes it in the fewest bits:
    any u8, or one of ``decays`` when given (:data:`DECAY_CODES`); with ``coded`` (version 8
    P-frames, whose decay codes are coded too) one of :data:`DECAY_CODES`, in the fewest bits
    with its code's own."""
    peak = max((int(np.abs(q).max()) for q in tensors if q.size), default=0)
    if peak > MAX_PEAK:
        raise ValueError(f"|q| up to {peak} exceeds the largest peak a stream allows, {MAX_PEAK}: use a larger step")
    if peak == 0:
        return [Prior(step, 0) for step in steps]
    if coded:
        decays = DECAY_CODES
    allowed = np.arange(DECAYS, dtype=np.int64) if decays is None else np.array(decays, np.int64)
    costs = PRECISION - np.log2(_tables(peak, allowed).astype(np.float64))
    own = np.log2(sum(DECAY_CODE_WEIGHTS) / np.array(DECAY_CODE_WEIGHTS)) if coded else 0.0
    return [Prior(step, peak, int(allowed[np.argmin(costs @ np.bincount(np.abs(q).ravel(), minlength=peak + 1) + own)]))
            for q, step in zip(tensors, steps)]


#: Priors of peaks up to this keep their model for the next record (most records repeat a few priors).
CACHED_PEAK = 255


def _model(prior: Prior):
    """The coder's model of ``prior``; built once per (peak, decay) for small peaks."""
    return _cached_model(prior.peak, prior.decay) if prior.peak <= CACHED_PEAK else _new_model(prior.peak, prior.decay)


def _new_model(peak: int, decay: int):
    return _categorical(frequencies(peak, decay))


def _categorical(frequencies: np.ndarray):
    """The coder's model of integer ``frequencies`` (each at least 1) summing to 2^24."""
    # Float "probabilities" f - 1 summing to 2^24 - n: constriction's fast quantisation gives each
    # symbol exactly 1 + (f - 1) = f (its scale is exactly 1.0 and every sum is an exact integer).
    return constriction.stream.model.Categorical((frequencies - 1).astype(np.float64), perfect=False)


_cached_model = lru_cache(maxsize=1024)(_new_model)


@lru_cache(maxsize=1)
def _decay_code_model():
    return _categorical(np.array(DECAY_CODE_WEIGHTS, np.int64) << 12)


def encode(tensors: list[np.ndarray], priors: list[Prior], coded_decays: bool = False) -> bytes:
    """One rANS stream of every coded tensor's integers, tensor 0 first, each in C order.

    With ``coded_decays`` (version 8 P-frames) the stream starts with every tensor's decay
    code (when the peak is not 0) and ends without the zero bytes at the top of its last word.
    """
    coder = constriction.stream.stack.AnsCoder()
    for q, prior in reversed(list(zip(tensors, priors))):
        if prior.coded and q.size:
            coder.encode_reverse((q.ravel() + prior.peak).astype(np.int32), _model(prior))
    if coded_decays and priors and priors[0].coded:
        coder.encode_reverse(np.array([DECAY_CODES.index(p.decay) for p in priors], np.int32), _decay_code_model())
    code = coder.get_compressed().astype("<u4").tobytes()
    return code.rstrip(b"\0") if coded_decays else code


def decode(shapes: list[tuple[int, ...]], priors: list[Prior], code: bytes, where: str) -> list[np.ndarray]:
    """The integers of tensors of ``shapes`` from the rANS stream ``code``.

    Raises :class:`CorruptRecordError` unless ``code`` is whole 32-bit words
    that decode to exactly these symbols with every word used.
    """
    if len(code) % 4:
        raise CorruptRecordError(f"{where}: coded data of {len(code)} bytes is not whole 32-bit words")
    return _decode_tensors(shapes, priors, _coder(code, _codes_symbols(shapes, priors), where), where)


def decode_with_decays(shapes: list[tuple[int, ...]], steps: tuple[int, ...], peak: int, code: bytes,
                       where: str) -> tuple[list[np.ndarray], list[Prior]]:
    """The integers of tensors of ``shapes`` (step codes ``steps``) under ``peak``, and their
    priors, from a version 8 P-frame's rANS stream ``code``: the decay codes first (when peak
    is not 0), then the tensors; the top bytes of its last word may be left out (zeros)."""
    if not peak:
        priors = [Prior(step, 0) for step in steps]
        return _decode_tensors(shapes, priors, _coder(code, _codes_symbols(shapes, priors), where), where), priors
    if code.endswith(b"\0"):
        raise CorruptRecordError(f"{where}: coded data ends in a zero byte")
    words = code + bytes(-len(code) % 4)
    coder = _coder(words, True, where)  # the decay codes at least
    codes = coder.decode(_decay_code_model(), len(steps))
    priors = [Prior(step, peak, DECAY_CODES[k]) for step, k in zip(steps, codes.tolist())]
    return _decode_tensors(shapes, priors, coder, where), priors


def _codes_symbols(shapes: list[tuple[int, ...]], priors: list[Prior]) -> bool:
    """Whether tensors of ``shapes`` under ``priors`` have any symbols in the stream."""
    return any(p.coded and math.prod(shape) for shape, p in zip(shapes, priors))


def _coder(code: bytes, symbols_coded: bool, where: str):
    """A rANS decoder of the whole words ``code``, which must be empty exactly when no symbols are coded."""
    if symbols_coded != bool(code):
        raise CorruptRecordError(f"{where}: expected {'coded data' if symbols_coded else 'no coded data'} for these priors")
    try:
        return constriction.stream.stack.AnsCoder(np.frombuffer(code, "<u4").astype(np.uint32))
    except ValueError:
        raise CorruptRecordError(f"{where}: coded data ends in a zero word") from None


def _decode_tensors(shapes: list[tuple[int, ...]], priors: list[Prior], coder, where: str) -> list[np.ndarray]:
    """The integers of tensors of ``shapes`` under ``priors`` from ``coder``, which they must empty."""
    counts = [math.prod(shape) for shape in shapes]
    starts = np.cumsum([0] + counts).tolist()
    symbols = np.zeros(starts[-1], np.int64)  # one array for the record, every tensor a view of it
    peaks = np.zeros(len(counts), np.int64)
    for k, (prior, count) in enumerate(zip(priors, counts)):
        if prior.coded and count:
            symbols[starts[k]:starts[k + 1]] = coder.decode(_model(prior), count)
            peaks[k] = prior.peak
    if not coder.is_empty() or coder.num_words():  # a zero state with words left is hostile, not a stream's end
        raise CorruptRecordError(f"{where}: coded data does not end with the last symbol")
    symbols -= np.repeat(peaks, counts)
    return [symbols[start:end].reshape(shape) for start, end, shape in zip(starts, starts[1:], shapes)]
