"""The rate term of the fits: its written-out gradient, and all tensors counted at once as each alone."""

from __future__ import annotations

import math

import pytest
import torch

from nfcodec.coding.contexts import CONTEXT_SHIFTS, contexts
from nfcodec.encoder.rate import RATE_SOURCE, Rate, laplace_mass_bits, sum_by_bin
from nfcodec.field.fused import SWITCH, compiled

#: The floor of a value's log-mass, as the coder's: 2^-24.
FLOOR = math.log(2.0**-24)


def formula_bits(v: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """The Laplace bits as the formula reads, for autograd to differentiate."""
    inner = 1 - 0.5 * (torch.exp(-(0.5 - v.clamp(max=0.5)) / scale) + torch.exp(-(0.5 + v) / scale))
    beyond = math.log(0.5) - (v.clamp(min=0.5) - 0.5) / scale + torch.log(-torch.expm1(-1 / scale))
    return -torch.where(v < 0.5, torch.log(inner), beyond).clamp_min(FLOOR).sum() / math.log(2.0)


def values_and_scales(dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Values in and beyond the bin about zero, at its edge and far enough to be floored; scales from the least up."""
    generator = torch.Generator().manual_seed(0)
    v = torch.rand(3000, generator=generator, dtype=torch.float64) ** 3 * 40
    v[:8] = torch.tensor([0.0, 0.25, 0.49, 0.5, 0.51, 2.0, 400.0, 1e4])
    scale = torch.rand(3000, generator=generator, dtype=torch.float64) * 5 + 0.02
    scale[:8] = 0.02
    return v.to(dtype), scale.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_rate_terms_gradient_is_the_formulas(dtype):
    v, scale = values_and_scales(dtype)
    found = []
    for bits in (formula_bits, per_value):
        x, b = v.clone().requires_grad_(), scale.clone().requires_grad_()
        total = bits(x, b)
        total.backward()
        found.append((total.item(), x.grad, b.grad))
    (expected, dv, db), (got, gv, gb) = found
    tolerance = 1e-12 if dtype == torch.float64 else 1e-5
    assert got == pytest.approx(expected, rel=tolerance)
    assert torch.allclose(gv, dv, rtol=tolerance, atol=tolerance) and torch.allclose(gb, db, rtol=tolerance, atol=tolerance)
    assert dv[6] == 0 and db[6] == 0, "a floored value has no gradient"
    small = (v[8:40].clone().double().requires_grad_(), scale[8:40].clone().double().requires_grad_())
    assert torch.autograd.gradcheck(per_value, small)
    bins = torch.arange(len(v)) % 3
    shared = scale[:3].clone().requires_grad_()
    laplace_mass_bits(v, shared, bins).backward()
    spread = scale[:3][bins].clone().requires_grad_()
    formula_bits(v, spread).backward()
    assert torch.allclose(shared.grad, torch.stack([spread.grad[bins == k].sum() for k in range(3)]), rtol=tolerance)


def test_sums_by_run_are_index_adds_bit_for_bit():
    generator = torch.Generator().manual_seed(2)
    runs = torch.tensor([70_000, 0, 3, 40_000, 1])
    x = torch.randn(int(runs.sum()), generator=generator) * 3
    bins = torch.repeat_interleave(torch.arange(len(runs)), runs)
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            assert torch.equal(sum_by_bin(x, bins, len(runs), runs), x.new_zeros(len(runs)).index_add(0, bins, x))
    finally:
        torch.set_num_threads(before)


def per_value(v: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """:func:`laplace_mass_bits` with a scale of each value's own."""
    return laplace_mass_bits(v, scale, torch.arange(len(v)))


def prediction_residuals(grid: torch.Tensor) -> torch.Tensor:
    """What the stream's prediction of a latent grid (``nfcodec.coding.prediction``) misses,
    in real arithmetic: the left neighbour along the first row, the upper one down the first
    column, 0 at the corner, (3 left + 2 up - upper-left) / 4 elsewhere; flattened."""
    inner = grid[1:, 1:] - (3 * grid[1:, :-1] + 2 * grid[:-1, 1:] - grid[:-1, :-1]) / 4
    return torch.cat([grid[:1, :1].reshape(-1), (grid[0, 1:] - grid[0, :-1]), (grid[1:, 0] - grid[:-1, 0]),
                      inner.reshape(-1)])

def each_alone(rate: Rate, tensors: list[torch.Tensor]) -> torch.Tensor:
    """The rate term tensor by tensor, from the stream's own rules: a grid's prediction residuals,
    a context per value as ``nfcodec.coding.contexts`` gives it, a Laplace scale per tensor or context."""
    total = torch.zeros((), dtype=torch.float64)
    for i, (t, step) in enumerate(zip(tensors, rate.steps)):
        coded = prediction_residuals(t) if i < rate.predicted else t
        v = (coded / step).abs().reshape(-1)
        if rate.contexts and i >= rate.predicted:
            context = torch.from_numpy(contexts(torch.round(t / step).long().numpy())).reshape(-1)
        else:
            context = torch.zeros(v.numel(), dtype=torch.int64)
        scales = torch.stack([v[context == c].mean().clamp_min(0.02) if (context == c).any() else torch.tensor(1.0)
                              for c in range(len(CONTEXT_SHIFTS))])
        total = total + laplace_mass_bits(v, scales, context).double()
    return rate.per_pixel * total

def tensors_with_zeros(shapes: list[tuple[int, ...]], step: float) -> list[torch.Tensor]:
    """Random tensors, a third of their values rounding to zero, so that every context occurs."""
    generator = torch.Generator().manual_seed(1)
    made = []
    for shape in shapes:
        t = torch.randn(shape, generator=generator) * 2 * step
        t[torch.rand(shape, generator=generator) < 0.33] = 0
        made.append(t)
    return made

@pytest.mark.parametrize("predicted, by_contexts", [(0, False), (2, False), (0, True), (2, True)])
def test_all_tensors_at_once_cost_what_each_alone_does(predicted, by_contexts):
    shapes = [(9, 13), (5, 7), (1, 1), (16, 8), (3, 17), (1, 12), (30,)]
    steps = (0.01, 0.02, 0.05, 0.01, 0.004, 0.01, 0.03)
    rate = Rate(steps, 1e-3, predicted, by_contexts)
    tensors = tensors_with_zeros(shapes, 0.01)
    expected = each_alone(rate, tensors)
    assert rate.cost(tensors).item() == pytest.approx(expected.item(), rel=1e-5)
    rated = rate.of(tuple(shapes), torch.device("cpu"))
    flat = torch.cat([t.reshape(-1) for t in tensors])
    stored = rated.view(flat, True)
    parts = stored.split([t.numel() for t in tensors])
    assert all(torch.equal(p, torch.round(t.reshape(-1) / s) * s) for p, t, s in zip(parts, tensors, steps))
    again = each_alone(rate, [p.view(t.shape) for p, t in zip(parts, tensors)])
    assert rated.cost(stored).item() == pytest.approx(again.item(), rel=1e-5)
    at_once, alone = ([t.clone().requires_grad_() for t in tensors] for _ in range(2))
    rate.cost(at_once).backward()
    each_alone(rate, alone).backward()
    for together, apart in zip(at_once, alone):  # the written-out gradients (residuals, log-mass) are autograd's
        assert torch.allclose(together.grad, apart.grad, rtol=1e-4, atol=1e-7)


def test_before_the_rounded_phase_a_fit_sees_noise_of_one_step_drawn_from_its_generator():
    shapes = [(40, 60), (16, 8), (30,)]
    steps = (0.01, 0.05, 0.002)
    rated = Rate(steps, 1e-3).of(tuple(shapes), torch.device("cpu"))
    flat = torch.cat([t.reshape(-1) for t in tensors_with_zeros(shapes, 0.01)]).requires_grad_()
    seen = [rated.view(flat, False, torch.Generator().manual_seed(seed)) for seed in (7, 7, 8)]
    assert torch.equal(seen[0], seen[1]) and not torch.equal(seen[0], seen[2])
    moved = (seen[0] - flat).detach().split([math.prod(shape) for shape in shapes])
    for offsets, step in zip(moved, steps):  # about half a step either way, each tensor on its own step
        assert offsets.abs().max() <= step / 2 and offsets.abs().max() > 0.45 * step
        assert abs(float(offsets.mean())) < 0.1 * step
    seen[0].sum().backward()
    assert torch.equal(flat.grad, torch.ones_like(flat))  # the noise is added, its gradient passes as it is
    with torch.no_grad():  # a score of the values (a trial's, the early stop's) sees them as they are
        assert torch.equal(rated.view(flat, False, torch.Generator().manual_seed(7)), flat)
    assert torch.equal(rated.view(flat, False), flat)
    assert torch.equal(rated.view(flat, True, torch.Generator()), rated.view(flat, True))  # rounded values: no noise


def test_the_rate_on_rows_of_the_first_grid_estimates_the_whole_rate():
    shapes = [(40, 60), (20, 30), (16, 8), (3, 17)]
    rate = Rate((0.01, 0.02, 0.01, 0.004), 1e-3, 2)
    tensors = tensors_with_zeros(shapes, 0.01)
    rated = rate.of(tuple(shapes), torch.device("cpu"))
    flat, on_rows = (torch.cat([t.reshape(-1) for t in tensors]).requires_grad_() for _ in range(2))
    whole = rated.cost(flat)
    every_row = rated.cost_on_rows(on_rows, torch.arange(40))
    assert every_row.item() == pytest.approx(whole.item(), rel=1e-5)
    whole.backward()
    every_row.backward()
    assert torch.allclose(flat.grad, on_rows.grad, rtol=1e-4, atol=1e-6)
    generator = torch.Generator().manual_seed(5)
    estimates = [rated.cost_on_rows(flat, torch.randperm(40, generator=generator)[:12].sort().values).item()
                 for _ in range(50)]
    assert sum(estimates) / len(estimates) == pytest.approx(whole.item(), rel=0.03)
    assert min(estimates) != max(estimates)


@pytest.mark.parametrize("rows", [[0, 1, 2, 17, 39], [3, 4, 20, 38]])
def test_the_rate_on_rows_has_the_gradient_of_its_formula(rows):
    """The written-out gradient of the rate on rows (rows 0 and 1 together, runs of rows, the last
    one) is autograd's through the prediction of the rows from the rows above and the Laplace bits
    under their mean scale, in binary64; the other tensors' part is :meth:`cost`'s."""
    shapes = [(40, 60), (20, 30), (16, 8), (3, 17)]
    rate = Rate((0.01, 0.02, 0.01, 0.004), 1e-3, 2)
    tensors = tensors_with_zeros(shapes, 0.01)
    rated = rate.of(tuple(shapes), torch.device("cpu"))
    picked = torch.tensor(rows)
    flat, reference = (torch.cat([t.reshape(-1) for t in tensors]).double().requires_grad_() for _ in range(2))
    rated.cost_on_rows(flat, picked).backward()
    grid = reference[:2400].view(40, 60)
    guess = torch.zeros(len(rows), 60, dtype=torch.float64)
    for k, row in enumerate(rows):
        if row == 0:
            guess[k, 1:] = grid[0, :-1]
        else:
            guess[k, 0] = grid[row - 1, 0]
            guess[k, 1:] = (3 * grid[row, :-1] + 2 * grid[row - 1, 1:] - grid[row - 1, :-1]) / 4
    v = ((grid[picked] - guess) / 0.01).abs().reshape(-1)
    scale = v.mean().clamp_min(0.02)
    bits = formula_bits(v, scale) * 40 / len(rows)
    (1e-3 * bits + rated._others.cost(reference[2400:])).backward()
    assert torch.allclose(flat.grad, reference.grad, rtol=1e-9, atol=1e-12)
    untouched = sorted(set(range(40)) - set(rows) - {row - 1 for row in rows})
    assert flat.grad[:2400].view(40, 60)[untouched].abs().sum() == 0  # rows it neither reads nor predicts from


@pytest.mark.skipif(compiled(RATE_SOURCE) is None, reason="no C compiler built the rate term's kernel here")
@pytest.mark.parametrize("rounding", [False, True])
@pytest.mark.parametrize("rows", [[0, 1, 2, 17, 39], [3, 4, 20, 38], list(range(40))])
def test_the_rate_on_rows_by_its_kernel_is_torch_s(rows, rounding, monkeypatch):
    """rate.c's value and gradient of the rate on rows (float32 on the CPU) against torch's
    operators', on values as they are and rounded to their steps (where many residuals are 0)."""
    shapes = [(40, 60), (20, 30), (9, 13), (16, 8), (3, 17)]
    steps = (0.01, 0.02, 0.05, 0.01, 0.004)
    rate = Rate(steps, 1e-3, 3)
    tensors = tensors_with_zeros(shapes, 0.01)
    if rounding:
        tensors = [torch.round(t / step) * step for t, step in zip(tensors, steps)]
    rated = rate.of(tuple(shapes), torch.device("cpu"))
    picked = torch.tensor(rows)

    def value_and_gradient() -> tuple[float, torch.Tensor]:
        flat = torch.cat([t.reshape(-1) for t in tensors]).requires_grad_()
        cost = rated.cost_on_rows(flat, picked)
        cost.backward()
        assert flat.grad is not None
        return cost.item(), flat.grad

    by_kernel = value_and_gradient()
    monkeypatch.setenv(SWITCH, "0")
    by_torch = value_and_gradient()
    assert by_kernel[0] == pytest.approx(by_torch[0], rel=1e-5)
    assert torch.allclose(by_kernel[1], by_torch[1], rtol=1e-4, atol=1e-5 * float(by_torch[1].abs().max()))
    assert not torch.equal(by_kernel[1], by_torch[1]), "the kernel should round differently: did it run?"


@pytest.mark.skipif(compiled(RATE_SOURCE) is None, reason="no C compiler built the rate term's kernel here")
def test_a_nan_makes_the_kernels_rate_nan_as_torch_s_and_rows_outside_the_grid_are_refused():
    shapes = [(40, 60), (16, 8)]
    rated = Rate((0.01, 0.01), 1e-3, 1).of(tuple(shapes), torch.device("cpu"))
    tensors = tensors_with_zeros(shapes, 0.01)
    for poisoned in (0, 1):
        broken = [t.clone() for t in tensors]
        broken[poisoned].view(-1)[7] = float("nan")
        assert math.isnan(rated.cost_on_rows(torch.cat([t.reshape(-1) for t in broken]), torch.tensor([0, 3])).item())
    flat = torch.cat([t.reshape(-1) for t in tensors])
    for rows in ([40], [-1], [3, 41]):
        with pytest.raises(ValueError, match="of a grid of 40 rows"):
            rated.cost_on_rows(flat, torch.tensor(rows))
