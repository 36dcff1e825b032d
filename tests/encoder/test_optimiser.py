"""The fits' Adam: torch's fused kernel called directly steps exactly as ``torch.optim.Adam(fused=True)``."""

from __future__ import annotations

import pytest
import torch

from nfcodec.encoder.optimise import FusedAdam, _adam
from nfcodec.encoder.presets import PRESETS

CPU = torch.device("cpu")


@pytest.mark.skipif(not FusedAdam.runs_on(CPU), reason="this torch has no fused Adam kernel for the CPU")
def test_fused_adam_steps_as_torch_optim_adam_fused():
    """Fifty steps on a cosine-like schedule of rates, a tensor of an I-frame's size and a small
    one: every value the same, bit for bit, as torch's own fused Adam; a parameter without a
    gradient is left as it is."""
    generator = torch.Generator().manual_seed(5)
    start = [torch.randn(307_200, generator=generator), torch.randn(7, generator=generator)]
    ours = [t.clone().requires_grad_() for t in start]
    theirs = [t.clone().requires_grad_() for t in start]
    idle = torch.randn(3, generator=generator).requires_grad_()
    optimisers = [(ours, FusedAdam(ours + [idle], 0.03, (0.9, 0.99))),
                  (theirs, torch.optim.Adam(theirs, lr=0.03, betas=(0.9, 0.99), fused=True))]
    before = idle.detach().clone()
    for step in range(50):
        for params, optimiser in optimisers:
            optimiser.param_groups[0]["lr"] = 0.03 / (1 + step)
            optimiser.zero_grad(set_to_none=True)
            sum((p.sin() * p).sum() for p in params).backward()
            optimiser.step()
    for mine, reference in zip(ours, theirs):
        assert torch.equal(mine, reference)
    assert torch.equal(idle, before)


def test_adam_is_the_fused_kernel_where_torch_has_it():
    """A fit's optimiser: :class:`FusedAdam` where the kernel runs on the device, else torch's Adam."""
    optimiser = _adam([torch.zeros(4, requires_grad=True)], PRESETS["default"].iframe)
    assert isinstance(optimiser, FusedAdam if FusedAdam.runs_on(CPU) else torch.optim.Adam)


def test_a_race_is_lost_past_the_first_window_margin_then_at_any_amount():
    """A fit's first window may lie up to FIRST_WINDOW_MARGIN above its rival's (a larger rank
    starts slower); any later window above the rival's loses; windows past the rival's are free."""
    from nfcodec.encoder.optimise import FIRST_WINDOW_MARGIN, Race

    assert not Race((1.0, 1.0)).behind(FIRST_WINDOW_MARGIN * 0.999)
    assert Race((1.0, 1.0)).behind(FIRST_WINDOW_MARGIN * 1.001)
    race = Race((1.0, 0.5))
    assert not race.behind(1.0) and race.behind(0.5001) and race.lost and race.windows == [1.0, 0.5001]
    ahead = Race((1.0,))
    assert not ahead.behind(0.9) and not ahead.behind(100.0), "a window the rival did not run is no contest"
    assert not Race().behind(1.0)


def test_a_fit_that_loses_its_race_stops_at_that_window_without_a_rounded_phase():
    """optimise() ends a raced fit at the first window whose mean loss is behind the rival's, and
    skips the rounded phase; the same fit unraced runs its budget and its rounded phase."""
    from nfcodec.encoder.optimise import Race, optimise
    from nfcodec.encoder.presets import Schedule

    class OnePixel:
        width = height = 1
        device = torch.device("cpu")

    def run(race):
        value = torch.zeros(1, requires_grad=True)

        def loss_of(rows, rounding):
            loss = ((value - 3.0) ** 2).sum()
            return loss, loss

        schedule = Schedule(lr=0.01, max_iterations=100, min_iterations=100, patience=25, rounded_phase=0.5)
        return optimise([value], loss_of, OnePixel(), schedule, torch.Generator(), with_rounded_phase=True, race=race)

    free = Race()
    assert run(free) == 150 and len(free.windows) == 4 and not free.lost
    rival = (free.windows[0] * 1.01, free.windows[1] * 0.99, 0.0, 0.0)  # ahead by 1 % at first, behind at the second
    raced = Race(rival)
    assert run(raced) == 50 and raced.lost and raced.windows == free.windows[:2]


def test_a_p_frame_climbs_a_ladder_of_ranks_up_to_the_header_s():
    """The default preset fits rank 1 first and, under its cap of 16 (or --rank), x4 at a time."""
    from nfcodec.encoder import EncodeSettings
    from nfcodec.encoder.plan import rank_ladder

    assert EncodeSettings().rank == 16 and EncodeSettings(preset="draft").rank == 16
    assert rank_ladder(1, 16) == (1, 4, 16) and rank_ladder(1, 1) == (1,) and rank_ladder(1, 2) == (1, 2)
    assert rank_ladder(1, 64) == (1, 4, 16, 64) and rank_ladder(1, 17) == (1, 4, 16, 17) and rank_ladder(16, 16) == (16,)
