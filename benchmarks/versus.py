"""Encode and decode speed of this tree against an earlier release, side by side in one run.

    git worktree add /tmp/nfcodec-0.3 <commit of 0.3>
    python benchmarks/versus.py --old /tmp/nfcodec-0.3 [--clip samples/bbb_calm_128x72.mp4]

Each tree encodes the clip with its default settings (its own ``nfcodec encode``), then each stream is
decoded front to back five times (median frames/s), in one order and again in the other; the ratios
are printed last. Both trees run in this Python, each on its own ``PYTHONPATH``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

DECODE = r"""
import statistics, sys, time, nfcodec
times = []
for _ in range(5):
    with nfcodec.open(sys.argv[1], device="cpu") as stream:
        began = time.perf_counter()
        frames = sum(1 for _ in stream)
        times.append(time.perf_counter() - began)
print(frames / statistics.median(times))
"""


def run(tree: str, *args: str, capture: bool = False) -> str:
    env = dict(os.environ, PYTHONPATH=tree)
    done = subprocess.run([sys.executable, *args], env=env, cwd=tree, check=True, capture_output=capture, text=True)
    return done.stdout if capture else ""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--old", required=True, help="a checkout of the earlier release")
    parser.add_argument("--clip", default=os.path.abspath("samples/bbb_calm_128x72.mp4"))
    args = parser.parse_args()
    trees = {"old": os.path.abspath(args.old), "new": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))}
    figures: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as folder:
        for name, tree in trees.items():
            stream = os.path.join(folder, f"{name}.nfv")
            began = time.perf_counter()
            run(tree, "-m", "nfcodec", "encode", args.clip, "-o", stream, "-q")
            figures[name] = {"encode_s": round(time.perf_counter() - began, 1), "bytes": os.path.getsize(stream),
                             "decode_fps": [float(run(tree, "-c", DECODE, stream, capture=True))]}
            print(name, figures[name], flush=True)
        for name, tree in reversed(list(trees.items())):
            figures[name]["decode_fps"].append(float(run(tree, "-c", DECODE, os.path.join(folder, f"{name}.nfv"),
                                                        capture=True)))
    print(json.dumps(figures, indent=1))
    fps = {name: statistics.mean(f["decode_fps"]) for name, f in figures.items()}
    print(f"encode time new/old: {figures['new']['encode_s'] / figures['old']['encode_s']:.2f}x; "
          f"decode fps new/old: {fps['new'] / fps['old']:.2f}x")


if __name__ == "__main__":
    main()
