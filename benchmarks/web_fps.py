"""Frames per second of the browser player in headless Chromium, beside the Python decoder, on the same streams.

    python benchmarks/web_fps.py [--clip samples/bbb_calm_256x144.mp4] [--sizes 128x72,352x288,640x360]
                                 [--frames 20] [--runs 3] [--stream NAME.nfv ...]

Each size gets a default-preset stream of the clip's first frames, encoded with few iterations
(``--iframe-iterations``, ``--pframe-iterations``): the decoder's work depends on the frame size,
the field and the motion a P-frame carries, not on how well the fit converged; ``--stream`` adds
finished streams as they are. Then, front to back over every frame, the median of ``--runs`` runs:

- python: ``nfcodec.open(path).frame(k)`` (PyTorch on the CPU), frames/s;
- browser decode: the JavaScript decoder's weights of every frame (``stream.weights(k)``), no drawing;
- browser render: the WebGL2 shader drawing one frame's field at the native size, repeated, GPU work
  waited for (a one-pixel ``readPixels``);
- browser play: decode and draw each frame in turn, as playback does (``player.seek(k)``), waited for;
- then every frame read back from the canvas against ``nfcodec.open(path)[k]``: the largest difference
  in levels, and the share of pixels that differ (SPEC.md allows one level on 0.1 %).

The streams are served by ``nfcodec serve``'s server; the browser is Debian's Chromium with
SwiftShader (software WebGL2) unless ``--gpu`` asks for the machine's GPU. Needs ``pip install playwright``.
"""

from __future__ import annotations

import argparse
import io
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import nfcodec
from nfcodec.encoder import Encoder, EncodeSettings
from nfcodec.media import parse_size, read_frames
from nfcodec.web import make_server, player_url

MEASURE = """async ({runs}) => {
  const player = document.querySelector('nfv-player');
  const { NfvStream } = await import('./decoder.js');
  const gl = player.renderer.gl;
  const one = new Uint8Array(4);
  const wait = () => gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, one);
  const frames = player.frameCount;
  const median = (xs) => xs.sort((a, b) => a - b)[xs.length >> 1];
  const decode = [], render = [], play = [];
  for (let run = 0; run < runs; run++) {
    const stream = await NfvStream.open(player.stream.url);
    for (let k = 0; k < frames; k++) await stream.fetchRecords(stream.chain(k));
    let t = performance.now();
    for (let k = 0; k < frames; k++) await stream.weights(k);
    decode.push(frames / ((performance.now() - t) / 1000));
    player.renderer.setWeights(await stream.weights(frames - 1));
    wait();
    t = performance.now();
    for (let k = 0; k < frames; k++) { player.renderer.render(); wait(); }
    render.push(frames / ((performance.now() - t) / 1000));
    player.stream = stream;
    player.stream.cache.clear();
    t = performance.now();
    for (let k = 0; k < frames; k++) { await player.seek(k); wait(); }
    play.push(frames / ((performance.now() - t) / 1000));
  }
  return { decode: median(decode), render: median(render), play: median(play), renderer: player.renderer.renderer };
}"""


def encode_quick(clip: str, size: tuple[int, int], frames: int, iframe: int, pframe: int, folder: Path) -> Path:
    """A default-preset stream of ``frames`` frames of ``clip`` at ``size``, fitted for few iterations."""
    images = list(read_frames(clip, size=size, count=frames))
    path = folder / f"default_{size[0]}x{size[1]}.nfv"
    settings = EncodeSettings(iframe_iterations=iframe, pframe_iterations=pframe)
    with open(path, "wb") as file:
        encoder = Encoder(file, settings, width=size[0], height=size[1], fps=(24, 1), device="cpu")
        for image in images:
            encoder.encode(image)
        encoder.close()
    return path


PIXELS = """async (k) => {
  const p = document.querySelector('nfv-player');
  await p.seek(k);
  return Array.from(p.renderer.pixels());
}"""


def agreement(page, path: Path) -> tuple[int, float]:
    """The largest difference in levels between the canvas and nfcodec's frames, and the share of pixels that differ."""
    worst, differing, pixels = 0, 0, 0
    with nfcodec.open(path, device="cpu") as stream:
        for k in range(len(stream)):
            ours = np.array(page.evaluate(PIXELS, k), np.uint8).reshape(stream.height, stream.width, 4)[:, :, :3]
            delta = np.abs(ours.astype(int) - stream.frame(k).astype(int)).max(axis=2)
            worst, differing, pixels = max(worst, int(delta.max())), differing + int((delta > 0).sum()), pixels + delta.size
    return worst, differing / pixels


def python_fps(path: Path, runs: int) -> float:
    """Median frames/s of nfcodec's decoder over every frame, front to back."""
    rates = []
    data = path.read_bytes()
    for _ in range(runs):
        with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
            began = time.perf_counter()
            for k in range(len(stream)):
                stream.frame(k)
            rates.append(len(stream) / (time.perf_counter() - began))
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="samples/bbb_calm_256x144.mp4")
    parser.add_argument("--sizes", default="128x72,352x288,640x360")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--iframe-iterations", type=int, default=100)
    parser.add_argument("--pframe-iterations", type=int, default=10)
    parser.add_argument("--stream", action="append", default=[], help="a finished stream to measure as well")
    parser.add_argument("--gpu", action="store_true", help="let Chromium use the machine's GPU instead of SwiftShader")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    folder = Path(tempfile.mkdtemp(prefix="web_fps_"))
    streams = [Path(p) for p in args.stream]
    for text in args.sizes.split(","):
        width, height = parse_size(text)
        assert width and height, f"size {text}: expected WxH"
        began = time.perf_counter()
        streams.append(encode_quick(args.clip, (width, height), args.frames, args.iframe_iterations,
                                    args.pframe_iterations, folder))
        print(f"encoded {streams[-1].name} in {time.perf_counter() - began:.1f} s", flush=True)
    server = make_server(streams, port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    chromium = shutil.which("chromium") or "chromium"
    flags = [] if args.gpu else ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
    print(f"\n{'stream':<26} {'size':>8} {'frames':>6} {'python':>8} {'js decode':>10} {'gl render':>10} "
          f"{'js play':>8}   (frames/s, median of {args.runs})   canvas against nfcodec")
    renderer = "?"
    with sync_playwright() as driver:
        browser = driver.chromium.launch(executable_path=chromium, args=flags)
        version = browser.version
        for path in streams:
            with nfcodec.open(path, device="cpu") as stream:
                width, height, count = stream.width, stream.height, len(stream)
            page = browser.new_page(device_scale_factor=1, viewport={"width": max(800, width + 40), "height": height + 200})
            page.goto(f"{player_url(server)}?src=streams/{path.name}")
            page.wait_for_function("() => document.querySelector('nfv-player').shown === 0", timeout=120_000)
            result = page.evaluate(MEASURE, {"runs": args.runs})
            renderer = result["renderer"]
            worst, share = agreement(page, path)
            print(f"{path.name:<26} {f'{width}x{height}':>8} {count:>6} {python_fps(path, args.runs):>8.1f} "
                  f"{result['decode']:>10.1f} {result['render']:>10.1f} {result['play']:>8.1f}   "
                  f"at most {worst} level(s), {share:.4%} of pixels differ", flush=True)
            page.close()
        browser.close()
    server.shutdown()
    print(f"\nChromium {version}; WebGL renderer: {renderer}")
    shutil.rmtree(folder)


if __name__ == "__main__":
    main()
