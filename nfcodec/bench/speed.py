"""Speed against the machine's ceiling: the float32 matmul rate.

Training and rendering are dense matrix products, so the measured rate of a
large float32 matmul on the device is the ceiling. FLOPs are twice the
multiply-adds per pixel that each field kind counts from its shapes
(:class:`~nfcodec.field.FrequencyKind`, :class:`~nfcodec.field.LatentKind`:
ReLU, bias and the frequency encoding are left out, so the fractions slightly
understate the work done).

The paper's training loop, for the side-by-side comparison, is its public
code's: Adam at a constant 5e-3 on random batches of 2^18 pixels (drawn with
replacement), 7000 warm-up steps before its patience-based stop can act.
"""

from __future__ import annotations

import io
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import replace
from typing import cast

import numpy as np
import torch

from ..decoder import Stream
from ..decoder import open as open_stream
from ..encoder import PRESETS, Encoder, EncodeSettings, Preset, Schedule, fit_base, fit_lora, frame_generator, psnr
from ..errors import MediaError
from ..field import FramePixels, LoRA, field_of, frame_extent, frame_pixels, init_lora, kind_of, resolve_device
from ..format import FieldArchitecture
from ..media import read_frames


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_seconds(work: Callable[[], object], device: torch.device, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        _sync(device)
        began = time.perf_counter()
        work()
        _sync(device)
        times.append(time.perf_counter() - began)
    return statistics.median(times)


def matmul_ceiling(device: torch.device, size: int = 2048, repeats: int = 9) -> float:
    """GFLOP/s of a ``size``-square float32 matmul on ``device``: median of ``repeats``."""
    a, b = (torch.randn(size, size, device=device) for _ in range(2))
    a @ b  # warm-up
    return 2 * size**3 / _median_seconds(lambda: a @ b, device, repeats) / 1e9


def render_flops(arch: FieldArchitecture) -> float:
    """FLOPs per rendered pixel: twice the field kind's multiply-adds."""
    return 2 * kind_of(arch).render_macs()


def iframe_step_flops(arch: FieldArchitecture) -> float:
    """FLOPs per pixel of an I-frame training step of ``arch``."""
    return 2 * kind_of(arch).iframe_step_macs()


def pframe_step_flops(arch: FieldArchitecture, rank: int) -> float:
    """FLOPs per pixel of a P-frame training step of ``arch`` at ``rank``."""
    return 2 * kind_of(arch).pframe_step_macs(rank)


def _quick_stream(preset: str, images: list[np.ndarray], device: str) -> io.BytesIO:
    """A sequential stream of ``images`` (field and rank of ``preset``) fitted with one step per frame:
    decoding and seeking cost the same whatever the quality."""
    height, width = images[0].shape[:2]
    buffer = io.BytesIO()
    encoder = Encoder(buffer, EncodeSettings(preset=preset, iframe_iterations=1, pframe_iterations=1),
                      width=width, height=height, fps=(25, 1), device=device)
    for image in images:
        encoder.encode(image)
    encoder.close()
    return buffer


def _reopen(buffer: io.BytesIO, device: str) -> Stream:
    """A fresh :class:`~nfcodec.decoder.Stream` over the whole of ``buffer``: nothing cached."""
    buffer.seek(0)
    return open_stream(buffer, device=device)


def decoding(preset: str, images: list[np.ndarray], device: str, repeats: int = 5) -> dict:
    """Time front-to-back decoding of a stream of ``images`` at native size: frames/s and GFLOP/s of rendering."""
    height, width = images[0].shape[:2]
    buffer = _quick_stream(preset, images, device)
    target = resolve_device(device)

    def decode_all() -> None:
        with _reopen(buffer, device) as stream:
            for _ in stream:
                pass

    decode_all()  # warm-up: grid features cached, allocator primed
    seconds = _median_seconds(decode_all, target, repeats)
    fps = len(images) / seconds
    arch = PRESETS[preset].architecture
    return {"frames": len(images), "fps": fps, "macs_per_pixel": kind_of(arch).render_macs(),
            "gflops": fps * width * height * render_flops(arch) / 1e9}


def encoding(settings: EncodeSettings, images: list[np.ndarray], device: str, estimate: bool = False) -> dict:
    """Encode ``images`` (an I-frame, then P-frames) under ``settings``: seconds per frame kind,
    training GFLOP/s, the whole encode's seconds, mean PSNR and bytes, and with ``estimate``
    the duration the encoder estimated first (its timed steps left out of the seconds)."""
    height, width = images[0].shape[:2]
    encoder = Encoder(io.BytesIO(), settings, width=width, height=height, fps=(25, 1), device=device)
    figures = {"estimate_s": encoder.estimate(len(images)).seconds} if estimate else {}
    began = time.perf_counter()
    reports = [report for image in images for report in encoder.encode(image)] + encoder.flush()
    encoder.close()
    seconds = time.perf_counter() - began
    pixels = width * height
    arch, rank = settings.fits.architecture, cast(int, settings.rank)  # EncodeSettings resolves None to the preset's
    i_pixels, p_pixels = (_pixels_an_iteration(schedule, pixels) for schedule in (settings.fits.iframe, settings.fits.pframe))
    iframe, pframes = reports[0], reports[1:]
    p_seconds = sum(r.seconds for r in pframes)
    p_steps = sum(r.iterations for r in pframes)
    return {
        **figures, "seconds": seconds, "psnr": float(np.mean([r.psnr for r in reports])),
        "bytes": encoder.bytes_written,
        "iframe_s": iframe.seconds, "iframe_steps": iframe.iterations, "iframe_psnr": iframe.psnr,
        "iframe_gflops": iframe.iterations * i_pixels * iframe_step_flops(arch) / iframe.seconds / 1e9,
        "pframe_s": p_seconds / len(pframes) if pframes else math.nan,
        "pframe_steps": p_steps / len(pframes) if pframes else math.nan,
        "pframe_psnr": float(np.mean([r.psnr for r in pframes])) if pframes else math.nan,
        "pframe_gflops": p_steps * p_pixels * pframe_step_flops(arch, rank) / p_seconds / 1e9 if pframes else math.nan,
    }


def _pixels_an_iteration(schedule: Schedule, pixels: int) -> int:
    """The pixels an iteration of a fit under ``schedule`` sees in a frame of ``pixels``: all of them,
    or its batch once the frame outgrows it (whole rows for the latent field, so within a row of it)."""
    batch = schedule.for_pixels(pixels).batch_size
    return pixels if batch is None else min(pixels, batch)


def native(settings: EncodeSettings, clip: str, frames: int, device: str,
           size: tuple[int, int] | None = None) -> dict:
    """Encode ``frames`` frames of ``clip`` at its own size (or resized to ``size``) as ``nfcodec
    encode`` does (the duration estimated first): :func:`encoding`'s figures, with the clip's
    name and size."""
    images = list(read_frames(clip, size, 0, frames))
    if not images:
        raise MediaError(f"{clip}: no frames to encode")
    height, width = images[0].shape[:2]
    return {"clip": os.path.basename(clip), "width": width, "height": height, "frames": len(images),
            **encoding(settings, images, device, estimate=True)}


def seeking(preset: str, images: list[np.ndarray], device: str, repeats: int = 5) -> dict:
    """Time to decode the last frame of a sequential stream of ``images`` from a
    fresh open, against rendering one frame whose weights are known."""
    height, width = images[0].shape[:2]
    buffer = _quick_stream(preset, images, device)
    target = resolve_device(device)

    def seek() -> None:
        with _reopen(buffer, device) as stream:
            stream[-1]

    seek()
    with _reopen(buffer, device) as stream:
        field = stream.field(len(images) - 1)
        render = _median_seconds(lambda: field.render(width, height), target, repeats)
    return {"frames": len(images), "seek_last_s": _median_seconds(seek, target, repeats), "render_one_s": render}


def _paper_loop(pixels: FramePixels, target: torch.Tensor, weights: list[torch.Tensor], rank: int, goal: float,
                evaluate: Callable[[LoRA], float], time_cap: float, generator: torch.Generator) -> tuple[float, int, float]:
    """The paper's P-frame loop until its full-frame PSNR reaches ``goal`` or ``time_cap``
    seconds of training pass. Returns (training seconds, steps, PSNR reached);
    evaluations every 10 steps are not counted."""
    lora = init_lora(weights, rank, generator)
    optimizer = torch.optim.Adam(lora.parameters(), lr=5e-3)
    trained, steps, reached = 0.0, 0, -math.inf
    while trained < time_cap:
        _sync(pixels.device)
        began = time.perf_counter()
        for _ in range(10):
            rows = torch.randint(len(target), (1 << 18,), generator=generator).to(pixels.device)
            loss = torch.mean((pixels.adapted(weights, lora, rows) - target[rows]) ** 2)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        _sync(pixels.device)
        trained += time.perf_counter() - began
        steps += 10
        reached = evaluate(lora)
        if reached >= goal:
            break
    return trained, steps, reached


def training_race(clip: str, preset: Preset, rank: int, device: str, base_steps: int = 150,
                  cap_ratio: float = 12.0) -> dict:
    """Time for one P-frame to reach a stated PSNR: nfcodec's fit against the paper's loop,
    on the same two frames and base network, side by side. The paper's loop is
    stopped after ``cap_ratio`` times nfcodec's time if it has not reached the PSNR."""
    first, second = list(read_frames(clip, None, 0, 2))
    height, width = first.shape[:2]
    target_device = resolve_device(device)
    extent = frame_extent(width, height)
    arch = preset.architecture
    pixels = frame_pixels(arch, width, height, extent, target_device)

    def target(image: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(image).reshape(-1, 3).to(target_device, torch.float32) / 255.0

    base_schedule = replace(preset.iframe, max_iterations=base_steps, min_iterations=0, large=None)
    base, _ = fit_base(pixels, target(first), base_schedule, frame_generator(0, 0))

    def evaluate(lora: LoRA) -> float:
        with torch.no_grad():
            merged = [w + lora.delta_weight(i) for i, w in enumerate(base)]
        return psnr(field_of(arch, merged, extent).render(width, height), second)

    ours_began = time.perf_counter()
    lora, _, ours_steps = fit_lora(pixels, target(second), base, rank, preset.pframe, frame_generator(0, 1))
    _sync(target_device)
    ours_seconds = time.perf_counter() - ours_began
    ours_psnr = evaluate(lora)
    goal = math.floor(ours_psnr * 2) / 2  # the stated PSNR: what nfcodec reaches, rounded down to 0.5 dB
    paper_seconds, paper_steps, paper_psnr = _paper_loop(pixels, target(second), base, rank, goal, evaluate,
                                                         cap_ratio * ours_seconds, frame_generator(0, 1))
    return {"pixels": width * height, "goal_psnr": goal, "ours_s": ours_seconds, "ours_steps": ours_steps,
            "ours_psnr": ours_psnr, "paper_s": paper_seconds, "paper_steps": paper_steps, "paper_psnr": paper_psnr,
            "paper_reached": paper_psnr >= goal, "speedup": paper_seconds / ours_seconds}
