"""The neural field: coordinates, frequency encoding, the MLP and LoRA maths."""

from __future__ import annotations

import math

import pytest
import torch

from nfcodec.errors import NonFiniteWeightsError
from nfcodec.field import (
    LoRA,
    NeuralField,
    adapted_mlp,
    frame_extent,
    frequency_encoding,
    init_lora,
    init_weights,
    merge,
    mlp,
    pixel_grid,
)
from nfcodec.format import Architecture

ARCH = Architecture(frequencies=3, hidden_width=16, hidden_layers=2)


def _weights(seed: int = 0) -> list[torch.Tensor]:
    return init_weights(ARCH, torch.Generator().manual_seed(seed), torch.device("cpu"))


def test_pixel_grid_holds_pixel_centres_in_row_major_order():
    grid = pixel_grid(4, 2)
    assert grid.shape == (8, 2)
    torch.testing.assert_close(grid[0], torch.tensor([-0.75, -0.5]))
    torch.testing.assert_close(grid[3], torch.tensor([0.75, -0.5]))
    torch.testing.assert_close(grid[4], torch.tensor([-0.75, 0.5]))
    assert grid.abs().max() < 1


def test_frame_extent_keeps_pixels_square():
    assert frame_extent(128, 72) == (1.0, 0.5625)
    assert frame_extent(50, 100) == (0.5, 1.0)
    grid = pixel_grid(128, 72, frame_extent(128, 72))
    steps = grid[1] - grid[0], grid[128] - grid[0]
    assert steps[0][0].item() == pytest.approx(steps[1][1].item())


def test_frequency_encoding_layout():
    coords = torch.tensor([[0.3, -0.2]])
    gamma = frequency_encoding(coords, 3)
    assert gamma.shape == (1, 12)
    phases = [0.3, 0.6, 1.2, -0.2, -0.4, -0.8]
    expected = [math.sin(p) for p in phases] + [math.cos(p) for p in phases]
    torch.testing.assert_close(gamma[0], torch.tensor(expected))


def test_init_weights_has_the_architecture_shapes_and_is_seeded():
    weights = _weights()
    assert [tuple(w.shape) for w in weights] == ARCH.layer_shapes()
    assert all(torch.equal(a, b) for a, b in zip(weights, _weights()))
    assert not torch.equal(weights[0], _weights(1)[0])


def test_mlp_applies_bias_column_and_relu():
    w1 = torch.tensor([[1.0, -1.0, 0.5]])  # y = relu(x0 - x1 + 0.5)
    w2 = torch.tensor([[2.0, 1.0]])  # z = 2 y + 1
    out = mlp([w1, w2], torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
    torch.testing.assert_close(out, torch.tensor([[4.0], [1.0]]))


def test_lora_starts_as_no_change_with_scaled_gaussian_A():
    weights = _weights()
    lora = init_lora(weights, 8, torch.Generator().manual_seed(0))
    assert all(torch.count_nonzero(lora.delta_weight(i)) == 0 for i in range(len(weights)))
    assert [tuple(a.shape) for a in lora.lora_A] == [(8, i) for _, i in ARCH.layer_shapes()]
    assert [tuple(b.shape) for b in lora.lora_B] == [(o, 8) for o, _ in ARCH.layer_shapes()]
    big = init_lora([torch.zeros(4, 4097)], 64, torch.Generator().manual_seed(0))
    assert abs(big.lora_A[0].std().item() - 1 / 64) < 1e-3
    assert lora.scaling == 1 / 8


def test_delta_weight_is_B_A_over_r():
    a = torch.tensor([[1.0, 2.0, 3.0]])
    b = torch.tensor([[2.0], [4.0]])
    lora = LoRA([a], [b], 2)
    torch.testing.assert_close(lora.delta_weight(0), torch.tensor([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]))


def test_adapted_mlp_equals_the_mlp_of_merged_weights():
    weights = _weights()
    g = torch.Generator().manual_seed(1)
    lora = LoRA([torch.randn(4, i, generator=g) for _, i in ARCH.layer_shapes()],
                [torch.randn(o, 4, generator=g) for o, _ in ARCH.layer_shapes()], 4)
    features = frequency_encoding(pixel_grid(5, 3), ARCH.frequencies)
    torch.testing.assert_close(adapted_mlp(weights, lora, features), mlp(merge(weights, lora), features))


def test_merge_refuses_non_finite_results():
    weights = _weights()
    lora = init_lora(weights, 2, torch.Generator().manual_seed(0))
    lora.lora_B[1] = torch.full_like(lora.lora_B[1], math.inf)
    with pytest.raises(NonFiniteWeightsError, match="layer 1"):
        merge(weights, lora, "frame 3")


def test_render_clamps_to_0_255_and_rounds_half_to_even():
    weights = _weights()
    weights[-1] = torch.zeros_like(weights[-1])
    weights[-1][:, -1] = torch.tensor([1.7, -0.4, 0.5])  # the output biases: above, below and inside [0, 1]
    field = NeuralField(ARCH, weights)
    image = field.render(7, 5)
    assert image.shape == (5, 7, 3) and image.dtype.name == "uint8"
    assert (image[..., 0] == 255).all() and (image[..., 1] == 0).all()
    assert (image[..., 2] == 128).all()  # 0.5 * 255 = 127.5 rounds half to even
    colours = field.query(torch.tensor([[0.0, 0.0], [0.3, -0.2]]))
    assert torch.allclose(colours, torch.tensor([[1.7, -0.4, 0.5]] * 2))  # query does not clamp


def test_large_renderings_encode_tile_by_tile_to_the_same_pixels(monkeypatch):
    import nfcodec.field.network as network

    field = NeuralField(ARCH, _weights(), frame_extent(40, 30))
    cached = field.render(40, 30)
    monkeypatch.setattr(network, "CACHED_PIXELS", 0)
    monkeypatch.setattr(network, "RENDER_TILE", 100)
    assert (field.render(40, 30) == cached).all()


def test_the_training_rate_estimates_the_coders_bits():
    """The rate term and the coder agree on what a tensor costs: within 8 % from a Laplace scale of one
    step up, and within 20 % below, where the coder's geometric prior has more mass at zero."""
    import numpy as np

    from nfcodec.field.rate import laplace_bits
    from nfcodec.format import entropy

    rng = np.random.default_rng(3)
    for scale in (0.3, 1.0, 4.0, 20.0):
        x = rng.laplace(0, scale, 20000).astype(np.float32)
        q = np.rint(x).astype(np.int64)
        prior = entropy.fit_prior(q, 0)
        coded = 8 * len(entropy.encode([q], [prior]))
        estimate = float(laplace_bits(torch.from_numpy(x), 1.0))
        assert estimate == pytest.approx(coded, rel=0.08 if scale >= 1 else 0.2), scale


def test_rounding_in_training_is_what_the_stream_stores():
    import numpy as np

    from nfcodec.field.rate import rounded
    from nfcodec.format import entropy

    step = float(entropy.step_size(25))
    x = (torch.randn(64, 33) * 0.1).requires_grad_()
    with torch.no_grad():
        x[0, :4] = torch.tensor([0.5, 1.5, 2.5, -0.5]) * step  # ties round to even, as numpy's rint does
    stored = np.rint(x.detach().numpy() / entropy.step_size(25)).astype(np.float32) * entropy.step_size(25)
    view = rounded(x, step)
    assert torch.equal(view.detach(), torch.from_numpy(stored))
    view.sum().backward()
    assert torch.equal(x.grad, torch.ones_like(x))  # straight through
