"""Reliability figures (docs/notes.md#reliability): fuzzing, hostile inputs, cut and damaged streams.

    python benchmarks/reliability.py [--inputs 20000] [--stream some.nfv] [--json out.json]

Without --stream it first encodes 12 frames of samples/bbb_calm_128x72.mp4 with
the draft preset and an I-frame every 6 frames. Prints one table; every figure
is measured on this machine in this run.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import sys
import time
import tracemalloc

import nfcodec
from nfcodec.encoder import EncodeSettings, encode_file
from nfcodec.format import Architecture, Coding, Header
from nfcodec.format.framing import PREAMBLE
from nfcodec.testing import Pipe, fake_head, mutate, read_everything, records

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sample_stream(path: str) -> bytes:
    settings = EncodeSettings(preset="draft", rank=8, keyint=6, iframe_iterations=150, pframe_iterations=20)
    encode_file(os.path.join(ROOT, "samples", "bbb_calm_128x72.mp4"), path, settings, frames=12, device="cpu",
                overwrite=True)
    with open(path, "rb") as file:
        return file.read()


def fuzz(stream: bytes, inputs: int, seed: int) -> dict:
    """Mutated streams through the whole decoder; anything but NfcodecError is a crash."""
    rng = random.Random(seed)
    crashes, slowest, began = [], 0.0, time.perf_counter()
    for i in range(inputs):
        data = mutate(rng, stream)
        start = time.perf_counter()
        try:
            read_everything(Pipe(data) if i % 10 == 0 else io.BytesIO(data))
        except nfcodec.NfcodecError:
            pass
        except Exception as exc:  # noqa: BLE001 - counting exactly these is the point
            crashes.append(f"input {i}: {exc.__class__.__name__}: {exc}")
        slowest = max(slowest, time.perf_counter() - start)
    return {"inputs": inputs, "crashes": len(crashes), "crash_examples": crashes[:5],
            "slowest_input_s": round(slowest, 4), "seconds": round(time.perf_counter() - began, 1)}


def hostile_inputs(stream: bytes) -> list[tuple[str, bytes]]:
    """Streams whose declared sizes lie, each as small as the lie allows."""
    header_offset, header_size = records(stream)[0]
    head = stream[: header_offset + header_size]

    import zlib

    def record(body: bytes, length: int | None = None) -> bytes:
        return fake_head(3, len(body) if length is None else length, zlib.crc32(body)) + body

    import msgpack

    def packed(obj: object) -> bytes:
        return record(msgpack.packb(obj, use_bin_type=True))

    big_tensor = {"dtype": "float32", "shape": [1 << 14, 1 << 14], "data": b"\0" * 16}
    v2 = Header(8, 8, (1, 1), "sequential", 1, Architecture(1, 1 << 14, 1), coding=Coding())
    v2_body = msgpack.packb(v2.to_body(), use_bin_type=True)
    v2_head = PREAMBLE.pack(b"\x89NFV\r\n\x1a\n", 2) + fake_head(2, len(v2_body), zlib.crc32(v2_body)) + v2_body
    return [
        ("record length 2^28-1, 64 bytes present", head + fake_head(3, (1 << 28) - 1, 0) + b"\0" * 64),
        ("record length of 5 LEB128 bytes", head + fake_head(3, (1 << 32) - 1, 0)),
        ("msgpack array of 2^32-1 items in 5 bytes", head + record(b"\xdd\xff\xff\xff\xff")),
        ("msgpack map of 2^32-1 pairs in 5 bytes", head + record(b"\xdf\xff\xff\xff\xff")),
        ("bin of 2^32-1 bytes declared", head + record(b"\xc6\xff\xff\xff\xff")),
        ("version 2 tensor declaring 2^28 floats", v2_head + packed({"type": "iframe", "frame": 0, "layers": [big_tensor] * 3})),
        ("coded I-frame: every peak 2^15, 4 words of code", head + packed([0, 0, b"\x10\x80\x80\x02\xff" * 64, b"\1" * 16])),
        ("coded P-frame: the header's rank, no code", head + packed([1, 1, 1, 8, b"\x10\x01\x80" * 64, b""])),
        ("header: 32768x2048 frames of a 16384-wide network",
         PREAMBLE.pack(b"\x89NFV\r\n\x1a\n", 3) + packed({
             "type": "header", "width": 32768, "height": 2048, "fps": [1, 1], "mode": "sequential", "rank": 4096,
             "architecture": {"encoding": "frequency", "activation": "relu", "frequencies": 32,
                              "hidden_width": 1 << 14, "hidden_layers": 64, "in_features": 2, "out_features": 3},
             "encoder": "x"})),
        ("index of 10^6 entries pointing nowhere",
         head + packed([2, [[0, 1, 1] for i in range(10**6)]])),
        ("2^20 fake record heads", head + fake_head(3, 1 << 20, 0) * (1 << 20)),
    ]


def hostile(stream: bytes) -> list[dict]:
    """Peak memory (tracemalloc: Python and numpy allocations) reading each hostile input."""
    rows = []
    for name, data in hostile_inputs(stream):
        tracemalloc.start()
        start = time.perf_counter()
        try:
            frames = read_everything(io.BytesIO(data))
            outcome = f"opened, {frames} frames"
        except nfcodec.NfcodecError as exc:
            outcome = exc.__class__.__name__
        seconds = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        rows.append({"input": name, "bytes": len(data), "outcome": outcome, "peak_bytes": peak,
                     "seconds": round(seconds, 3)})
    return rows


def cuts(stream: bytes, count: int, seed: int) -> dict:
    """Cut the stream at random offsets: every frame complete before the cut must play."""
    ends = [offset + size for offset, size in records(stream)[1:]]
    rng = random.Random(seed)
    expected = recovered = 0
    for cut in sorted(rng.sample(range(ends[0], len(stream)), count)):
        whole = sum(end <= cut for end in ends[:-1])  # the last record is the index
        expected += whole
        recovered += read_everything(io.BytesIO(stream[:cut]))
    return {"cuts": count, "frames_expected": expected, "frames_recovered": recovered}


def damage(stream: bytes) -> dict:
    """Flip one byte inside each frame record in turn; count the frames lost with it."""
    spans = records(stream)[1:-1]
    with nfcodec.open(io.BytesIO(stream), device="cpu") as whole:
        kinds = [entry.kind for entry in whole.index]
    lost, bound = [], []
    for k, (offset, size) in enumerate(spans):
        data = bytearray(stream)
        data[offset + size // 2] ^= 0x40
        lost.append(len(kinds) - read_everything(io.BytesIO(bytes(data))))
        nxt = next((j for j in range(k + 1, len(kinds)) if kinds[j] == "iframe"), len(kinds))
        bound.append(nxt - k)
    return {"records_damaged": len(spans), "frames_lost_max": max(lost), "frames_lost_mean": sum(lost) / len(lost),
            "within_group": all(a <= b for a, b in zip(lost, bound))}


def kills(trials: int, seed: int, workdir: str) -> dict:
    """SIGKILL ``nfcodec encode`` at random moments, resume it, compare with an uninterrupted encode."""
    import signal
    import subprocess

    clip = os.path.join(ROOT, "samples", "bbb_calm_128x72.mp4")
    options = ["--preset", "draft", "--iframe-steps", "150", "--pframe-steps", "20", "--frames", "12",
               "--keyint", "6", "--rank", "8", "-q", "--force"]
    env = {**os.environ, "PYTHONPATH": ROOT}

    def command(out: str, *extra: str) -> list[str]:
        return [sys.executable, "-m", "nfcodec", "encode", clip, "-o", out, *options, *extra]

    whole = os.path.join(workdir, "whole.nfv")
    began = time.perf_counter()
    subprocess.run(command(whole), env=env, check=True, capture_output=True)
    duration = time.perf_counter() - began
    rng = random.Random(seed)
    identical, kept = 0, []
    for trial in range(trials):
        out = os.path.join(workdir, f"killed{trial}.nfv")
        proc = subprocess.Popen(command(out), env=env, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.4, 1.0) * duration)  # the first ~40% is Python and torch starting up
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        try:
            with nfcodec.open(out + ".part", device="cpu") as partial:
                kept.append(len(partial))
        except nfcodec.NfcodecError:  # killed before the first frame, or after the rename
            kept.append(0 if not os.path.exists(out) else 12)
        if not os.path.exists(out):
            subprocess.run(command(out, "--resume"), env=env, check=True, capture_output=True)
        with open(out, "rb") as a, open(whole, "rb") as b:
            identical += a.read() == b.read()
    return {"trials": trials, "frames_kept_at_kill": kept, "resumed_identical": identical,
            "encode_seconds": round(duration, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, default=20000)
    parser.add_argument("--cuts", type=int, default=300)
    parser.add_argument("--stream", help="an .nfv stream to damage (default: encode one)")
    parser.add_argument("--kills", type=int, default=10, help="kill-and-resume trials")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    if args.stream:
        with open(args.stream, "rb") as file:
            stream = file.read()
    else:
        stream = sample_stream(os.path.join(ROOT, "benchmarks", "reliability_sample.nfv"))
    with nfcodec.open(io.BytesIO(stream), device="cpu") as opened:
        print(f"stream: {len(stream)} bytes, {len(opened)} frames, keyframes "
              f"{[e.frame for e in opened.index if e.kind == 'iframe']}")
    figures = {"stream_bytes": len(stream), "fuzz": fuzz(stream, args.inputs, args.seed), "hostile": hostile(stream),
               "cuts": cuts(stream, args.cuts, args.seed), "damage": damage(stream),
               "kills": kills(args.kills, args.seed, os.path.join(ROOT, "benchmarks"))}
    f = figures["fuzz"]
    print(f"fuzz       {f['inputs']} mutated streams, crashes: {f['crashes']}, slowest input {f['slowest_input_s']} s, "
          f"{f['seconds']} s in all")
    for example in f["crash_examples"]:
        print(f"  crash    {example}")
    for row in figures["hostile"]:
        print(f"hostile    {row['input']:<50} {row['bytes']:>9} B  peak {row['peak_bytes'] / 2**20:7.2f} MiB  "
              f"{row['seconds']:6.3f} s  {row['outcome']}")
    c = figures["cuts"]
    print(f"cuts       {c['cuts']} cut points: {c['frames_recovered']} of {c['frames_expected']} complete frames recovered")
    d = figures["damage"]
    print(f"damage     one flipped byte in each of {d['records_damaged']} frame records: at most {d['frames_lost_max']} "
          f"frames lost (mean {d['frames_lost_mean']:.1f}), always within the damaged group: {d['within_group']}")
    k = figures["kills"]
    print(f"kill -9    {k['trials']} encodes killed at random moments (frames on disk: {k['frames_kept_at_kill']}), "
          f"resumed with --resume: {k['resumed_identical']} of {k['trials']} byte-identical to the uninterrupted encode")
    import resource

    figures["max_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(f"process    peak resident memory of this whole run: {figures['max_rss_mib']} MiB")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(figures, file, indent=2)


if __name__ == "__main__":
    main()
