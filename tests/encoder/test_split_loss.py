"""A large batch's loss split into terms made at once: the same loss and gradient as whole, the same bits on any thread count."""

from __future__ import annotations

import threading

import pytest
import torch

from nfcodec.encoder import PRESETS
from nfcodec.encoder.fits import Packed
from nfcodec.encoder.optimise import SPLIT_BY_KERNELS, SPLIT_BY_OPERATORS, SPLIT_PIXELS, Split, loss_function, split_for
from nfcodec.encoder.rate import Rate
from nfcodec.field import available_cpus, frame_extent, frame_pixels, run_concurrently
from nfcodec.field.fused import kernel_available

WIDTH, HEIGHT = 320, 240


def loss_and_gradient(split: Split | None, threads: int, rounding: bool, fused: bool = False
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The default field's I-frame loss at 320x240 on a batch of 2^15 pixels and more, from
    random grids, split by ``split`` (None: not split), on ``threads`` threads; its squared
    errors by the fused kernel with ``fused``."""
    architecture = PRESETS["default"].architecture
    pixels = frame_pixels(architecture, WIDTH, HEIGHT, frame_extent(WIDTH, HEIGHT), torch.device("cpu"))
    generator = torch.Generator().manual_seed(3)
    packed = Packed([torch.randn(m.shape, generator=generator) * 0.05 for m in pixels.fresh(generator)])
    steps = tuple(2.0**-5 if i < architecture.levels else 2.0**-7 for i in range(len(packed.shapes)))
    rated = Rate(steps, 1e-4, architecture.levels).of(packed.shapes, packed.flat.device)
    target = torch.rand(WIDTH * HEIGHT, 3, generator=generator)
    errors = (lambda values, rows, wanted: pixels.squared_error(packed.unpack(values), rows, wanted)) if fused else None
    loss_of = loss_function(lambda r: rated.view(packed.flat, r),
                            lambda values, rows: pixels.colours(packed.unpack(values), rows), target, rated, WIDTH, split,
                            errors=errors)
    rows = pixels.sample(SPLIT_PIXELS + 3 * WIDTH, generator)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        loss, distortion = loss_of(rows, rounding)
        loss.backward()
    finally:
        torch.set_num_threads(before)
    assert packed.flat.grad is not None
    return loss.detach(), distortion, packed.flat.grad


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("rounding", [False, True])
def test_a_split_loss_is_the_whole_one_and_the_same_on_one_thread_and_two(rounding, fused):
    if fused and not kernel_available():
        pytest.skip("no C compiler built the fused kernel here")
    whole = loss_and_gradient(None, 1, rounding)
    parts = split_for(fused)
    split = loss_and_gradient(parts, 1, rounding, fused)
    for together, apart in zip(whole, split):
        assert torch.allclose(together, apart, rtol=1e-4, atol=1e-6)
    assert not torch.equal(whole[2], split[2]), "the split should add in other places: is it split at all?"
    if available_cpus() >= 2:
        on_two = loss_and_gradient(parts, 2, rounding, fused)
        assert all(torch.equal(one, two) for one, two in zip(split, on_two))


def test_a_split_cuts_whole_runs_by_its_shares_and_places_the_rate_term():
    rows = torch.arange(102 * 5)
    assert [len(p) // 5 for p in SPLIT_BY_OPERATORS.parts(rows, 5)] == [34, 34, 34]
    assert [len(p) // 5 for p in SPLIT_BY_OPERATORS.parts(rows[:101 * 5], 5)] == [34, 34, 33]
    assert [len(p) // 5 for p in SPLIT_BY_KERNELS.parts(rows, 5)] == [68, 34]
    assert [len(p) // 5 for p in SPLIT_BY_KERNELS.parts(rows[:2 * 5], 5)] == [2]  # no empty part
    assert torch.equal(torch.cat(SPLIT_BY_KERNELS.parts(rows, 5)), rows)
    assert [len(p) for p in SPLIT_BY_OPERATORS.parts(rows[:507], 5)] == [170, 170, 167]  # a last run cut short
    assert (SPLIT_BY_OPERATORS.rate_at, SPLIT_BY_KERNELS.rate_at) == (0, 1)


def test_concurrent_tasks_run_on_one_thread_each_and_keep_their_order():
    caller, threads = threading.get_ident(), torch.get_num_threads()

    def task(k: int):
        return lambda: (k, threading.get_ident(), torch.get_num_threads())

    ran = run_concurrently([task(k) for k in range(5)], 2)
    assert [k for k, _, _ in ran] == list(range(5))
    assert all(ident != caller and count == 1 for _, ident, count in ran)
    assert torch.get_num_threads() == threads
    assert [ident for _, ident, _ in run_concurrently([task(k) for k in range(2)], 1)] == [caller, caller]

    def fails():
        raise ValueError("a term failed")

    with pytest.raises(ValueError, match="a term failed"):
        run_concurrently([task(0), fails], 2)
