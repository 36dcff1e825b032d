"""Where a P-frame's fit starts its motion grid: dense optical flow, averaged per block.

A fit finds motion by its gradient only within a pixel or so of where it
starts. On the calm sample a start at zero gave 0.5 dB less (and a worst frame
2 dB lower) than a start at OpenCV's Farnebäck flow (docs/notes.md#release-0.8), a
well-kept estimator the package already depends on for its media I/O.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Farnebäck's pyramid scale, levels, window, iterations, polynomial size and sigma: OpenCV's
#: documented example but for a smaller window, as the clips the codec sees start at 64 pixels.
FARNEBACK = (0.5, 3, 9, 3, 5, 1.1)


def estimate_motion(reference: np.ndarray, target: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The motion grid of ``shape`` (2 m, n) that carries the RGB uint8 image ``reference``
    onto ``target``: dy rows above dx rows, in pixels, such that target(p) ~ reference(p + d).

    The flow from target to reference, area-averaged onto m x n blocks.
    """
    rows, columns = shape[0] // 2, shape[1]
    flow = cv2.calcOpticalFlowFarneback(cv2.cvtColor(target, cv2.COLOR_RGB2GRAY),
                                        cv2.cvtColor(reference, cv2.COLOR_RGB2GRAY), None, *FARNEBACK, 0)
    blocks = cv2.resize(flow, (columns, rows), interpolation=cv2.INTER_AREA)
    return np.concatenate([blocks[..., 1], blocks[..., 0]]).astype(np.float32)
