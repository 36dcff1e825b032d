"""A version 10 P-frame's motion: the rate term prices it as the writer codes it, and the
default preset's motion blocks grow with the frame."""

from __future__ import annotations

import torch

from nfcodec.encoder import PRESETS
from nfcodec.encoder.rate import context_bits, motion_bits, residual_matrix


def test_a_smooth_motion_grid_costs_its_predicted_bits_and_a_sparse_one_its_own():
    """motion_bits is the fewer of the two estimates: a pan (every vector the same, dx growing
    along x) costs far less predicted; a single moving block costs what it costs as it is."""
    rows, columns = 18, 32
    pan = torch.cat([torch.full((rows // 2, columns), 3.0), torch.linspace(-2, 2, columns).expand(rows // 2, columns)])
    alone = torch.zeros(rows, columns)
    alone[4, 7] = alone[13, 7] = 2.0
    step = 0.25
    for motion in (pan, alone):
        assert torch.equal(motion_bits(motion, step), torch.minimum(
            context_bits(motion, step),
            context_bits(torch.cat([residual_matrix(motion[:9]), residual_matrix(motion[9:])]), step)))
    assert float(motion_bits(pan, step)) < 0.2 * float(context_bits(pan, step))
    assert torch.equal(motion_bits(alone, step), context_bits(alone, step))


def test_the_residual_matrix_is_the_prediction_of_each_element_from_its_causal_neighbours():
    grid = torch.tensor([[1.0, 2.0, 4.0], [3.0, 5.0, 6.0]])
    expected = torch.tensor([[1.0, 1.0, 2.0], [2.0, 5.0 - (3 * 3 + 2 * 2 - 1) / 4, 6.0 - (3 * 5 + 2 * 4 - 2) / 4]])
    assert torch.allclose(residual_matrix(grid), expected)


def test_the_default_motion_block_doubles_until_the_grid_has_at_most_1024_vectors():
    preset = PRESETS["default"]
    blocks = {size: preset.architecture_at(*size).motion_block for size in [(128, 72), (320, 136), (640, 360), (64, 48)]}
    assert blocks == {(128, 72): 4, (320, 136): 8, (640, 360): 16, (64, 48): 4}
    assert PRESETS["mlp"].architecture_at(640, 360) == PRESETS["mlp"].architecture  # no motion: as it is
