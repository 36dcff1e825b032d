"""The compiled kernels (the squared error, a P-frame's warp) against torch's operators, and their fallback."""

from __future__ import annotations

import pytest
import torch

from nfcodec.field import Blend, LatentPixels, LoRA, available_cpus, fused, init_lora, squared_error
from nfcodec.field.latent import _motion_readers, _read_layout, warp
from nfcodec.format import LatentArchitecture

needs_kernel = pytest.mark.skipif(not fused.kernel_available(), reason="no C compiler built the fused kernel here")


def error_and_gradients(pixels: LatentPixels, matrices: list[torch.Tensor], rows: torch.Tensor, wanted: torch.Tensor,
                        torch_only: bool) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The squared error of ``rows`` and its gradients in ``matrices``, fused or by torch's operators alone."""
    leaves = [m.detach().clone().requires_grad_() for m in matrices]
    value = (squared_error(pixels.colours(leaves, rows), wanted) if torch_only
             else pixels.squared_error(leaves, rows, wanted))
    return value.detach(), list(torch.autograd.grad(value, leaves))


def random_case(architecture: LatentArchitecture, width: int, height: int, row_count: int, seed: int):
    """Random grids and layers of ``architecture`` at ``width`` x ``height``, a batch of rows and colours to want."""
    generator = torch.Generator().manual_seed(seed)
    pixels = LatentPixels(architecture, width, height, torch.device("cpu"))
    matrices = [torch.randn(m.shape, generator=generator) * 0.4 for m in pixels.fresh(generator)]
    rows = pixels.sample(row_count * width, generator)
    wanted = torch.rand(3, len(rows), generator=generator)
    return pixels, matrices, rows, wanted


@needs_kernel
@pytest.mark.parametrize(("levels", "hidden", "layers", "width", "height"), [
    (7, 16, 2, 640, 360),   # every coarse level read by phases
    (7, 16, 2, 352, 288),   # level 6 (6 samples for 352 pixels) by taps
    (4, 8, 1, 100, 30),     # tiles cut short at each row's end; levels 2 and 3 by taps
    (3, 24, 3, 130, 17),    # odd sizes everywhere
    (1, 16, 2, 64, 8),      # grid 0 alone
    (8, 8, 2, 128, 2),      # a factor of 64 by phases, of 128 by taps
    (8, 16, 2, 1, 40),      # a frame one pixel wide
    (8, 16, 2, 200, 1),     # and one pixel high
    (3, 4, 64, 70, 4),      # the most hidden layers a stream may have
    (3, 4, 0, 70, 4),       # and the fewest
])
def test_the_kernel_gives_torch_s_error_and_gradients(levels, hidden, layers, width, height):
    architecture = LatentArchitecture(levels=levels, hidden_width=hidden, hidden_layers=layers)
    pixels, matrices, rows, wanted = random_case(architecture, width, height, max(1, height // 3), seed=levels)
    expected, expected_grads = error_and_gradients(pixels, matrices, rows, wanted, torch_only=True)
    value, grads = error_and_gradients(pixels, matrices, rows, wanted, torch_only=False)
    assert torch.allclose(value, expected, rtol=1e-5)
    for got, want in zip(grads, expected_grads):
        assert got.shape == want.shape
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-5 * float(want.abs().max()))
    assert not torch.equal(grads[-1], expected_grads[-1]), "the kernel should round differently: did it run?"
    again, grads_again = error_and_gradients(pixels, matrices, rows, wanted, torch_only=False)
    assert torch.equal(value, again) and all(torch.equal(a, b) for a, b in zip(grads, grads_again))


def test_a_level_is_read_by_phases_only_where_its_factor_divides_the_width():
    shapes = tuple(LatentArchitecture(levels=7, hidden_width=16, hidden_layers=2).grid_shapes(352, 288))
    assert _read_layout(shapes, 352, 288).factors == (2, 4, 8, 16, 32, 0)
    layout = _read_layout(shapes, 352, 288)
    assert torch.allclose(layout.coefs[:5].sum(dim=1), torch.ones(5, 64))  # each phase's weights sum to 1


def test_without_the_kernel_the_fits_use_torch(monkeypatch):
    monkeypatch.setenv(fused.SWITCH, "0")
    assert not fused.kernel_available()
    architecture = LatentArchitecture(levels=3, hidden_width=8, hidden_layers=1)
    pixels, matrices, rows, wanted = random_case(architecture, 96, 20, 5, seed=1)
    value, grads = error_and_gradients(pixels, matrices, rows, wanted, torch_only=False)
    expected, expected_grads = error_and_gradients(pixels, matrices, rows, wanted, torch_only=True)
    assert torch.equal(value, expected) and all(torch.equal(a, b) for a, b in zip(grads, expected_grads))


@needs_kernel
def test_a_nan_in_the_field_makes_the_error_nan_as_under_torch():
    architecture = LatentArchitecture(levels=4, hidden_width=8, hidden_layers=2)
    pixels, matrices, rows, wanted = random_case(architecture, 96, 20, 5, seed=2)
    row = int(pixels.image_rows(rows)[0])
    for poisoned, place in ((0, (row, 3)), (1, (row // 2, 5)), (architecture.levels, (0, -1))):
        broken = [m.clone() for m in matrices]
        broken[poisoned][place] = float("nan")
        assert torch.isnan(error_and_gradients(pixels, broken, rows, wanted, torch_only=True)[0])
        assert torch.isnan(error_and_gradients(pixels, broken, rows, wanted, torch_only=False)[0])


def test_a_compiler_that_fails_leaves_the_kernel_unbuilt_and_says_so(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", "false")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    fused._library.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="fused.c did not build .*false"):
            assert not fused.kernel_available()
        assert not any(tmp_path.rglob("*.so"))
        monkeypatch.setenv("CC", "no-such-compiler")  # no compiler at all: quietly torch's operators
        fused._library.cache_clear()
        assert not fused.kernel_available()
    finally:
        fused._library.cache_clear()


@needs_kernel
def test_a_compiler_given_with_arguments_builds_the_kernel(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", "cc -DNFCODEC_TEST_FLAG=1")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    fused._library.cache_clear()
    try:
        assert fused.kernel_available()
        assert sorted(p.name.split("-")[0] for p in tmp_path.rglob("*.so")) == ["fused", "warp"]
    finally:
        fused._library.cache_clear()


def random_motion(architecture: LatentArchitecture, width: int, height: int, pixels: float, seed: int) -> torch.Tensor:
    """A motion grid of the architecture's shape at ``width`` x ``height``, displacements of about ``pixels`` pixels."""
    shape = architecture.motion_shape(width, height)
    assert shape is not None
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(2 * shape[0], shape[1], generator=generator) * pixels).requires_grad_()


def warped_both_ways(architecture: LatentArchitecture, width: int, height: int, pixels: float, seed: int):
    """The grids of a random case moved by a random motion at a batch's rows: by latent.warp and by
    the kernel, flattened, and their gradients in the motion of a random weighting of the samples."""
    case_pixels, matrices, rows, _ = random_case(architecture, width, height, max(1, height // 3), seed)
    grids = matrices[:architecture.levels]
    motion = random_motion(architecture, width, height, pixels, seed)
    image_rows = case_pixels.image_rows(rows)
    by_torch = torch.cat([g.reshape(-1) for g in warp(grids, motion, width, height, image_rows)])
    shapes = tuple(tuple(g.shape) for g in grids)
    by_kernel = fused.moved_samples(grids, motion, _motion_readers(shapes, motion.shape[0] // 2, motion.shape[1]),
                                    width, height, image_rows)
    weights = torch.randn(by_torch.shape, generator=torch.Generator().manual_seed(seed))
    gradients = [torch.autograd.grad((values * weights).sum(), [motion])[0] for values in (by_torch, by_kernel)]
    return by_torch.detach(), by_kernel.detach(), gradients


@needs_kernel
@pytest.mark.parametrize(("levels", "width", "height", "pixels"), [
    (7, 640, 360, 3.0),     # the default field at 640x360: motion of 46 x 40
    (7, 352, 288, 40.0),    # positions far past every edge, clamped
    (4, 100, 30, 0.3),      # rows cut short of a vector, sub-pixel motion
    (3, 13, 7, 5.0),        # a motion grid narrower than its 4 taps
    (1, 64, 8, 2.0),        # grid 0 alone
    (8, 200, 1, 1.0),       # a frame one pixel high
])
def test_the_warp_kernel_moves_the_grids_as_the_warp_does(levels, width, height, pixels):
    architecture = LatentArchitecture(levels=levels, hidden_width=8, hidden_layers=1, motion_block=4)
    by_torch, by_kernel, (torch_gradient, kernel_gradient) = warped_both_ways(architecture, width, height, pixels, levels)
    assert by_kernel.shape == by_torch.shape
    assert torch.allclose(by_kernel, by_torch, atol=2e-5 * float(by_torch.abs().max()))
    assert torch.allclose(kernel_gradient, torch_gradient, atol=1e-4 * float(torch_gradient.abs().max()))
    assert float(torch_gradient.abs().max()) > 0
    _, again, (_, gradient_again) = warped_both_ways(architecture, width, height, pixels, levels)
    assert torch.equal(by_kernel, again) and torch.equal(kernel_gradient, gradient_again)


@needs_kernel
def test_a_nan_in_the_motion_makes_its_samples_nan_and_reads_nothing_outside_the_grids():
    architecture = LatentArchitecture(levels=3, hidden_width=8, hidden_layers=1, motion_block=4)
    pixels, matrices, rows, _ = random_case(architecture, 40, 24, 4, seed=5)
    grids = matrices[:3]
    motion = random_motion(architecture, 40, 24, 1.0, seed=5).detach()
    motion[0, 0] = float("nan")
    motion[-1, -1] = float("inf")
    shapes = tuple(tuple(g.shape) for g in grids)
    values = fused.moved_samples(grids, motion, _motion_readers(shapes, motion.shape[0] // 2, motion.shape[1]), 40, 24,
                                 pixels.image_rows(rows))
    assert torch.isnan(values).any() and torch.isfinite(values).any()


def p_frame_case(width: int, height: int, rank: int, seed: int):
    """The default field's pixels at ``width`` x ``height``, random reference matrices, LoRA factors of
    ``rank`` (B non-zero), a motion grid, a batch of whole rows and colours to want."""
    architecture = LatentArchitecture(levels=7, hidden_width=16, hidden_layers=2, motion_block=16)
    pixels, matrices, rows, wanted = random_case(architecture, width, height, height // 3, seed)
    generator = torch.Generator().manual_seed(seed)
    lora = init_lora(matrices, rank, generator)
    lora = LoRA(lora.lora_A, [(torch.randn(b.shape, generator=generator) * 0.05).requires_grad_() for b in lora.lora_B],
                rank)
    return pixels, matrices, lora, random_motion(architecture, width, height, 2.0, seed), rows, wanted


def p_frame_error(pixels: LatentPixels, matrices, lora: LoRA, motion, rows, wanted, torch_only: bool, threads: int = 1):
    """A P-frame fit's squared error of ``rows`` and its gradients in the motion and the factors,
    by the kernels or by torch's operators alone, on ``threads`` threads."""
    trained = ([] if motion is None else [motion]) + lora.parameters()
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        value = (squared_error(pixels.adapted(matrices, lora, rows, motion), wanted) if torch_only
                 else pixels.adapted_squared_error(matrices, lora, rows, wanted, motion))
        return value.detach(), list(torch.autograd.grad(value, trained))
    finally:
        torch.set_num_threads(before)


@needs_kernel
@pytest.mark.parametrize(("rank", "moving"), [(1, True), (4, True), (0, True), (2, False)])
def test_a_p_frame_s_error_by_the_kernels_is_torch_s_and_the_same_on_one_thread_and_two(rank, moving):
    pixels, matrices, lora, motion, rows, wanted = p_frame_case(320, 180, rank, seed=rank)
    motion = motion if moving else None
    expected, expected_grads = p_frame_error(pixels, matrices, lora, motion, rows, wanted, torch_only=True)
    value, grads = p_frame_error(pixels, matrices, lora, motion, rows, wanted, torch_only=False)
    assert torch.allclose(value, expected, rtol=1e-5)
    for got, want in zip(grads, expected_grads):
        assert got.shape == want.shape
        assert torch.allclose(got, want, rtol=1e-3, atol=1e-4 * float(want.abs().amax()) if want.numel() else 0.0)
    if available_cpus() >= 2:
        on_two = p_frame_error(pixels, matrices, lora, motion, rows, wanted, torch_only=False, threads=2)
        assert torch.equal(value, on_two[0]) and all(torch.equal(a, b) for a, b in zip(grads, on_two[1]))


@needs_kernel
def test_a_b_frame_s_error_by_the_kernels_is_torch_s_each_reference_moved_by_its_own_grid():
    """Version 14: the fit of a B-frame trains its two motion grids through the warps of its two references."""
    pixels, before, lora, first, rows, wanted = p_frame_case(320, 180, 1, seed=7)
    _, after, _, second, _, _ = p_frame_case(320, 180, 1, seed=8)
    reference = Blend(before, after, 1, 2)
    motion = torch.cat([first, second]).detach().requires_grad_()
    expected, expected_grads = p_frame_error(pixels, reference, lora, motion, rows, wanted, torch_only=True)
    value, grads = p_frame_error(pixels, reference, lora, motion, rows, wanted, torch_only=False)
    assert torch.allclose(value, expected, rtol=1e-5)
    for got, want in zip(grads, expected_grads):
        assert torch.allclose(got, want, rtol=1e-3, atol=1e-4 * float(want.abs().amax()))
    half = len(motion) // 2
    assert float(grads[0][:half].abs().max()) > 0 and float(grads[0][half:].abs().max()) > 0
    with torch.no_grad():  # not format 13's blend moved by the first grid
        each = pixels.adapted(reference, lora, rows, motion)
        once = pixels.adapted(reference.matrices, lora, rows, first)
    assert float((each - once).abs().max()) > 0.05


@needs_kernel
def test_the_kernel_reads_grid_0_at_the_rows_picked_as_at_those_rows_of_the_whole():
    architecture = LatentArchitecture(levels=4, hidden_width=8, hidden_layers=1)
    pixels, matrices, rows, wanted = random_case(architecture, 96, 20, 5, seed=4)
    image_rows = pixels.image_rows(rows)
    grids, layers = matrices[:4], matrices[4:]
    layout = _read_layout(tuple(tuple(g.shape) for g in grids), 96, 20)
    whole = fused.fused_squared_error(grids, layers, image_rows, wanted, layout)
    picked = fused.fused_squared_error([grids[0][image_rows]] + grids[1:], layers, image_rows, wanted, layout,
                                       finest_picked=True)
    in_parts = fused.fused_squared_error(grids, layers, image_rows, wanted, layout, parts=3)
    assert torch.equal(whole, picked)
    assert torch.allclose(whole, in_parts, rtol=1e-6)


@needs_kernel
def test_the_warp_kernel_refuses_arguments_that_do_not_fit_together():
    architecture = LatentArchitecture(levels=3, hidden_width=8, hidden_layers=1, motion_block=4)
    _, matrices, _, _ = random_case(architecture, 40, 24, 4, seed=6)
    grids = matrices[:3]
    motion = random_motion(architecture, 40, 24, 1.0, seed=6)
    readers = _motion_readers(tuple(tuple(g.shape) for g in grids), motion.shape[0] // 2, motion.shape[1])
    for rows, width in ((torch.tensor([3, 24]), 40), (torch.tensor([-1]), 40), (torch.tensor([3]), 39)):
        with pytest.raises(ValueError, match="moved_samples"):
            fused.moved_samples(grids, motion, readers, width, 24, rows)
    rows = torch.tensor([3])
    other = _motion_readers(tuple(tuple(g.shape) for g in grids), motion.shape[0] // 2 + 1, motion.shape[1] + 1)
    for bad_motion, bad_readers in ((torch.zeros(0, motion.shape[1]), readers), (motion, other),
                                    (motion[:, :-1], readers), (motion[1:], readers)):
        with pytest.raises(ValueError, match="moved_samples"):
            fused.moved_samples(grids, bad_motion, bad_readers, 40, 24, rows)
    with pytest.raises(ValueError, match="gradient reaches the motion only"):
        fused.moved_samples([g.clone().requires_grad_() for g in grids], motion, readers, 40, 24, rows)
    with torch.no_grad():
        fused.moved_samples([g.clone().requires_grad_() for g in grids], motion, readers, 40, 24, rows)
