"""A learned context model of an I-frame's latent grids (SPEC.md, section 2, "Modelled grids"):
a small MLP on each latent's causal neighbours gives its prediction and its decay, in integer
arithmetic, so any decoder computes exactly what the encoder did (Cool-chic's autoregressive
model, made bit-exact).

The fixed prediction of :mod:`.prediction` and one decay a grid code camera footage's grids at
about 1.8 bits a latent; a model fitted to the frame's own integers (its weights stored in the
record) predicts each latent in half steps and picks its decay from six neighbours, which made
the bikes clip's I-frame 16 % shorter (docs/notes.md#context-model).

A grid is coded in the order of its fronts: front t holds the elements (i, j) with 2 i + j = t,
by increasing i. Every neighbour the model reads lies on an earlier front, so a decoder
evaluates the model on a whole front at once.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from ..errors import CorruptRecordError
from .checks import expect

#: The causal neighbours (row, column offsets) the model reads, in its input order; outside the grid 0.
NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, -2), (-2, 0))
#: Width of the model's two hidden layers.
HIDDEN = 8
#: The shapes (out, in) of its three layers.
LAYER_SHAPES = ((HIDDEN, len(NEIGHBOURS)), (HIDDEN, HIDDEN), (2, HIDDEN))
#: Fractional bits of the model's activations and biases; its weights have WEIGHT_BITS.
ACTIVATION_BITS = 8
WEIGHT_BITS = 5
#: The model reads neighbours clamped to +-this.
INPUT_LIMIT = 255
#: The decay of each of the model's 32 codes: Laplace scales spaced evenly in log from 0.25 to 40
#: steps (d = 256 exp(-1 / scale)), code 0 the lowest: where code 0 had been a decay of 0, fits that
#: drove their codes below 0 cost 3.7x to 3.9x the fixed form (docs/notes.md#context-model).
MODEL_DECAYS = (5, 9, 14, 22, 32, 44, 57, 72, 87, 102, 118, 132, 146, 159, 171, 182,
                191, 200, 208, 214, 220, 225, 230, 233, 237, 239, 242, 244, 246, 247, 249, 250)
#: Bytes of a stored model: int8 weights of the three layers, then int16 biases, little-endian.
MODEL_BYTES = sum(o * i for o, i in LAYER_SHAPES) + 2 * sum(o for o, _ in LAYER_SHAPES)
#: A prediction is clamped to +-this (the largest |q| a coded grid holds).
PREDICTION_LIMIT = 1 << 15


@dataclass(frozen=True, eq=False)
class ContextModel:
    """The integer weights (int8, in units of 2^-WEIGHT_BITS) and biases (int16, in units of
    2^-ACTIVATION_BITS) of the model's three layers; two models are equal when they store the same bytes."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ContextModel) and self.to_bytes() == other.to_bytes()

    def __hash__(self) -> int:
        return hash(self.to_bytes())

    def to_bytes(self) -> bytes:
        """The stored form: every weight as int8, row-major, layer by layer, then every bias as int16
        (a weight or bias outside those ranges is a ValueError: stored, it would wrap to another model)."""
        for kind, values, (low, high) in (("weight", self.weights, (-128, 127)), ("bias", self.biases, (-32768, 32767))):
            for layer, v in enumerate(values):
                if v.size and (int(v.min()) < low or int(v.max()) > high):
                    raise ValueError(f"context model layer {layer}: a {kind} of {int(v.min())} to {int(v.max())}, "
                                     f"outside [{low}, {high}]")
        return b"".join(w.astype(np.int8).tobytes() for w in self.weights) + \
            b"".join(b.astype("<i2").tobytes() for b in self.biases)

    @classmethod
    def from_bytes(cls, data: object, where: str) -> ContextModel:
        """The model of a record's stored bytes (:meth:`to_bytes`)."""
        expect(isinstance(data, bytes) and len(data) == MODEL_BYTES, where, f"a context model of {MODEL_BYTES} bytes")
        assert isinstance(data, bytes)
        weights, biases, at = [], [], 0
        for rows, columns in LAYER_SHAPES:
            weights.append(np.frombuffer(data, np.int8, rows * columns, at).reshape(rows, columns).astype(np.int64))
            at += rows * columns
        for rows, _ in LAYER_SHAPES:
            biases.append(np.frombuffer(data, "<i2", rows, at).astype(np.int64))
            at += 2 * rows
        return cls(tuple(weights), tuple(biases))

    def outputs(self, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each element's prediction and table from its (N, 6) neighbours' integers: activations
        with ACTIVATION_BITS fractional bits, each layer floor((W a + b 2^WEIGHT_BITS) /
        2^WEIGHT_BITS), ReLU between. The first output rounded half up to half steps and clamped
        to +-2 PREDICTION_LIMIT, h, gives
        the prediction floor(h / 2) and, in the table's low bit, whether h is odd (the table
        centred half a step above the prediction); the second, rounded half up and clamped to
        [0, 31], the decay code in the table's other bits (:func:`table_index`)."""
        a = np.clip(neighbours, -INPUT_LIMIT, INPUT_LIMIT).astype(np.int64) << ACTIVATION_BITS
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            a = (a @ w.T + (b << WEIGHT_BITS)) >> WEIGHT_BITS
            if k < len(self.weights) - 1:
                a = np.maximum(a, 0)
        halves = np.clip((a[:, 0] + (1 << (ACTIVATION_BITS - 2))) >> (ACTIVATION_BITS - 1),
                         -2 * PREDICTION_LIMIT, 2 * PREDICTION_LIMIT)
        code = np.clip((a[:, 1] + (1 << (ACTIVATION_BITS - 1))) >> ACTIVATION_BITS, 0, len(MODEL_DECAYS) - 1)
        return halves >> 1, table_index(code, halves & 1)


def table_index(code: np.ndarray, split: np.ndarray) -> np.ndarray:
    """The table of decay code ``code``, centred on the prediction (``split`` 0) or half a step above it (1)."""
    return 2 * code + split


class Fronts:
    """The coding order of an H x W grid, front by front (fronts without elements left out): each
    front's elements' flat places in the grid, and theirs and their neighbours' (:data:`NEIGHBOURS`
    order) in the grid bordered by two zero rows above and two zero columns each side. Made on
    demand, a front at a time: a plan held for every latent took about 70 bytes each."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self.pitch = shape[1] + 4
        self.offsets = np.array([dy * self.pitch + dx for dy, dx in NEIGHBOURS], np.int64)

    @property
    def bordered_size(self) -> int:
        """The elements of the bordered grid."""
        return (self.shape[0] + 2) * self.pitch

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        rows, columns = self.shape
        for t in range(2 * (rows - 1) + columns if rows and columns else 0):
            i = np.arange(max(0, -(-(t - columns + 1) // 2)), min(rows - 1, t // 2) + 1)
            if i.size:
                yield self._places(i, t - 2 * i)

    def all(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every element's places at once, in coding order: the fronts laid end to end."""
        rows, columns = self.shape
        i, j = np.divmod(np.arange(rows * columns, dtype=np.int64), max(columns, 1))
        order = np.lexsort((i, 2 * i + j))
        return self._places(i[order], j[order])

    def _places(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        bordered = (i + 2) * self.pitch + j + 2
        return i * self.shape[1] + j, bordered, bordered[:, None] + self.offsets


def causal_neighbours(q: np.ndarray) -> np.ndarray:
    """The (H x W, 6) integers the model reads for every element of the integer grid ``q``, in
    row-major order (:data:`NEIGHBOURS`, 0 outside the grid): what a decoder has rebuilt when it
    reaches the element."""
    rows, columns = (int(n) for n in q.shape)
    plan = Fronts((rows, columns))
    bordered = np.zeros((rows + 2, plan.pitch), np.int64)
    bordered[2:, 2:columns + 2] = q
    i, j = np.divmod(np.arange(rows * columns, dtype=np.int64), max(columns, 1))
    return bordered.reshape(-1)[((i + 2) * plan.pitch + j + 2)[:, None] + plan.offsets]


def modelled_residuals(model: ContextModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the model's predictions miss of the integer grid ``q``, and each element's decay
    code, both in coding order (:class:`Fronts`)."""
    place = Fronts((int(q.shape[0]), int(q.shape[1]))).all()[0]
    prediction, code = model.outputs(causal_neighbours(q)[place])
    return q.reshape(-1)[place] - prediction, code


def restore_modelled(model: ContextModel, shape: tuple[int, int], residuals_of: Callable[[np.ndarray], np.ndarray],
                     where: str) -> np.ndarray:
    """The integer grid of ``shape`` whose :func:`modelled_residuals` ``residuals_of`` gives, a
    front at a time: it is handed the front's decay codes and returns its residuals. Raises
    :class:`CorruptRecordError`, naming ``where``, when a latent rebuilds past PREDICTION_LIMIT."""
    plan = Fronts(shape)
    bordered = np.zeros(plan.bordered_size, np.int64)
    q = np.zeros(shape[0] * shape[1], np.int64)
    for place, at, near in plan:
        prediction, code = model.outputs(bordered[near])
        value = prediction + residuals_of(code)
        if np.abs(value).max() > PREDICTION_LIMIT:
            raise CorruptRecordError(f"{where}: a modelled grid rebuilds to more than {PREDICTION_LIMIT} steps")
        bordered[at] = value
        q[place] = value
    return q.reshape(shape)
