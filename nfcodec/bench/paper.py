"""Replicating the paper's image-pair table and its video experiment on a sample clip.

Image pair: a base field is fitted to frame A; frame B is then encoded as a
LoRA update at ranks 1, 4, 8, 16, 32 and 64, as full fine-tuning (every weight
trainable), and as the rank-r truncated SVD of full fine-tuning's weight
difference (the paper's post hoc baseline). The paper trains LoRA with Adam at
5e-3 and full fine-tuning at 1e-4 (its section 7); both run here with those
rates, full-batch, for the same step budget, stopped early by the same
improvement threshold.

Video: a sequential encode over 100+ frames at fixed ranks, reporting per-frame
PSNR, mean ± std, and the drift from the first 10 frames to the last 10.
"""

from __future__ import annotations

import io
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..encoder import Encoder, EncodeSettings, Preset, Schedule, fit_base, fit_full, fit_lora, frame_generator, psnr
from ..field import LoRA, factorize, field_of, frame_extent, frame_pixels, merge
from ..format import parameter_count
from ..media import read_frames

RANKS = (1, 4, 8, 16, 32, 64)
#: The paper's learning rates (section 7), constant, with its improvement-based stop.
LORA_LR, FULL_LR = 5e-3, 1e-4
#: The paper's main image table (its Figure 8): rank -> (parameters, % of full fine-tuning, mean PSNR over 8 scenes).
PAPER_TABLE = {
    1: ("3.1 k", 0.9, 34.2), 4: ("12.4 k", 3.6, 38.0), 8: ("23.8 k", 7.0, 39.6), 16: ("46.7 k", 13.7, 40.9),
    32: ("92.4 k", 27.1, 42.0), 64: ("176.7 k", 51.9, 42.7), "FT": ("340.4 k", 100.0, 42.2),
}


@dataclass(frozen=True)
class Row:
    method: str
    parameters: int
    percent_of_full: float
    psnr: float
    steps: int
    seconds: float


def _lora_parameters(weights: list[torch.Tensor], rank: int) -> int:
    return sum(rank * (w.shape[0] + w.shape[1]) for w in weights)


def image_pair(clip: str, first: int, second: int, preset: Preset, steps: int = 300, ranks: Sequence[int] = RANKS,
               seed: int = 0, device: str = "cpu") -> tuple[list[Row], float]:
    """The image-pair table; also returns the base field's PSNR on frame A.

    The base is fitted with ``preset``'s I-frame schedule; every update gets
    ``steps`` steps at most, at the paper's learning rates.
    """
    lora_schedule = Schedule(lr=LORA_LR, max_iterations=steps, patience=50, tolerance=1e-4, final_lr=1.0)
    full_schedule = replace(lora_schedule, lr=FULL_LR)
    a, b = (next(read_frames(clip, None, k, 1)) for k in (first, second))
    height, width = a.shape[:2]
    extent = frame_extent(width, height)
    pixels = frame_pixels(preset.architecture, width, height, extent, torch.device(device))

    def target(image: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(image).reshape(-1, 3).to(device, torch.float32) / 255.0

    def score(weights: list[torch.Tensor]) -> float:
        return psnr(field_of(preset.architecture, weights, extent).render(width, height), b)

    base, _ = fit_base(pixels, target(a), preset.iframe, frame_generator(seed, 0))
    base_psnr = psnr(field_of(preset.architecture, base, extent).render(width, height), a)
    full = parameter_count(preset.architecture, width, height)
    rows = [Row("base on B", 0, 0.0, score(base), 0, 0.0)]
    for rank in ranks:
        began = time.perf_counter()
        lora, _, steps = fit_lora(pixels, target(b), base, rank, lora_schedule, frame_generator(seed, 1))
        params = _lora_parameters(base, rank)
        rows.append(Row(f"LoRA r={rank}", params, 100 * params / full, score(merge(base, lora)), steps,
                        time.perf_counter() - began))
    began = time.perf_counter()
    tuned, steps = fit_full(pixels, target(b), base, full_schedule, frame_generator(seed, 1))
    rows.append(Row("full fine-tuning", full, 100.0, score(tuned), steps, time.perf_counter() - began))
    for rank in ranks:
        factors = [factorize(t - w, rank) for t, w in zip(tuned, base)]
        svd = LoRA([a for a, _ in factors], [b for _, b in factors], rank)
        params = _lora_parameters(base, rank)
        rows.append(Row(f"SVD of FT r={rank}", params, 100 * params / full, score(merge(base, svd)), 0, 0.0))
    return rows, base_psnr


def sequence(clip: str, frames: int, settings: EncodeSettings, device: str = "auto") -> dict:
    """A sequential encode of ``frames`` frames under ``settings`` (a fixed rank): per-frame PSNR and drift."""
    images = list(read_frames(clip, None, 0, frames))
    height, width = images[0].shape[:2]
    began = time.perf_counter()
    encoder = Encoder(io.BytesIO(), settings, width=width, height=height, fps=(25, 1), device=device)
    scores = [report.psnr for image in images for report in encoder.encode(image)] + [r.psnr for r in encoder.flush()]
    return {
        "rank": settings.rank, "frames": len(scores), "psnr": [round(s, 3) for s in scores],
        "mean": float(np.mean(scores)), "std": float(np.std(scores)),
        "first10": float(np.mean(scores[:10])), "last10": float(np.mean(scores[-10:])),
        "bytes": encoder.bytes_written, "seconds": time.perf_counter() - began,
    }
