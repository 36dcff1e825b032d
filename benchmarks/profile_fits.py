"""Where a fit's time goes: one I-frame and one P-frame fit of the default preset, profiled.

    python benchmarks/profile_fits.py [--sizes 128x72,640x360] [--iframe-iterations 300] [--pframe-iterations 100]

Each size encodes the calm sample's first two frames (resized) with the Python API on one thread,
the I-frame under cProfile, then the P-frame under cProfile. The fits run the default preset's
schedules, cut to ``--iframe-iterations`` (an I-frame's 1 000 + 1 500 rounded iterations are the same
iterations, more of them). For each fit it prints the iterations it ran (the I-frame's trial draws and
rounded phase included), the milliseconds each took and how they
split between the parts of an iteration (the functions of the table below, by their cumulative time;
a part's time includes the operators it calls, not the backward pass, which is its own part):

- forward: the field's colours of the batch (the bicubic reads of the grids and the MLP; a P-frame's
  LoRA merge and motion warp first),
- rate: the bits of the tensors under their priors (the rate term),
- backward: autograd's backward pass through all of it,
- optimiser: Adam's step, and zeroing the gradients,
- outside: the rest of the fit (batches drawn, the learning rate, the early stop, rounding to the grids
  that the rounded phase does outside the forward, the coding of the record).

With ``--operators``, torch's operators that took the most self time in the same fits
(torch.profiler) instead, to tell dispatch from arithmetic.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import io
import pstats
import time

import torch

from nfcodec.encoder import Encoder, EncodeSettings
from nfcodec.media import parse_size, read_frames

#: The parts of an iteration, by the function that does each (file name fragment, function name).
PARTS = {
    "forward": [("field/latent.py", "colours"), ("field/latent.py", "adapted")],
    "rate": [("encoder/rate.py", "cost")],
    "backward": [("torch/_tensor.py", "backward")],
    "optimiser": [("torch/optim/optimizer.py", "wrapper"), ("torch/optim/adam.py", "step"),
                  ("torch/_compile.py", "_fn"), ("torch/optim/optimizer.py", "zero_grad")],
}


def part_seconds(stats: pstats.Stats) -> dict[str, float]:
    """Cumulative seconds of each part of PARTS in ``stats`` (the outermost call of each function)."""
    found = dict.fromkeys(PARTS, 0.0)
    table = stats.stats  # type: ignore[attr-defined]
    for (file, _, name), (_, _, _, cumulative, _) in table.items():
        for part, functions in PARTS.items():
            if any(fragment in file and name == function for fragment, function in functions):
                found[part] = max(found[part], cumulative)
    return found


def iterations_run(stats: pstats.Stats) -> int:
    """How many optimiser iterations ran (the calls of the loop's one-iteration function)."""
    table = stats.stats  # type: ignore[attr-defined]
    return sum(calls for (file, _, name), (calls, *_rest) in table.items() if "encoder/optimise.py" in file and name == "iterate")


def profiled(call, label: str) -> None:
    """Run ``call`` under cProfile, then again under torch.profiler; print its split and top operators."""
    profiler = cProfile.Profile()
    began = time.perf_counter()
    profiler.enable()
    call()
    profiler.disable()
    seconds = time.perf_counter() - began
    stats = pstats.Stats(profiler, stream=io.StringIO())
    parts = part_seconds(stats)
    parts["outside"] = max(0.0, seconds - sum(parts.values()))
    iterations = iterations_run(stats)
    split = ", ".join(f"{name} {100 * value / seconds:.0f} %" for name, value in parts.items())
    print(f"{label}: {seconds:.2f} s under cProfile, {iterations} iterations, {1000 * seconds / iterations:.1f} ms each; {split}")


def top_operators(call, label: str, rows: int = 14) -> None:
    """torch's operators by self CPU time while ``call`` runs."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        call()
    print(f"{label}, torch's operators by self time:")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=40))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="samples/bbb_calm_256x144.mp4")
    parser.add_argument("--sizes", default="128x72,640x360")
    parser.add_argument("--iframe-iterations", type=int, default=300)
    parser.add_argument("--pframe-iterations", type=int, default=100)
    parser.add_argument("--operators", action="store_true", help="list torch's operators by self time instead")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for text in args.sizes.split(","):
        width, height = parse_size(text)
        assert width and height, f"size {text}: expected WxH"
        frames = list(read_frames(args.clip, size=(width, height), count=2))
        settings = EncodeSettings(iframe_iterations=args.iframe_iterations, pframe_iterations=args.pframe_iterations)
        measure = (top_operators,) if args.operators else (profiled,)
        for run in measure:
            encoder = Encoder(io.BytesIO(), settings, width=width, height=height, fps=(25, 1), device="cpu")
            for kind, image in zip(("I-frame", "P-frame"), frames):
                run(functools.partial(encoder.encode, image), f"{text} {kind}")

if __name__ == "__main__":
    main()
