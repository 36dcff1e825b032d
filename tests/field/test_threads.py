"""Arithmetic that rounds the same on any number of threads: the sums of .sums, and products under reproducible_threads."""

from __future__ import annotations

import pytest
import torch

from nfcodec.field import available_cpus, average, reproducible_threads, total
from nfcodec.field.sums import CHUNK

pytestmark = pytest.mark.skipif(available_cpus() < 2, reason="needs two CPUs for two threads")


def on_threads(threads: int, work, *args):
    """``work(*args)`` run on ``threads`` intra-op threads."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return work(*args)
    finally:
        torch.set_num_threads(before)


def values(count: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(count, generator=torch.Generator().manual_seed(seed)) * 1000


SIZES = (1, CHUNK - 1, CHUNK, CHUNK + 1, 40_000, 196_800, 1_000_003)


def test_pytorchs_own_sum_depends_on_the_thread_count():
    """What the sums here are for: a plain sum past the grain rounds differently on two threads."""
    assert any(on_threads(1, x.sum).item() != on_threads(2, x.sum).item()
               for x in (values(196_800, seed) for seed in range(8)))


@pytest.mark.parametrize("count", SIZES)
def test_total_and_average_are_the_same_on_one_thread_and_two_and_close_to_exact(count):
    for seed in range(4):
        x = values(count, seed)
        for reduce in (total, average):
            assert on_threads(1, reduce, x).item() == on_threads(2, reduce, x).item()
        exact = x.double().sum().item()
        assert total(x).item() == pytest.approx(exact, rel=1e-6)
        assert average(x).item() == pytest.approx(exact / count, rel=1e-6)
    assert total(torch.ones(3, 4)).item() == 12 and total(torch.zeros(0)).item() == 0


def test_products_under_reproducible_threads_are_the_same_on_one_thread_and_two():
    """MKL splits a (7, 16) x (16, 65 600) product between threads so that it rounds differently;
    reproducible_threads runs products on one BLAS thread while the caller's count stays."""
    generator = torch.Generator().manual_seed(0)
    a, b = torch.randn(7, 16, generator=generator), torch.randn(16, 65_600, generator=generator)

    def product() -> tuple[torch.Tensor, int]:
        with reproducible_threads():
            return a @ b, torch.get_num_threads()

    (one, threads_one), (two, threads_two) = on_threads(1, product), on_threads(2, product)
    assert (threads_one, threads_two) == (1, 2) and torch.equal(one, two)
    if torch.backends.mkl.is_available():
        assert not torch.equal(on_threads(1, lambda: a @ b), on_threads(2, lambda: a @ b)), \
            "this BLAS no longer splits the product: find another one that it splits"


@pytest.mark.parametrize("predicted, by_contexts", [(3, False), (0, True)])
def test_the_rate_term_and_its_gradient_are_the_same_on_one_thread_and_two(predicted, by_contexts):
    """An I-frame's grids (2^17 values and more, past PyTorch's grain) and a P-frame's tensors by contexts:
    the rate term sums per bin in value order (sum_by_bin), so neither its value nor its gradient moves."""
    from nfcodec.encoder.rate import Rate

    shapes = ((288, 512), (144, 256), (72, 128), (16, 8), (3, 17))
    rate = Rate((0.01, 0.02, 0.03, 0.01, 0.004), 1e-4, predicted, by_contexts)
    flat = torch.randn(sum(h * w for h, w in shapes), generator=torch.Generator().manual_seed(4)) * 0.02

    def cost_and_gradient() -> tuple[float, torch.Tensor]:
        trained = flat.clone().requires_grad_()
        rated = rate.of(shapes, trained.device)
        cost = rated.cost(rated.view(trained, True))
        return cost.item(), torch.autograd.grad(cost, [trained])[0]

    (one, one_gradient), (two, two_gradient) = on_threads(1, cost_and_gradient), on_threads(2, cost_and_gradient)
    assert one == two and torch.equal(one_gradient, two_gradient) and one > 0
