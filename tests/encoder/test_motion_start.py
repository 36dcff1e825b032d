"""Where a P-frame's motion grid starts: the Farnebäck window that moves the reference closest."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nfcodec.encoder import motion
from nfcodec.encoder.motion import estimate_motion, moved_error
from nfcodec.media import read_frames

from ..conftest import BBB_CALM


def blocks_of(grid: np.ndarray) -> np.ndarray:
    """A motion grid (dy rows above dx rows) as m x n x (dx, dy), as :func:`moved_error` takes it."""
    dy, dx = np.split(grid, 2)
    return np.stack([dx, dy], axis=-1)


def test_a_shifted_texture_gives_the_shift_with_the_sign_the_grid_stores():
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (72, 128, 3), dtype=np.uint8), (5, 5), 1.5)
    target = np.roll(texture, (2, -3), axis=(0, 1))  # target(p) = texture(p + (-2, 3))
    grid = estimate_motion(texture, target, (2 * 18, 32))
    dy, dx = np.split(grid, 2)
    assert np.median(dy[3:-3, 3:-3]) == pytest.approx(-2, abs=0.25)
    assert np.median(dx[3:-3, 3:-3]) == pytest.approx(3, abs=0.25)


def test_the_grid_kept_is_the_closest_of_every_window_on_moving_cartoon_frames(monkeypatch):
    reference, _, target = read_frames(str(BBB_CALM), start=28, count=3)
    shape = (2 * 18, 32)
    kept = moved_error(reference, target, blocks_of(estimate_motion(reference, target, shape)))
    alone = {}
    for window in motion.WINDOWS:
        monkeypatch.setattr(motion, "WINDOWS", (window,))
        alone[window] = moved_error(reference, target, blocks_of(estimate_motion(reference, target, shape)))
    assert kept == min(alone.values())
    assert kept < alone[9]  # the one window before c4d8a28: the bunny's arm moves, and 5 pixels follow it closer
