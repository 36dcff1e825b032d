"""The fused kernel's squared error and gradient against torch's operators, and its fallback."""

from __future__ import annotations

import pytest
import torch

from nfcodec.field import LatentPixels, fused, squared_error
from nfcodec.field.latent import _read_layout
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
        assert len(list(tmp_path.rglob("*.so"))) == 1
    finally:
        fused._library.cache_clear()
