"""The operations of a real encode whose results depend on the thread count (docs/notes.md#sharing-the-cpu).

    python benchmarks/thread_divergence.py [--size 320x240] [--frames 3] [--preset default]
                                           [--iframe-iterations 20] [--pframe-iterations 5] [--threads 2]

Encodes the first frames of the calm sample twice with the Python API, once with the fits on one
thread and once on ``--threads``, recording every aten operation (a ``TorchDispatchMode``) with a
hash of its inputs and of its outputs. It prints each operation whose inputs were equal in both
runs and whose outputs were not (the first time each kind and shape does so), and whether the two
streams are equal. An empty list means the encode rounds the same on both counts. A warm-up encode
runs first, so that both recorded runs see the same caches.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from nfcodec.encoder import Encoder, EncodeSettings
from nfcodec.field import device
from nfcodec.media import parse_size, read_frames

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLIP = os.path.join(ROOT, "samples", "bbb_calm_128x72.mp4")

#: One recorded operation: its name, the shapes of its tensor inputs, and the hashes of inputs and outputs.
Operation = tuple[str, str, str, str]


def _digest(values: Any, tensors_only: bool = False) -> str:
    """A hash of every tensor (its bytes) and, unless ``tensors_only``, other value (its repr) in ``values``."""
    digest = hashlib.sha1()
    for value in tree_flatten(values)[0]:
        if isinstance(value, torch.Tensor):
            digest.update(value.detach().contiguous().cpu().numpy().tobytes())
        elif not tensors_only:
            digest.update(repr(value).encode())
    return digest.hexdigest()


class Recorder(TorchDispatchMode):
    """Records every aten operation run under it."""

    def __init__(self) -> None:
        super().__init__()
        self.operations: list[Operation] = []

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        inputs = _digest((args, kwargs))
        out = func(*args, **(kwargs or {}))
        shapes = str([tuple(a.shape) for a in tree_flatten(args)[0] if isinstance(a, torch.Tensor)])
        name = str(func)
        # what an allocation holds before it is written is not a result
        outputs = "" if ".empty" in name or "new_empty" in name else _digest(out, tensors_only=True)
        self.operations.append((name, shapes, inputs, outputs))
        return out


def encode(images: list, settings: EncodeSettings, threads: int) -> tuple[list[Operation], bytes]:
    """The operations and the stream of an encode of ``images`` with the fits on ``threads`` threads."""
    height, width = images[0].shape[:2]
    before, per_thread = torch.get_num_threads(), device.PIXELS_PER_THREAD
    torch.set_num_threads(threads)
    device.PIXELS_PER_THREAD = 1  # every fit on all the threads it is allowed
    recorder, buffer = Recorder(), io.BytesIO()
    try:
        with recorder:
            encoder = Encoder(buffer, settings, width=width, height=height, fps=(25, 1), device="cpu")
            for image in images:
                encoder.encode(image)
            encoder.close()
    finally:
        torch.set_num_threads(before)
        device.PIXELS_PER_THREAD = per_thread
    return recorder.operations, buffer.getvalue()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--preset", default="default")
    parser.add_argument("--iframe-iterations", type=int, default=20)
    parser.add_argument("--pframe-iterations", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    images = list(read_frames(CLIP, parse_size(args.size), 0, args.frames))
    settings = EncodeSettings(preset=args.preset, iframe_iterations=args.iframe_iterations,
                              pframe_iterations=args.pframe_iterations)
    encode(images, settings, args.threads)  # warm-up
    (one, stream_one), (many, stream_many) = encode(images, settings, 1), encode(images, settings, args.threads)
    print(f"{args.preset}, {args.frames} frames at {args.size}: 1 thread against {args.threads}: "
          f"{len(one)} and {len(many)} operations, streams {'equal' if stream_one == stream_many else 'different'}")
    seen = set()
    for number, (a, b) in enumerate(zip(one, many)):
        if a[2] == b[2] and a[3] != b[3] and a[:2] not in seen:
            seen.add(a[:2])
            print(f"  operation {number}: {a[0]} on {a[1]}: equal inputs, different outputs")
    if not seen:
        print("  no operation gave different outputs for equal inputs")


if __name__ == "__main__":
    main()
