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


def test_a_p_frame_climbs_a_ladder_of_ranks_up_to_the_header_s():
    """The default preset fits rank 1 first and, under its cap of 16 (or --rank), x4 at a time."""
    from nfcodec.encoder import EncodeSettings
    from nfcodec.encoder.plan import rank_ladder

    assert EncodeSettings().rank == 16 and EncodeSettings(preset="draft").rank == 16
    assert rank_ladder(1, 16) == (1, 4, 16) and rank_ladder(1, 1) == (1,) and rank_ladder(1, 2) == (1, 2)
    assert rank_ladder(1, 64) == (1, 4, 16, 64) and rank_ladder(1, 17) == (1, 4, 16, 17) and rank_ladder(16, 16) == (16,)
