"""Frames of any size in bounded time: progress inside a fit, the duration estimate, batches of
whole rows for the latent field past LARGE_BATCH pixels."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nfcodec import Encoder, EncodeSettings, SettingsError
from nfcodec.cli import LONG_ENCODE_S, _Progress, cli
from nfcodec.encoder import PRESETS, EncodeEstimate, FitProgress, Schedule, fit_base, psnr
from nfcodec.encoder.presets import LARGE_BATCH
from nfcodec.field import frame_extent, frame_pixels
from nfcodec.media import read_frames

from ..conftest import BBB_CALM, SYNTHETIC

ROOT = Path(__file__).resolve().parents[2]
#: The most seconds the issue allows the terminal to go without a status update.
MAX_SILENCE_S = 5.0


@pytest.mark.slow
def test_a_real_encode_never_leaves_the_terminal_silent():
    """An I-frame of the default preset on 800 steps runs 1840 with its two trials of 120 and its
    rounded phase of 800, its context model's two draws of 1000 counted among them (3840):
    its fits must report while they run, not only once the frame is done (the test takes about 20 s here)."""
    args = [sys.executable, "-m", "nfcodec", "encode", str(BBB_CALM), "-o", "-", "--frames", "2", "--iframe-steps", "800"]
    began = time.monotonic()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    arrivals = [(time.monotonic() - began, line) for line in proc.stderr]
    assert proc.wait(timeout=300) == 0, arrivals
    lines = [line for _, line in arrivals]
    assert lines[0].startswith("nfcodec: estimate: about ")
    steps = [line for line in lines if re.search(r"frame 1/2 I iteration \d+/3840 fit +\d+\.\d\d dB", line)]
    assert len(steps) >= 2, lines
    gaps = np.diff([t for t, _ in arrivals])
    assert max(gaps) <= MAX_SILENCE_S, list(zip(gaps, lines))


def test_quiet_encodes_print_only_the_summary(tmp_path):
    result = CliRunner().invoke(cli, ["encode", str(SYNTHETIC), "-o", str(tmp_path / "q.nfv"), "-q", "--preset",
                                      "draft", "--size", "32x24", "--frames", "2", "--iframe-steps", "20"])
    assert result.exit_code == 0, result.output
    assert result.output.count("\n") == 1 and "2 frames" in result.output


def test_a_long_encode_is_announced_with_the_ways_out(capsys):
    progress = _Progress(quiet=False)
    progress.started(EncodeEstimate(first=0, frames=50, iframes=1, iframe_iterations=1100, pframe_iterations=165,
                                    iframe_iteration_s=0.5, pframe_iteration_s=0.4, render_s=0.2))
    line = capsys.readouterr().err
    assert line.count("\n") == 1 and "over 10 minutes" in line
    assert "--size" in line and "--preset draft" in line and "--device cuda" in line
    short = EncodeEstimate(0, 3, 1, 100, 10, 0.01, 0.01, 0.01)
    assert short.seconds < LONG_ENCODE_S
    progress.started(short)
    assert "minutes" not in capsys.readouterr().err
    _Progress(quiet=True).started(short)
    assert capsys.readouterr().err == ""


def test_the_estimate_counts_each_kind_of_frame(tmp_path):
    with open(tmp_path / "e.nfv", "wb") as file:
        encoder = Encoder(file, EncodeSettings(preset="draft", keyint=3), width=32, height=24, fps=(24, 1), device="cpu")
        estimate = encoder.estimate(7)
    assert (estimate.frames, estimate.iframes) == (7, 3)
    assert (estimate.iframe_iterations, estimate.pframe_iterations) == (330, 44)  # the budgets and their rounded phase
    assert estimate.iframe_iteration_s > 0 and estimate.pframe_iteration_s > 0 and estimate.render_s > 0
    assert estimate.seconds == pytest.approx(3 * estimate.frame_seconds("iframe") + 4 * estimate.frame_seconds("pframe"))
    assert encoder.estimate(None).seconds is None
    assert estimate.model_s == 0  # the draft preset's field has no context model


def test_the_estimate_counts_an_iframe_s_context_model():
    """The default field at 128x72 fits a model after each I-frame: the estimate's I-frames count it, P-frames not."""
    with open(os.devnull, "wb") as file:
        encoder = Encoder(file, EncodeSettings(), width=128, height=72, fps=(24, 1), device="cpu")
        estimate = encoder.estimate(2)
    assert estimate.model_s > 0
    fits = [estimate.iterations(kind) * estimate.iteration_seconds(kind) + estimate.render_s for kind in ("iframe", "pframe")]
    assert estimate.frame_seconds("iframe") == pytest.approx(fits[0] + estimate.model_s)
    assert estimate.frame_seconds("pframe") == pytest.approx(fits[1])


def test_fits_report_every_step_without_changing_a_byte(tmp_path):
    frames = list(read_frames(str(SYNTHETIC), (32, 24), 0, 2))
    settings = EncodeSettings(preset="draft", iframe_iterations=30, pframe_iterations=5)
    streams, seen = [], []
    for on_iteration in (None, seen.append):
        with open(tmp_path / f"s{len(streams)}.nfv", "wb") as file:
            encoder = Encoder(file, settings, width=32, height=24, fps=(24, 1), device="cpu")
            encoder.fitter.on_iteration = on_iteration
            for image in frames:
                encoder.encode(image)
            encoder.close()
        streams.append((tmp_path / f"s{len(streams)}.nfv").read_bytes())
    assert streams[0] == streams[1]
    assert all(isinstance(p, FitProgress) for p in seen)
    iframe = [p for p in seen if p.kind == "iframe"]
    assert [p.iteration for p in iframe] == list(range(1, len(iframe) + 1)) and iframe[-1].iteration == iframe[-1].iterations
    assert {p.frame for p in seen} == {0, 1} and all(np.isfinite(p.psnr) for p in seen)


def test_latent_batches_are_whole_rows_and_read_as_rendering_does():
    arch = PRESETS["default"].architecture
    pixels = frame_pixels(arch, 40, 30, frame_extent(40, 30), torch.device("cpu"))
    matrices = pixels.fresh(torch.Generator().manual_seed(0))
    matrices = [m + 0.1 * torch.randn(m.shape, generator=torch.Generator().manual_seed(i)) for i, m in enumerate(matrices)]
    rows = pixels.sample(200, torch.Generator().manual_seed(1))
    assert rows.numel() == 5 * 40  # 200 pixels: five whole rows of 40
    lines = rows.view(5, 40)
    assert (lines[:, 1:] - lines[:, :-1] == 1).all() and (lines[:, 0] % 40 == 0).all()
    assert len(set((lines[:, 0] // 40).tolist())) == 5
    torch.testing.assert_close(pixels.colours(matrices, rows), pixels.colours(matrices)[rows])
    with pytest.raises(SettingsError, match="whole image rows"):
        pixels.colours(matrices, torch.tensor([0, 5, 7]))


@pytest.mark.slow
def test_a_batched_latent_fit_learns():
    """Past LARGE_BATCH pixels the latent field trains on row batches (a small batch stands in
    here): a quarter of the rows a step still fits the frame."""
    image = next(read_frames(str(BBB_CALM), (128, 72), 0, 1))
    target = torch.from_numpy(image).reshape(-1, 3).float() / 255
    pixels = frame_pixels(PRESETS["default"].architecture, 128, 72, frame_extent(128, 72), torch.device("cpu"))
    schedule = Schedule(lr=3e-2, max_iterations=300, min_iterations=300, batch_size=128 * 18)
    weights = fit_base(pixels, target, schedule, torch.Generator().manual_seed(3))[0]
    decoded = pixels.colours(weights).clamp(0, 1).mul(255).round().reshape(72, 128, 3).to(torch.uint8).numpy()
    assert psnr(decoded, image) > 25.0


@pytest.mark.slow
def test_a_frame_past_large_batch_encodes_to_the_same_bytes_every_run(tmp_path):
    """320x240 is past LARGE_BATCH: its fits draw row batches of 2^16 pixels, products and
    gathers large enough for the kernels to split work between threads (indexing's gradient
    once added with atomics from several threads, in a different order each run). The fits
    run on the caller's count, two threads' worth of pixels here, and must round the same on it
    as on one thread (the Python API's torch.set_num_threads)."""
    image = next(read_frames(str(BBB_CALM), (320, 240), 0, 1))
    settings = EncodeSettings(iframe_iterations=40, pframe_iterations=3)
    streams = []
    threads = torch.get_num_threads()
    try:
        for count in (max(2, threads), 1, max(2, threads)):
            torch.set_num_threads(count)
            out = tmp_path / f"t{len(streams)}.nfv"
            with open(out, "wb") as file:
                encoder = Encoder(file, settings, width=320, height=240, fps=(25, 1), device="cpu")
                encoder.encode(image)
                encoder.encode(image)
                encoder.close()
            streams.append(out.read_bytes())
    finally:
        torch.set_num_threads(threads)
    assert streams[0] == streams[1] == streams[2]


def test_the_presets_bound_every_fit_past_large_batch():
    for name in ("default", "draft", "mlp"):
        preset = PRESETS[name]
        for schedule in (preset.iframe, preset.pframe):
            large = schedule.for_pixels(1280 * 720)
            assert large.batch_size is not None and large.batch_size <= LARGE_BATCH, (name, large)
    assert PRESETS["default"].iframe.for_pixels(128 * 72).batch_size is None  # small frames: every pixel


def test_the_default_fits_see_noise_on_every_pixel_and_none_on_batches(monkeypatch):
    """Noise before the rounded phase was measured on frames under LARGE_BATCH only (docs/notes.md#noise)."""
    import nfcodec.encoder.rate as rate

    seen: list[bool] = []
    view = rate.RatedTensors.view
    monkeypatch.setattr(rate.RatedTensors, "view", lambda self, flat, rounding, noise=None: (
        seen.append(noise is not None), view(self, flat, rounding, noise))[1])
    preset = PRESETS["default"]
    for width, height, noisy in ((64, 36, True), (320, 210, False)):
        settings = EncodeSettings(iframe_iterations=2, pframe_iterations=2, bframes=0, rank=1)
        encoder = Encoder(io.BytesIO(), settings, width=width, height=height, fps=(25, 1), device="cpu")
        frames = list(read_frames(str(BBB_CALM), (width, height), 0, 2))
        seen.clear()
        for frame in frames:
            encoder.encode(frame)
        encoder.close()
        assert seen and set(seen) == {noisy}, (width, height)
    assert preset.iframe.noise and preset.pframe.noise and not PRESETS["draft"].pframe.noise
