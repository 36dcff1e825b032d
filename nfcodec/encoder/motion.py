"""Where a P-frame's fit starts its motion grid: dense optical flow, averaged per block.

A fit finds motion by its gradient only within a pixel or so of where it
starts. On the calm sample a start at zero gave 0.5 dB less (and a worst frame
2 dB lower) than a start at OpenCV's Farnebäck flow (docs/notes.md#release-0.8), a
well-kept estimator the package already depends on for its media I/O.

No one window of Farnebäck's suits every clip: on the 128x72 samples 5 pixels moved
the reference closest, on the bikes clip at 320x136 (8 x 8 blocks) 17 (docs/notes.md#flow-windows).
So each frame's flow is taken at several windows and the grid that moves the reference
closest to the frame is kept.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Farnebäck's pyramid scale, levels, iterations, polynomial size and sigma: OpenCV's documented example.
FARNEBACK = (0.5, 3, 3, 5, 1.1)
#: The averaging windows tried, in pixels; the first is kept where two move the reference equally close.
WINDOWS = (5, 9, 17, 33)


def estimate_motion(reference: np.ndarray, target: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The motion grid of ``shape`` (2 m, n) that carries the RGB uint8 image ``reference``
    onto ``target``: dy rows above dx rows, in pixels, such that target(p) ~ reference(p + d).

    The flow from target to reference at each of :data:`WINDOWS`, area-averaged onto m x n
    blocks; of these grids the one under which the reference, moved, is closest to ``target``.
    """
    rows, columns = shape[0] // 2, shape[1]
    moving, still = cv2.cvtColor(target, cv2.COLOR_RGB2GRAY), cv2.cvtColor(reference, cv2.COLOR_RGB2GRAY)
    scale, levels, iterations, poly_n, poly_sigma = FARNEBACK
    grids = [cv2.resize(cv2.calcOpticalFlowFarneback(moving, still, None, scale, levels, window, iterations,
                                                     poly_n, poly_sigma, 0), (columns, rows), interpolation=cv2.INTER_AREA)
             for window in WINDOWS]
    errors = [moved_error(reference, target, grid) for grid in grids]
    blocks = grids[int(np.argmin(errors))]
    return np.concatenate([blocks[..., 1], blocks[..., 0]]).astype(np.float32)


def moved_error(reference: np.ndarray, target: np.ndarray, blocks: np.ndarray) -> float:
    """The mean squared error between ``target`` and ``reference`` moved by the per-block flow
    ``blocks`` (m x n x (dx, dy)), both read bicubically as OpenCV reads them: a stand-in for
    the codec's own reads (SPEC.md, section 4.1), cheap enough to score each candidate."""
    height, width = target.shape[:2]
    flow = cv2.resize(blocks, (width, height), interpolation=cv2.INTER_CUBIC)
    rows, columns = np.mgrid[0:height, 0:width].astype(np.float32)
    moved = cv2.remap(reference, columns + flow[..., 0], rows + flow[..., 1], cv2.INTER_CUBIC,
                      borderMode=cv2.BORDER_REPLICATE)
    return float(np.mean((moved.astype(np.float32) - target.astype(np.float32)) ** 2))
