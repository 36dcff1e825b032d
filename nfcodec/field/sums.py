"""Sums over many elements that round the same on any number of threads.

PyTorch adds the elements of a reduction to one value (``x.sum()``, ``x.mean()``,
and the gradient of a single value broadcast over a tensor) in one part per
thread once there are more than its grain of 32 768 elements, then adds the
parts: one thread and two round such a sum differently. A reduction to many
values instead splits the values between the threads and adds each one's
elements serially, whatever the thread count. The functions here reduce in
fixed chunks of :data:`CHUNK` elements that way, then add the chunks' sums
serially, so a fit's loss, its rate and their gradients do not depend on the
thread count.
"""

from __future__ import annotations

import torch

#: Elements summed serially as one chunk; under PyTorch's grain, so a chunk is never split.
CHUNK = 16384


def _chunks(flat: torch.Tensor) -> torch.Tensor:
    """``flat`` padded with zeros to whole chunks, as a (chunks, CHUNK) matrix."""
    padded = torch.nn.functional.pad(flat, (0, -flat.numel() % CHUNK))
    return padded.view(-1, CHUNK)


def total(x: torch.Tensor) -> torch.Tensor:
    """The sum of every element of ``x`` (a 0-dim tensor), the same on any thread count."""
    flat = x.reshape(-1)
    while flat.numel() > CHUNK:
        flat = _chunks(flat).sum(dim=1)
    return flat.sum()


def average(x: torch.Tensor) -> torch.Tensor:
    """The mean of every element of ``x``, the same on any thread count (see :func:`total`)."""
    return total(x) / max(x.numel(), 1)


def squared_error(colours: torch.Tensor, wanted: torch.Tensor) -> torch.Tensor:
    """The sum of squared errors of ``colours`` (N, 3) against ``wanted`` (3, N: a channel per row,
    the layout of the MLP's output underneath), the same on any thread count."""
    return total((colours.t() - wanted) ** 2)
