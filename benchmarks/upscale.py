"""Rendering a stream at twice its size, against the footage at that size and against bicubic upscaling.

    python benchmarks/upscale.py [--native samples/bbb_calm_128x72.mp4] [--double samples/bbb_calm_256x144.mp4]
                                 [--presets default,mlp] [--frames 50]

Each preset encodes the native clip with its default settings; every decoded frame is then rendered
by the field at 2x (``Stream.frame(k, size)``), and the native decoded frame is upscaled 2x by OpenCV's
bicubic filter. Both are scored (PSNR, RGB, every pixel) against the same frames cut from the source at
2x. A field that renders at any size should do no worse than upscaling its own native pixels.
"""

from __future__ import annotations

import argparse
import io
import statistics
import time

import cv2
import numpy as np

import nfcodec
from nfcodec.encoder import Encoder, EncodeSettings, psnr
from nfcodec.media import read_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--native", default="samples/bbb_calm_128x72.mp4")
    parser.add_argument("--double", default="samples/bbb_calm_256x144.mp4")
    parser.add_argument("--presets", default="default,mlp")
    parser.add_argument("--frames", type=int, default=50)
    args = parser.parse_args()
    native = list(read_frames(args.native, count=args.frames))
    double = list(read_frames(args.double, count=args.frames))
    height, width = native[0].shape[:2]
    if double[0].shape[:2] != (2 * height, 2 * width) or len(double) != len(native):
        raise SystemExit(f"{args.double}: expected {len(native)} frames of {2 * width}x{2 * height}")
    print(f"{args.native} ({width}x{height}) rendered at {2 * width}x{2 * height}, scored against {args.double}; "
          f"{len(native)} frames, mean PSNR (dB)")
    print(f"{'preset':<8} {'native':>7} {'field 2x':>9} {'bicubic 2x':>11} {'field - bicubic':>16} {'encode s':>9}")
    for preset in args.presets.split(","):
        buffer = io.BytesIO()
        began = time.perf_counter()
        encoder = Encoder(buffer, EncodeSettings(preset=preset), width=width, height=height, fps=(25, 1), device="cpu")
        for image in native:
            encoder.encode(image)
        encoder.close()
        seconds = time.perf_counter() - began
        buffer.seek(0)
        scores: dict[str, list[float]] = {"native": [], "field": [], "bicubic": []}
        with nfcodec.open(buffer, device="cpu") as stream:
            for k in range(len(stream)):
                decoded = stream[k]
                scores["native"].append(psnr(decoded, native[k]))
                scores["field"].append(psnr(stream.frame(k, (2 * width, 2 * height)), double[k]))
                upscaled = cv2.resize(decoded, (2 * width, 2 * height), interpolation=cv2.INTER_CUBIC)
                scores["bicubic"].append(psnr(upscaled, double[k]))
        mean = {name: float(np.mean(values)) for name, values in scores.items()}
        gaps = [f - b for f, b in zip(scores["field"], scores["bicubic"])]
        print(f"{preset:<8} {mean['native']:>7.2f} {mean['field']:>9.2f} {mean['bicubic']:>11.2f} "
              f"{statistics.median(gaps):>+9.2f} median {seconds:>9.1f}")


if __name__ == "__main__":
    main()
