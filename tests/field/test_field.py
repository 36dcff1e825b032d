"""The fields: coordinates, frequency encoding, latent grids, the MLP and LoRA maths."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pytest
import torch

from nfcodec.errors import NonFiniteWeightsError, SettingsError
from nfcodec.field import (
    FrequencyKind,
    LatentField,
    LoRA,
    NeuralField,
    adapted_mlp,
    encodings,
    field_of,
    frame_extent,
    frame_pixels,
    frequency_encoding,
    init_lora,
    init_weights,
    kind_named,
    kind_of,
    kinds,
    latent_features,
    merge,
    mlp,
    pixel_grid,
    register,
    reproducible_threads,
    to_uint8,
    warp,
)
from nfcodec.field.latent import cubic_weights, render_taps
from nfcodec.format import Architecture, LatentArchitecture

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


def test_delta_weight_is_B_A_over_r():
    a = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    b = torch.tensor([[1.0, 1.0], [2.0, 2.0]])
    lora = LoRA([a, a[:1]], [b, b[:, :1]], 2)
    torch.testing.assert_close(lora.delta_weight(0), torch.tensor([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]))
    # a matrix whose factors have a smaller rank (a coarse latent grid) divides by its own rank
    torch.testing.assert_close(lora.delta_weight(1), torch.tensor([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]))


def test_adapted_mlp_equals_the_mlp_of_merged_weights():
    weights = _weights()
    g = torch.Generator().manual_seed(1)
    lora = LoRA([torch.randn(4, i, generator=g) for _, i in ARCH.layer_shapes()],
                [torch.randn(o, 4, generator=g) for o, _ in ARCH.layer_shapes()], 4)
    features = frequency_encoding(pixel_grid(5, 3), ARCH.frequencies)
    torch.testing.assert_close(adapted_mlp(weights, lora, features), mlp(merge(weights, lora), features))


def test_merge_adds_each_update_as_the_spec_forms_it():
    """B @ A, divided by r when r > 1, then added: bit for bit for factors quantised as a stream's
    are (small integers times a power of two), also where rank 1 takes one fused step; for any
    factors within an ulp of the terms."""
    weights = _weights()
    g = torch.Generator().manual_seed(4)

    def draw(rows: int, columns: int, quantised: bool) -> torch.Tensor:
        values = torch.randn(rows, columns, generator=g)
        return torch.round(values * 16) / 16 if quantised else values

    for rank, quantised in ((0, True), (1, True), (2, True), (1, False)):
        lora = LoRA([draw(rank, i, quantised) for _, i in ARCH.layer_shapes()],
                    [draw(o, rank, quantised) for o, _ in ARCH.layer_shapes()], rank)
        for w, a, b, got in zip(weights, lora.lora_A, lora.lora_B, merge(weights, lora)):
            want = w + (b @ a if rank <= 1 else (b @ a) / rank)
            if quantised:
                assert torch.equal(got, want)
            else:
                torch.testing.assert_close(got, want, rtol=0, atol=2 ** -23 * float((w.abs() + (b @ a).abs()).max()))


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
    import nfcodec.field.frequency as frequency

    field = NeuralField(ARCH, _weights(), frame_extent(40, 30))
    cached = field.render(40, 30)
    monkeypatch.setattr(frequency, "CACHED_PIXELS", 0)
    monkeypatch.setattr(frequency, "RENDER_TILE", 100)
    assert (field.render(40, 30) == cached).all()


def test_the_training_rate_estimates_the_coders_bits():
    """The rate term and the coder agree on what a tensor costs: within 8 % from a Laplace scale of one
    step up, and within 20 % below, where the coder's geometric prior has more mass at zero."""
    import numpy as np

    from nfcodec.coding import entropy
    from nfcodec.encoder.rate import Rate

    rng = np.random.default_rng(3)
    for scale in (0.3, 1.0, 4.0, 20.0):
        x = rng.laplace(0, scale, 20000).astype(np.float32)
        q = np.rint(x).astype(np.int64)
        prior = entropy.fit_prior(q, 0)
        coded = 8 * len(entropy.encode([q], [prior]))
        estimate = float(Rate((1.0,), 1.0).cost([torch.from_numpy(x)]))
        assert estimate == pytest.approx(coded, rel=0.08 if scale >= 1 else 0.2), scale


def test_rounding_in_training_is_what_the_stream_stores():
    import numpy as np

    from nfcodec.coding import step_size
    from nfcodec.encoder.rate import rounded

    step = float(step_size(25))
    x = (torch.randn(64, 33) * 0.1).requires_grad_()
    with torch.no_grad():
        x[0, :4] = torch.tensor([0.5, 1.5, 2.5, -0.5]) * step  # ties round to even, as numpy's rint does
    stored = np.rint(x.detach().numpy() / step_size(25)).astype(np.float32) * step_size(25)
    view = rounded(x, step)
    assert torch.equal(view.detach(), torch.from_numpy(stored))
    view.sum().backward()
    assert torch.equal(x.grad, torch.ones_like(x))  # straight through


# -- the latent-grid field ----------------------------------------------------------------

LATENT = LatentArchitecture(levels=4, hidden_width=8, hidden_layers=1)


def _latent(width: int, height: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=g) for shape in LATENT.matrix_shapes(width, height)]


def test_latent_grids_halve_per_level_and_cap_the_factor_ranks():
    assert LATENT.grid_shapes(37, 10) == [(10, 37), (5, 19), (3, 10), (2, 5)]
    assert LATENT.layer_shapes() == [(8, 5), (3, 9)]
    a_shapes = LATENT.factor_shapes(4, 37, 10)[:6]
    assert a_shapes == [(4, 37), (4, 19), (3, 10), (2, 5), (4, 5), (3, 9)]  # min(rank, rows, columns)


def test_a_latent_field_reads_grid_0_exactly_at_its_own_size_and_queries_like_it_renders():
    matrices = _latent(12, 7)
    features = latent_features(matrices[:4], 12, 7)
    assert torch.equal(features[:, 0], matrices[0].reshape(-1))
    field = LatentField(LATENT, matrices, frame_extent(12, 7))
    for w, h in [(12, 7), (25, 13), (5, 3)]:
        colours = field.query(pixel_grid(w, h, frame_extent(12, 7)))
        rendered = mlp(matrices[4:], latent_features(matrices[:4], w, h))
        torch.testing.assert_close(colours, rendered, atol=1e-5, rtol=1e-5)


def test_grid_0_renders_at_other_sizes_as_bicubic_resizing_does_and_coarser_grids_with_keys_kernel():
    """Between its samples grid 0 is read with a = -3/4, PyTorch's (and OpenCV's) bicubic: pixel
    centres, clamped edges. Grid 1 keeps a = -1/2, which that resize does not give."""
    matrices = _latent(12, 7)
    for w, h in [(24, 14), (25, 13), (5, 3)]:
        features = latent_features(matrices[:4], w, h)
        for level, same in ((0, True), (1, False)):
            resized = torch.nn.functional.interpolate(matrices[level][None, None], size=(h, w), mode="bicubic",
                                                      align_corners=False)[0, 0].reshape(-1)
            assert torch.allclose(features[:, level], resized, atol=1e-5) == same, (level, w, h)


def test_bicubic_reads_reproduce_a_linear_ramp_away_from_the_edges():
    """Keys' kernel reproduces polynomials up to degree 2: a ramp reads as the ramp at any point."""
    rows, cols = 6, 10
    ramp = (torch.arange(cols, dtype=torch.float32)[None, :] * 0.5 + torch.arange(rows)[:, None] * 0.25)
    index, weights = render_taps(40, cols, torch.device("cpu"))
    u = ((2 * torch.arange(40, dtype=torch.float64) + 1) * cols - 40) / 80
    read = (ramp[0][index] * weights).sum(dim=1)
    inner = (u >= 1) & (u <= cols - 2)
    torch.testing.assert_close(read[inner], (0.5 * u[inner]).float(), atol=1e-5, rtol=0)
    torch.testing.assert_close(cubic_weights(torch.tensor([0.0, 0.25, 0.5])).sum(dim=0), torch.ones(3))


def test_latent_pixels_train_through_the_same_lora_maths():
    pixels = frame_pixels(LATENT, 12, 7, frame_extent(12, 7), torch.device("cpu"))
    matrices = _latent(12, 7)
    ranks = [a for a, _ in LATENT.factor_shapes(2, 12, 7)[:6]]
    lora = init_lora(matrices, 2, torch.Generator().manual_seed(1), ranks)
    assert [tuple(a.shape) for a in lora.lora_A] == LATENT.factor_shapes(2, 12, 7)[:6]
    with torch.no_grad():
        for b in lora.lora_B:
            b.normal_()
    torch.testing.assert_close(pixels.adapted(matrices, lora), pixels.colours(merge(matrices, lora)))


def _grids(width: int, height: int, levels: int, seed: int = 0) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=generator)
            for shape in LatentArchitecture(levels, 4, 1).grid_shapes(width, height)]


def test_zero_motion_leaves_every_grid_exactly_as_it_was():
    grids = _grids(40, 24, 4)
    moved = warp(grids, torch.zeros(2 * 3, 5), 40, 24)
    assert all(torch.equal(m, g) for m, g in zip(moved, grids))


def test_a_field_of_one_level_warps_as_a_batch_of_its_rows_and_whole():
    """With grid 0 alone there is no coarser level to read the motion at: zero motion gives it
    back, and a whole-pixel motion shifts it, on a batch of its rows as on every row."""
    grids = _grids(40, 24, 1)
    assert torch.equal(warp(grids, torch.zeros(2 * 6, 10), 40, 24)[0], grids[0])
    motion = torch.cat([torch.zeros(6, 10), torch.full((6, 10), 4.0)])
    whole = warp(grids, motion, 40, 24)[0]
    assert torch.equal(whole[:, :-4], grids[0][:, 4:])
    rows = torch.tensor([1, 5, 6, 20])
    assert torch.equal(warp(grids, motion, 40, 24, rows)[0], whole[rows])


def test_a_whole_pixel_motion_shifts_each_level_by_its_own_samples():
    """dx = 4 pixels everywhere: level 0 reads 4 samples to the right, level 1 two, level 2 one
    (the last columns repeat the edge); dy = -4 likewise rows up."""
    grids = _grids(32, 16, 3)
    motion = torch.cat([torch.full((2, 4), -4.0), torch.full((2, 4), 4.0)])
    moved = warp(grids, motion, 32, 16)
    for level, (grid, got) in enumerate(zip(grids, moved)):
        dx, dy = 4 >> level, -(4 >> level)
        rows = torch.arange(grid.shape[0]).add(dy).clamp(0, grid.shape[0] - 1)
        columns = torch.arange(grid.shape[1]).add(dx).clamp(0, grid.shape[1] - 1)
        torch.testing.assert_close(got, grid[rows][:, columns], rtol=0, atol=1e-6)


def test_the_warp_is_the_spec_s_warp():
    from nfcodec.testing import spec_warp

    grids = _grids(36, 20, 3, seed=1)
    motion = torch.randn(2 * 3, 5, generator=torch.Generator().manual_seed(2)) * 3
    for grid, got in zip(grids, warp(grids, motion, 36, 20)):
        np.testing.assert_allclose(got.numpy(), spec_warp(grid.numpy(), motion.numpy(), 36, 20), rtol=0, atol=1e-5)


def test_a_fit_through_the_warp_has_the_same_gradient_every_run():
    """Level 0 of 256 x 144 reads 2^19 samples, far past the 2^15 terms from which indexing by a
    tensor would add its gradient with atomics, in an order that changes from run to run."""
    grids = _grids(256, 144, 5)
    motion = (torch.randn(2 * 18, 32, generator=torch.Generator().manual_seed(3)) * 2).requires_grad_()
    gradients = []
    with reproducible_threads():
        for _ in range(3):
            loss = sum((m ** 2).sum() for m in warp(grids, motion, 256, 144))
            gradients.append(torch.autograd.grad(loss, [motion])[0])
    assert all(torch.equal(gradients[0], other) for other in gradients[1:])


def test_the_warps_gradient_in_the_motion_is_its_slope():
    """The written-out gradient of the warp in its motion against central differences along random
    directions; the grids it moves take none (a fit's reference), and asking for theirs is refused."""
    grids = _grids(48, 32, 4)
    generator = torch.Generator().manual_seed(5)
    probes = [torch.randn(g.shape, generator=generator) for g in grids]
    motion = torch.randn(2 * 8, 12, generator=generator, dtype=torch.float64).float() * 1.5

    def loss(m: torch.Tensor) -> torch.Tensor:
        return sum((moved * probe).double().sum() for moved, probe in zip(warp(grids, m, 48, 32), probes))

    trained = motion.clone().requires_grad_()
    (gradient,) = torch.autograd.grad(loss(trained), [trained])
    for _ in range(4):
        direction = torch.randn(motion.shape, generator=generator)
        step = 1e-2
        slope = (loss(motion + step * direction) - loss(motion - step * direction)).item() / (2 * step)
        assert (gradient * direction).sum().item() == pytest.approx(slope, rel=2e-2, abs=1e-3)
    with pytest.raises(ValueError, match="motion only"):
        warp([g.clone().requires_grad_() for g in grids], trained, 48, 32)


def test_a_batch_of_rows_moves_only_its_rows_of_grid_0_and_sees_what_the_whole_warp_gives():
    """On a batch, the fit's warp moves grid 0 at the batch's rows only: the same colours and the
    same gradients, bit for bit, as moving every sample and picking the rows after."""
    from nfcodec.field import init_lora
    from nfcodec.field.latent import LatentPixels, moved

    architecture = LatentArchitecture(levels=4, hidden_width=8, hidden_layers=1, motion_block=4)
    pixels = LatentPixels(architecture, 48, 32, torch.device("cpu"))
    generator = torch.Generator().manual_seed(2)
    weights = _grids(48, 32, 4, seed=2) + pixels.fresh(generator)[4:]
    lora = init_lora(weights, 2, generator)
    for b in lora.lora_B:
        b.data.normal_(0, 0.1, generator=generator)
    motion = (torch.randn(2 * 8, 12, generator=generator) * 2).requires_grad_()
    rows = pixels.sample(48 * 9, generator)
    found = []
    for colours in (lambda: pixels.adapted(weights, lora, rows, motion),
                    lambda: pixels.colours([w + lora.delta_weight(i) for i, w in
                                            enumerate(moved(weights, motion, 4, 48, 32))], rows)):
        trained = [motion, *lora.parameters()]
        gradients = torch.autograd.grad((colours() ** 2).sum(), trained)
        found.append((colours().detach(), gradients))
    (batch, batch_gradients), (whole, whole_gradients) = found
    assert len(rows) == 48 * 9 and torch.equal(batch, whole)
    assert all(torch.equal(a, b) for a, b in zip(batch_gradients, whole_gradients))


#: An architecture of every registered field kind, by encoding name: a new kind adds one here.
EXAMPLES = {
    "frequency": ARCH,
    "latent": LatentArchitecture(levels=3, hidden_width=8, hidden_layers=1, motion_block=4),
}


def _has_every_capability(architecture, width: int = 12, height: int = 7) -> None:
    """What the decoder, the encoder and the benches ask of a field kind, checked on ``architecture``:
    found by its header's encoding name; fresh matrices of its shapes; rendering the colours the fit
    trains on; a P-frame's motion applied, or refused by a field without motion; a cost per pixel."""
    kind = kind_of(architecture)
    assert type(kind) is kind_named(architecture.to_body()["encoding"]) is kind_named(architecture.encoding)
    assert isinstance(architecture, kind.architecture_type)
    extent, cpu = frame_extent(width, height), torch.device("cpu")
    pixels = frame_pixels(architecture, width, height, extent, cpu)
    generator = torch.Generator().manual_seed(0)
    fresh = pixels.fresh(generator)
    assert [tuple(m.shape) for m in fresh] == kind.matrix_shapes(width, height)
    matrices = [m + torch.randn(m.shape, generator=generator) for m in fresh]
    field = field_of(architecture, matrices, extent)
    colours = pixels.colours(matrices)
    torch.testing.assert_close(field.query(pixel_grid(width, height, extent)), colours, atol=1e-5, rtol=1e-5)
    rendered = field.render_tensor(width, height).reshape(-1, 3).int()
    assert (rendered - to_uint8(colours).int()).abs().max() <= 1
    assert np.array_equal(field.render(width, height), field.render_tensor(width, height).numpy())
    motion = architecture.motion_shape(width, height)
    if motion is None:
        with pytest.raises(SettingsError):
            kind.moved(matrices, torch.zeros(2, 1), width, height)
    else:
        assert all(torch.equal(a, b) for a, b in zip(kind.moved(matrices, torch.zeros(motion), width, height),
                                                     matrices))
    assert kind.inputs() and 0 < kind.render_macs() <= kind.iframe_step_macs()
    assert 0 < kind.pframe_step_macs(1) <= kind.pframe_step_macs(2)


def test_every_registered_field_kind_has_every_capability():
    assert sorted(EXAMPLES) == sorted(encodings())
    for architecture in EXAMPLES.values():
        _has_every_capability(architecture)
    assert [kind_of(a).inputs() for a in EXAMPLES.values()] == ["frequency encoding L=3",
                                                                 "3 latent grids moved by 4x4-pixel motion"]


class _ToyArchitecture(Architecture):
    """The frequency field's shapes under another header encoding name: the smallest new kind."""

    encoding: ClassVar[str] = "toy"


class _ToyKind(FrequencyKind):
    encoding = "toy"
    architecture_type = _ToyArchitecture


def test_a_new_field_kind_is_one_registration_found_by_its_encoding_name(monkeypatch):
    monkeypatch.setattr(kinds, "_KINDS", dict(kinds._KINDS))
    with pytest.raises(SettingsError, match="'toy'"):
        kind_named("toy")
    assert register(_ToyKind) is _ToyKind
    toy = _ToyArchitecture(frequencies=2, hidden_width=4, hidden_layers=1)
    assert kind_named("toy") is _ToyKind and type(kind_of(toy)) is _ToyKind and "toy" in encodings()
    _has_every_capability(toy)
    register(_ToyKind)  # the same kind again changes nothing

    class Impostor(_ToyKind):
        pass

    with pytest.raises(SettingsError, match="already _ToyKind's"):
        register(Impostor)
    with pytest.raises(SettingsError, match="expected a _ToyArchitecture, got Architecture"):
        _ToyKind(ARCH)
