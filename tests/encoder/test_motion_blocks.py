"""The default preset's motion blocks grow with the frame."""

from __future__ import annotations

from nfcodec.encoder import PRESETS


def test_the_default_motion_block_doubles_until_the_grid_has_at_most_1024_vectors():
    preset = PRESETS["default"]
    blocks = {size: preset.architecture_at(*size).motion_block for size in [(128, 72), (320, 136), (640, 360), (64, 48)]}
    assert blocks == {(128, 72): 4, (320, 136): 8, (640, 360): 16, (64, 48): 4}
    assert PRESETS["mlp"].architecture_at(640, 360) == PRESETS["mlp"].architecture  # no motion: as it is
