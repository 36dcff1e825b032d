"""An I-frame's fit under its grids' context model: the model's bits in floats, read from the grids
themselves, their gradient, the estimate on a batch's rows, and the phase that trains under them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from nfcodec.coding.context_model import INPUT_LIMIT, NEIGHBOURS, causal_neighbours
from nfcodec.encoder.context_fit import _as_layers, _bits, fit_context_model, grid_bits
from nfcodec.encoder.fits import RateSwitch, fit_full
from nfcodec.encoder.presets import PRESETS, Schedule, modelled_iterations
from nfcodec.encoder.rate import Rate
from nfcodec.errors import SettingsError
from nfcodec.field import frame_extent, frame_pixels
from nfcodec.format import LatentArchitecture


def smooth_grids(shapes: list[tuple[int, int]], seed: int) -> list[np.ndarray]:
    """Integer grids of slow waves and noise, as a fitted I-frame's look: a model has something to learn."""
    rng = np.random.default_rng(seed)
    grids = []
    for height, width in shapes:
        i, j = np.mgrid[:height, :width]
        wave = 12 * np.sin(i / 3.0) * np.cos(j / 4.0) + rng.normal(0, 1.5, (height, width))
        grids.append(np.rint(wave).astype(np.int64))
    return grids


SHAPES = [(20, 28), (10, 14)]
GRIDS = smooth_grids(SHAPES, 0)
MODEL = fit_context_model(GRIDS, seed=0, iterations=150, draws=1)


def gathered_bits(grids: list[torch.Tensor]) -> torch.Tensor:
    """The fit's bits (:func:`_bits`) of ``grids``, their neighbours gathered by index from each
    bordered grid: the reference :func:`grid_bits` reads by slices."""
    x, q = [], []
    for grid in grids:
        height, width = grid.shape
        bordered = torch.nn.functional.pad(grid, (2, 2, 2, 0)).reshape(-1)
        i, j = np.divmod(np.arange(height * width), width)
        index = np.stack([(i + 2 + dy) * (width + 4) + j + 2 + dx for dy, dx in NEIGHBOURS], axis=1)
        x.append(bordered[torch.from_numpy(index)])
        q.append(grid.reshape(-1))
    near = torch.cat(x).clamp(-INPUT_LIMIT, INPUT_LIMIT)
    return _bits(_as_layers(MODEL), near, torch.cat(q), near.new_ones(len(near), 1))


def test_the_grids_bits_are_the_fits_bits_of_their_integers():
    values = [torch.from_numpy(g.astype(np.float32)) for g in GRIDS]
    near = torch.from_numpy(np.concatenate([causal_neighbours(g) for g in GRIDS]).astype(np.float32))
    q = torch.cat([v.reshape(-1) for v in values])
    expected = _bits(_as_layers(MODEL), near, q, torch.ones(len(q), 1))
    assert float(grid_bits(MODEL, values)) == pytest.approx(float(expected), rel=1e-5)


def test_the_gradient_reaches_a_latent_as_value_and_as_context():
    found = []
    for by_slices in (True, False):
        values = [torch.from_numpy(g.astype(np.float32)).requires_grad_() for g in GRIDS]
        (grid_bits(MODEL, values) if by_slices else gathered_bits(values)).backward()
        found.append([v.grad for v in values])
    for got, expected in zip(*found):
        assert torch.allclose(got, expected, rtol=1e-4, atol=1e-4)
    alone = [torch.from_numpy(g.astype(np.float32)).requires_grad_() for g in GRIDS]
    near = torch.from_numpy(np.concatenate([causal_neighbours(g) for g in GRIDS]).astype(np.float32))
    q = torch.cat([v.reshape(-1) for v in alone])
    _bits(_as_layers(MODEL), near, q, torch.ones(len(q), 1)).backward()  # the value coded, not the context
    assert not torch.allclose(alone[0].grad, found[0][0], atol=1e-3), "the context's part of the gradient is missing"


def test_the_bits_of_some_rows_estimate_the_first_grids():
    values = [torch.from_numpy(g.astype(np.float32)) for g in GRIDS]
    every = torch.arange(SHAPES[0][0])
    assert float(grid_bits(MODEL, values, every)) == pytest.approx(float(grid_bits(MODEL, values)), rel=1e-5)
    rows = torch.tensor([0, 3, 4, 11, 19])
    full = [torch.from_numpy(g.astype(np.float32)) for g in GRIDS]
    near = torch.from_numpy(causal_neighbours(GRIDS[0]).astype(np.float32)).view(*SHAPES[0], 6)[rows].reshape(-1, 6)
    q = full[0][rows].reshape(-1)
    first = _bits(_as_layers(MODEL), near.clamp(-INPUT_LIMIT, INPUT_LIMIT), q, torch.ones(len(q), 1))
    expected = first * SHAPES[0][0] / len(rows) + grid_bits(MODEL, full[1:])
    assert float(grid_bits(MODEL, values, rows)) == pytest.approx(float(expected), rel=1e-5)


def test_a_rate_under_a_model_counts_its_grids_by_it_and_the_rest_as_before():
    step = 2.0**-5
    layers = torch.linspace(-1, 1, 12)
    flat = torch.cat([torch.from_numpy(g.astype(np.float32)).reshape(-1) * step for g in GRIDS] + [layers])
    shapes = (*SHAPES, (3, 4))
    plain = Rate((step, step, 2.0**-7), per_pixel=0.01, predicted=2)
    modelled = Rate((step, step, 2.0**-7), per_pixel=0.01, predicted=2, model=MODEL)
    rest = Rate((2.0**-7,), per_pixel=0.01).cost([layers])
    grids = [torch.from_numpy(g.astype(np.float32)) for g in GRIDS]
    cost = modelled.of(shapes, flat.device).cost(flat)
    assert float(cost) == pytest.approx(float(0.01 * grid_bits(MODEL, grids) + rest), rel=1e-5)
    assert float(cost) != pytest.approx(float(plain.of(shapes, flat.device).cost(flat)), rel=1e-3)
    on_rows = modelled.of(shapes, flat.device).cost_on_rows(flat, torch.arange(SHAPES[0][0]))
    assert float(on_rows) == pytest.approx(float(cost), rel=1e-5)


def test_the_phase_under_a_model_moves_the_grids_to_what_it_codes_in_fewer_bits():
    """Under a rate that outweighs the distortion, the rounded iterations under the model drive the
    grids' bits under it down, and further than the same iterations under the fixed prediction's
    rate: the model's gradient reaches the latents through the fit's loss."""
    architecture = LatentArchitecture(levels=2, hidden_width=4, hidden_layers=1, motion_block=4)
    width, height = 28, 20
    pixels = frame_pixels(architecture, width, height, frame_extent(width, height), torch.device("cpu"))
    step = 2.0**-5

    def bits(tensors: list[torch.Tensor]) -> float:
        return float(grid_bits(MODEL, [torch.round(t / step) for t in tensors[:2]]))

    found = []
    for model in (MODEL, None):
        generator = torch.Generator().manual_seed(0)
        weights = [torch.from_numpy(g.astype(np.float32) * step) for g in GRIDS] + pixels.fresh(generator)[2:]
        target = torch.rand(width * height, 3, generator=generator)
        rate = Rate((step, step) + (2.0**-7,) * (len(weights) - 2), per_pixel=1.0, predicted=2)
        seen: list[list[torch.Tensor]] = []

        def rate_of(values: list[torch.Tensor], model=model, rate=rate, seen=seen) -> Rate | None:
            seen.append(values)
            return None if model is None else replace(rate, model=model)

        schedule = Schedule(lr=3e-2, max_iterations=10, min_iterations=10, final_lr=1.0, rounded_phase=7.0)
        fitted, taken = fit_full(pixels, target, weights, schedule, generator, rate=rate,
                                 switch=RateSwitch(60, rate_of))
        assert taken == 80 and len(seen) == 1
        found.append(bits(fitted))
        start = bits(seen[0])
    modelled, fixed = found
    assert modelled < 0.9 * start and modelled < 0.9 * fixed, (modelled, fixed, start)


def test_the_default_i_frames_run_three_quarters_of_their_rounded_phase_under_the_model():
    iframe = PRESETS["default"].iframe
    assert modelled_iterations(iframe) == 1500  # of the 2 000 after 2 000
    assert modelled_iterations(iframe.for_pixels(1 << 20)) == 0, "on batches the rounded phase ends where it began"
    with pytest.raises(SettingsError, match="modelled must be a share"):
        Schedule(lr=1e-2, max_iterations=10, modelled=1.5)
