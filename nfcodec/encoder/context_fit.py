"""Fitting an I-frame's context model (:mod:`nfcodec.coding.context_model`) to its grids' integers.

The model is fitted after the frame's own fit, to the integers the record stores: Adam on the
bits a Laplace of the model's mean and scale gives every latent, in floats, then rounded to the
model's integer weights. The record codes its grids by the model only where that is shorter
(``IFrame.to_body``), so a poor fit costs encode time, never bytes.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from ..coding.context_model import (
    ACTIVATION_BITS,
    INPUT_LIMIT,
    LAYER_SHAPES,
    MODEL_DECAYS,
    NEIGHBOURS,
    WEIGHT_BITS,
    ContextModel,
    causal_neighbours,
)
from ..field.sums import total

#: Adam's iterations and learning rate of each draw, and the draws: one draw of 600 iterations came
#: out -1.5 % to -13.5 % against the fixed form over five seeds (the calm sample at 352x288), the
#: better of two draws of 1000 -11.4 % to -15.2 % (docs/notes.md#context-model).
ITERATIONS = 1000
LEARNING_RATE = 1e-2
DRAWS = 2
#: Iterations of the fit that goes on from the model once its grids have moved under it (one draw): on
#: the bikes clip's I-frame 100 coded the grids in 10 888 B, 1000 in 10 876 B, a fresh fit of two
#: draws in 11 324 B, the model before 11 008 B (docs/notes.md#modelled-phase).
REFIT_ITERATIONS = 100
#: The most latents a fit reads: past it, a random draw of this many (a 640x360 frame has 307 000;
#: 16 384 coded the bikes clip's I-frame as well as all its 58 000). Below PyTorch's grain of 32 768
#: elements its elementwise exp and log2 run on one thread, as the fit's rounding the same on any
#: thread count needs.
MOST_LATENTS = 1 << 14
#: The fewest latents a model is fitted for. Its 164 bytes are 0.1 bit a latent of a 128x72 frame's
#: 12 300, where the calm sample's I-frame came out 26 B (0.4 %) shorter and the action sample's kept
#: the fixed form; on smaller frames (64x48: 4 100 latents) a fit takes longer than the frame's own.
FEWEST_LATENTS = 1 << 13
#: The Laplace scales (in steps) of decay codes 0 and 31 (:data:`MODEL_DECAYS`): the fit reads a code
#: between them geometrically, as the table spaces them.
LOW_SCALE, HIGH_SCALE = (-1 / math.log(MODEL_DECAYS[k] / 256) for k in (0, -1))


def fit_context_model(grids: list[np.ndarray], seed: int, on_iteration: Callable[[int, int], None] | None = None,
                      iterations: int = ITERATIONS, draws: int = DRAWS, start: ContextModel | None = None) -> ContextModel:
    """The context model fitted to an I-frame's integer ``grids`` (``seed``: its draws): of
    ``draws`` fits of ``iterations`` from fresh weights, the one whose rounded weights give the
    latents read the fewest bits under :func:`_bits`; ``on_iteration`` (iteration, iterations) hears of every
    iteration of all. Given a ``start`` (the model of these grids before they last moved), the
    first draw goes on from its weights, and ``start`` itself is kept where none does better."""
    values = np.concatenate([g.reshape(-1) for g in grids])
    near = np.concatenate([causal_neighbours(g) for g in grids])
    q = torch.from_numpy(values.astype(np.float32))
    x = torch.from_numpy(np.clip(near, -INPUT_LIMIT, INPUT_LIMIT).astype(np.float32))
    generator = torch.Generator().manual_seed(seed)
    if len(q) > MOST_LATENTS:
        drawn = torch.randperm(len(q), generator=generator)[:MOST_LATENTS]
        q, x = q[drawn], x[drawn]
    ones = torch.ones(len(q), 1)
    best: tuple[float, ContextModel] | None = None
    if start is not None:
        with torch.no_grad():
            best = (float(_bits(_as_layers(start), x, q, ones)), start)
    for draw in range(draws):
        done = draw * iterations

        def report(k: int, done: int = done) -> None:
            if on_iteration is not None:
                on_iteration(done + k, draws * iterations)

        model = _fitted(x, q, ones, generator, iterations, report, start if draw == 0 else None)
        with torch.no_grad():
            bits = float(_bits(_as_layers(model), x, q, ones))
        if best is None or bits < best[0]:
            best = (bits, model)
    assert best is not None
    return best[1]


def _fitted(x: torch.Tensor, q: torch.Tensor, ones: torch.Tensor, generator: torch.Generator, iterations: int,
            on_iteration: Callable[[int], None], start: ContextModel | None = None) -> ContextModel:
    """One fit of the model from a fresh draw (or from ``start``), Adam on :func:`_bits`, the
    weights kept within the integer model's ranges; its weights rounded."""
    if start is None:
        layers = [torch.cat([torch.empty(rows, columns).uniform_(-1, 1, generator=generator) / math.sqrt(columns),
                             torch.zeros(rows, 1)], dim=1).requires_grad_() for rows, columns in LAYER_SHAPES]
    else:
        layers = [layer.requires_grad_() for layer in _as_layers(start)]
    optimiser = torch.optim.Adam(layers, lr=LEARNING_RATE)
    for iteration in range(1, iterations + 1):
        optimiser.zero_grad()
        _bits(layers, x, q, ones).backward()
        optimiser.step()
        with torch.no_grad():  # the integer model's ranges: int8 weights, int16 biases
            for layer in layers:
                layer[:, :-1].clamp_(-128 / 2**WEIGHT_BITS, 127 / 2**WEIGHT_BITS)
                layer[:, -1].clamp_(-32768 / 2**ACTIVATION_BITS, 32767 / 2**ACTIVATION_BITS)
        on_iteration(iteration)
    return _rounded(layers)


def grid_bits(model: ContextModel, grids: list[torch.Tensor], first_rows: torch.Tensor | None = None) -> torch.Tensor:
    """Bits of ``grids`` (each H x W, in steps: the integers a record stores, or values on their way
    there) under ``model`` in floats (:func:`_code_bits`), each latent's neighbours read from the grids
    themselves, so that the gradient reaches a latent both as the value coded and as the context of
    the ones after it, as Cool-chic trains its latents under its autoregressive model. Given
    ``first_rows`` (distinct), the first grid's bits are estimated from those rows alone, times
    its rows over theirs: a large frame's fit on a batch of rows (:meth:`~.rate.RatedTensors.cost_on_rows`).

    The model's weights are fixed here, so its layers run on the latents as columns: (out, in)
    times (in, N) took a third of the time of (N, in) times (in, out) (2.6 against 7.7 ms with
    the gradient, 58 000 latents on one thread), and no sum runs over the latents but the last."""
    device = grids[0].device
    rows = [None] * len(grids) if first_rows is None else [first_rows] + [None] * (len(grids) - 1)
    x = torch.cat([_neighbours_of(grid, r) for grid, r in zip(grids, rows)], dim=1).clamp(-INPUT_LIMIT, INPUT_LIMIT)
    for k, layer in enumerate(_as_layers(model)):
        layer = layer.to(device)
        x = torch.addmm(layer[:, -1:], layer[:, :-1], x)
        if k < len(LAYER_SHAPES) - 1:
            x = torch.relu(x)
    values = [(grid if r is None else grid.index_select(0, r)).reshape(-1) for grid, r in zip(grids, rows)]
    if first_rows is None:
        return _code_bits(x[0], x[1], torch.cat(values))
    first = len(values[0])
    share = grids[0].shape[0] / len(first_rows)
    return _code_bits(x[0, :first], x[1, :first], values[0]) * share + \
        _code_bits(x[0, first:], x[1, first:], torch.cat(values[1:]))


def _neighbours_of(grid: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Each element's causal neighbours (:data:`NEIGHBOURS` order, 0 outside the grid) as the
    columns of a (6, H W) tensor of slices of the bordered grid: the differentiable form of
    :func:`~nfcodec.coding.context_model.causal_neighbours`; of rows ``rows`` alone, when given."""
    height, width = grid.shape
    bordered = torch.nn.functional.pad(grid, (2, 2, 2, 0))
    if rows is None:
        return torch.stack([bordered[2 + dy:2 + dy + height, 2 + dx:2 + dx + width].reshape(-1)
                            for dy, dx in NEIGHBOURS])
    return torch.stack([bordered.index_select(0, rows + 2 + dy)[:, 2 + dx:2 + dx + width].reshape(-1)
                        for dy, dx in NEIGHBOURS])


def _as_layers(model: ContextModel) -> list[torch.Tensor]:
    """The float layers (out, in + 1) whose rounding ``model`` is."""
    return [torch.cat([torch.from_numpy(w / 2**WEIGHT_BITS), torch.from_numpy(b / 2**ACTIVATION_BITS)[:, None]],
                      dim=1).float() for w, b in zip(model.weights, model.biases)]


def _bits(layers: list[torch.Tensor], x: torch.Tensor, q: torch.Tensor, ones: torch.Tensor) -> torch.Tensor:
    """Bits of ``q`` under the float model (:func:`_code_bits`). Each layer is (out, in + 1), its bias
    last, read through a column of ``ones``: its gradient is then a matrix product, which
    rounds the same on any thread count, as the sum of the bits does."""
    a = x
    for k, layer in enumerate(layers):
        a = torch.cat([a, ones], dim=1) @ layer.T
        if k < len(layers) - 1:
            a = torch.relu(a)
    return _code_bits(a[:, 0], a[:, 1], q)


def _code_bits(mean: torch.Tensor, code: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Bits of ``q`` under the model's outputs ``mean`` (in steps) and ``code`` (of the decays) in floats:
    a two-sided geometric about the coder's centre (the mean in half steps), its scale from the
    code between :data:`LOW_SCALE` and :data:`HIGH_SCALE`, summed in an order of its own
    (:func:`~nfcodec.field.sums.total`)."""
    codes = len(MODEL_DECAYS)
    code = code.clamp(0, codes - 1)
    centre = mean + (torch.round(2 * mean) / 2 - mean).detach()  # the coder's centre, its gradient the mean's
    low, high = math.log(LOW_SCALE), math.log(HIGH_SCALE)
    scale = torch.exp(low + code * (high - low) / (codes - 1))
    decay = torch.exp(-1 / scale)
    split = (torch.round(2 * mean) % 2).detach()  # centred half a step off the integers
    norm = torch.where(split > 0, (1 - decay) / (2 * decay.sqrt()), (1 - decay) / (1 + decay))
    return -total(torch.log2(norm) - (q - centre).abs() / (scale * math.log(2)))  # in logs: far misses keep a gradient


def _rounded(layers: list[torch.Tensor]) -> ContextModel:
    """The float model's weights and biases rounded to the integer model's grids."""
    weights = tuple(np.clip(np.rint(w.detach()[:, :-1].numpy() * 2**WEIGHT_BITS), -128, 127).astype(np.int64)
                    for w in layers)
    biases = tuple(np.clip(np.rint(w.detach()[:, -1].numpy() * 2**ACTIVATION_BITS), -32768, 32767).astype(np.int64)
                   for w in layers)
    return ContextModel(weights, biases)
