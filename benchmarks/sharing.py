"""An encode sharing the CPU (docs/notes.md#sharing-the-cpu): alone, beside one busy thread, beside a second encode.

    python benchmarks/sharing.py [CLIP] [--frames 6] [--rounds 3] [-- ENCODE OPTIONS...]

Each round runs, one after the other, the same ``nfcodec encode CLIP --frames N`` (the
command a user runs, through ``python -m nfcodec``): alone; beside a Python process
that keeps one thread busy; and as one of two identical encodes started together (both
timed). It prints every time, the median of each situation and its ratio to the
median alone, and checks that every stream is byte for byte the one the first encode
wrote; it exits 1 if one is not. Measured side by side in one run, so that a slower
or busier machine moves every figure together.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUSY_THREAD = "while True:\n    pass\n"


def encode_command(clip: str, frames: int, output: str, extra: list[str]) -> list[str]:
    """The command line of one encode."""
    return [sys.executable, "-m", "nfcodec", "encode", clip, "--frames", str(frames), "-q", "-y", "-o", output, *extra]


def timed(commands: list[list[str]]) -> list[float]:
    """Start ``commands`` together; the seconds each took to finish."""
    began = time.perf_counter()
    running = [subprocess.Popen(command, stdout=subprocess.DEVNULL) for command in commands]
    seconds = []
    for process in running:
        if process.wait() != 0:
            sys.exit(f"{' '.join(process.args)} failed with status {process.returncode}")  # type: ignore[arg-type]
        seconds.append(time.perf_counter() - began)
    return seconds


def beside_busy_thread(command: list[str]) -> float:
    """Seconds ``command`` took while another process kept one thread busy."""
    busy = subprocess.Popen([sys.executable, "-c", BUSY_THREAD])
    try:
        time.sleep(0.5)
        return timed([command])[0]
    finally:
        busy.kill()
        busy.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("clip", nargs="?", default=os.path.join(ROOT, "samples", "bbb_calm_128x72.mp4"))
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=3)
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = parser.parse_args(argv[:len(argv) - len(extra) - (1 if "--" in argv else 0)])
    args.extra = extra
    with tempfile.TemporaryDirectory() as folder:
        def out(name: str) -> str:
            return os.path.join(folder, name)

        def command(name: str) -> list[str]:
            return encode_command(args.clip, args.frames, out(name), args.extra)

        times: dict[str, list[float]] = {"alone": [], "beside a busy thread": [], "two side by side": []}
        streams = []
        for round_ in range(args.rounds):
            times["alone"] += timed([command(f"alone{round_}.nfv")])
            times["beside a busy thread"].append(beside_busy_thread(command(f"busy{round_}.nfv")))
            times["two side by side"] += timed([command(f"a{round_}.nfv"), command(f"b{round_}.nfv")])
            streams += [out(f"{name}{round_}.nfv") for name in ("alone", "busy", "a", "b")]
            print(f"round {round_ + 1}: " + ", ".join(f"{k} {v[-1]:.1f} s" for k, v in times.items()), flush=True)
        alone = statistics.median(times["alone"])
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        print(f"\n{args.clip}, {args.frames} frames, {' '.join(args.extra) or 'default options'}; {cpus} CPUs, "
              f"{args.rounds} rounds, medians")
        for situation, seconds in times.items():
            median = statistics.median(seconds)
            print(f"  {situation:22s} {median:7.1f} s  {median / alone:5.2f}x alone")
        different = [path for path in streams[1:] if not filecmp.cmp(streams[0], path, shallow=False)]
        print(f"  streams: {len(streams)}, " + ("all byte-identical" if not different
                                               else f"{len(different)} differ from the first"))
        if different:
            sys.exit(1)


if __name__ == "__main__":
    main()
