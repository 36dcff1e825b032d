"""The encoder: fits an I-frame network, then one LoRA per P-frame, and writes the stream.

Frame 0 is an I-frame, a base network overfit to it (:func:`fit_base`). Every
later frame is a P-frame (:func:`fit_lora`): LoRA factors trained on top of
its reference network, the previous frame's (``sequential``) or frame 0's
(``independent``). The reference is always the network the decoder will
rebuild from the stream, so encoder and decoder never drift apart.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace
from typing import BinaryIO, Callable

import numpy as np
import torch

from . import __version__
from .errors import MediaError, OutputExistsError, SettingsError
from .field import (
    LoRA,
    NeuralField,
    adapted_mlp,
    frame_extent,
    grid_features,
    init_lora,
    init_weights,
    keep_freed_memory,
    merge,
    mlp,
    resolve_device,
)
from .format import Architecture, Header, IFrame, PFrame, StreamWriter
from .format.records import MAX_RANK, MODES
from .media import fit_size, probe, read_frames


@dataclass(frozen=True)
class Schedule:
    """How one fit runs: Adam at ``lr`` with cosine decay to ``lr * final_lr``
    over ``max_steps``, stopped early once the mean loss of a window of
    ``patience`` steps improves on the window before by less than ``tolerance``
    (relative), but never before ``min_steps``. ``batch_size`` pixels are drawn
    at random per step; ``None`` trains on every pixel each step."""

    lr: float
    max_steps: int
    min_steps: int = 0
    patience: int = 25
    tolerance: float = 1e-3
    final_lr: float = 0.05
    batch_size: int | None = None


@dataclass(frozen=True)
class Preset:
    """A named architecture with the schedules that fit its I- and P-frames."""

    name: str
    architecture: Architecture
    iframe: Schedule
    pframe: Schedule
    description: str


PRESETS: dict[str, Preset] = {
    preset.name: preset
    for preset in (
        Preset(
            "draft",
            Architecture(frequencies=8, hidden_width=32, hidden_layers=2),
            Schedule(lr=5e-3, max_steps=300, min_steps=50),
            Schedule(lr=1e-2, max_steps=40, min_steps=10),
            "tiny network, few steps, for previews and tests",
        ),
        Preset(
            "default",
            Architecture(frequencies=10, hidden_width=128, hidden_layers=4),
            Schedule(lr=2e-3, max_steps=1000, min_steps=300, tolerance=5e-4),
            Schedule(lr=1.5e-2, max_steps=70, min_steps=25, tolerance=2e-3),
            "width 128, 4 hidden layers, L = 10, for low-res clips in minutes on a CPU",
        ),
        Preset(
            "paper",
            Architecture(frequencies=10, hidden_width=256, hidden_layers=6),
            Schedule(lr=1e-4, max_steps=30000, min_steps=1000, patience=250, tolerance=1e-4, final_lr=1.0,
                     batch_size=1 << 18),
            Schedule(lr=5e-3, max_steps=30000, min_steps=1000, patience=250, tolerance=1e-4, final_lr=1.0,
                     batch_size=1 << 18),
            "the paper's video setup: width 256, 6 hidden layers, L = 10, its learning rates",
        ),
    )
}


@dataclass(frozen=True)
class FrameReport:
    """What encoding one frame gave: its kind, quality, size and cost."""

    frame: int
    kind: str
    psnr: float
    bytes: int
    steps: int
    seconds: float


def psnr(decoded: np.ndarray, source: np.ndarray) -> float:
    """PSNR in dB between two uint8 images (infinite when they are equal)."""
    mse = float(np.mean((decoded.astype(np.float64) - source.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def frame_generator(seed: int, frame: int) -> torch.Generator:
    """The random source of one frame's fit: depends on the seed and the frame only,
    so any frame can be re-encoded alone and give the same bytes."""
    return torch.Generator().manual_seed(seed * 1_000_003 + frame)


def _optimize(
    params: list[torch.Tensor],
    loss_of: Callable[[torch.Tensor | None], torch.Tensor],
    pixels: int,
    schedule: Schedule,
    generator: torch.Generator,
    device: torch.device,
) -> int:
    """Run Adam on ``params`` per ``schedule``; return the number of steps taken.

    ``loss_of(rows)`` gives the loss on pixel rows ``rows`` (``None``: all pixels).
    """
    optimizer = torch.optim.Adam(params, lr=schedule.lr)
    floor = schedule.lr * schedule.final_lr
    batched = schedule.batch_size is not None and schedule.batch_size < pixels
    window = torch.zeros((), device=device)
    previous = math.inf
    for step in range(schedule.max_steps):
        progress = step / max(schedule.max_steps - 1, 1)
        for group in optimizer.param_groups:
            group["lr"] = floor + (schedule.lr - floor) * 0.5 * (1 + math.cos(math.pi * progress))
        rows = torch.randint(pixels, (schedule.batch_size,), generator=generator).to(device) if batched else None
        loss = loss_of(rows)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        window += loss.detach()
        if (step + 1) % schedule.patience == 0:
            current = float(window) / schedule.patience
            window.zero_()
            if step + 1 >= schedule.min_steps and previous - current < schedule.tolerance * previous:
                return step + 1
            previous = current
    return schedule.max_steps


def _mse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return torch.mean((prediction - target) ** 2)


def _loss(forward: Callable[[torch.Tensor], torch.Tensor], features: torch.Tensor, target: torch.Tensor):
    """The MSE of ``forward`` on all pixel rows, or on the rows asked for."""

    def loss_of(rows: torch.Tensor | None) -> torch.Tensor:
        if rows is None:
            return _mse(forward(features), target)
        return _mse(forward(features[rows]), target[rows])

    return loss_of


def fit_base(
    features: torch.Tensor,
    target: torch.Tensor,
    architecture: Architecture,
    schedule: Schedule,
    generator: torch.Generator,
) -> tuple[list[torch.Tensor], int]:
    """Overfit a fresh network to ``target`` (N, 3) at encoded pixels ``features``.

    Returns the layer weights and the number of steps taken.
    """
    weights = [w.requires_grad_() for w in init_weights(architecture, generator, features.device)]
    steps = _optimize(
        weights, _loss(lambda x: mlp(weights, x), features, target), len(target), schedule, generator, features.device
    )
    return [w.detach() for w in weights], steps


def fit_lora(
    features: torch.Tensor,
    target: torch.Tensor,
    weights: list[torch.Tensor],
    rank: int,
    schedule: Schedule,
    generator: torch.Generator,
) -> tuple[LoRA, int]:
    """Train rank-``rank`` factors on every layer of the frozen ``weights`` towards ``target``.

    Returns the factors and the number of steps taken.
    """
    lora = init_lora(weights, rank, generator)
    steps = _optimize(
        lora.parameters(),
        _loss(lambda x: adapted_mlp(weights, lora, x), features, target),
        len(target),
        schedule,
        generator,
        features.device,
    )
    return LoRA([a.detach() for a in lora.lora_A], [b.detach() for b in lora.lora_B], rank), steps


class Encoder:
    """Encodes frames one at a time into an .nfv stream written to ``file``.

    Each call of :meth:`encode` fits one frame, writes its record (flushed to
    ``file`` at once) and returns a :class:`FrameReport`; :meth:`close` writes
    the index.
    """

    def __init__(
        self,
        file: BinaryIO,
        *,
        width: int,
        height: int,
        fps: tuple[int, int],
        preset: Preset,
        mode: str = "sequential",
        rank: int = 16,
        seed: int = 0,
        device: str = "auto",
    ) -> None:
        if mode not in MODES:
            raise SettingsError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if not 1 <= rank <= MAX_RANK:
            raise SettingsError(f"rank must be in [1, {MAX_RANK}], got {rank}")
        self.preset = preset
        self.seed = seed
        self.device = resolve_device(device)
        keep_freed_memory()
        self.header = Header(
            width=width,
            height=height,
            fps=fps,
            mode=mode,
            rank=rank,
            architecture=preset.architecture,
            encoder=f"nfcodec {__version__}",
        )
        self._writer = StreamWriter(file, self.header)
        self._extent = frame_extent(width, height)
        self._features = grid_features(width, height, self._extent, preset.architecture.frequencies, self.device)
        self._base: list[torch.Tensor] | None = None
        self._previous: list[torch.Tensor] | None = None

    @property
    def frames(self) -> int:
        """Number of frames written so far."""
        return len(self._writer.entries)

    def encode(self, image: np.ndarray) -> FrameReport:
        """Fit and write the next frame; ``image`` is (H, W, 3) uint8 RGB at the stream size."""
        h, w = self.header.height, self.header.width
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            raise SettingsError(f"frame {self.frames}: expected a ({h}, {w}, 3) uint8 image, got {image.shape} {image.dtype}")
        start = time.perf_counter()
        frame = self.frames
        generator = frame_generator(self.seed, frame)
        target = torch.from_numpy(image).to(self.device).reshape(-1, 3).to(torch.float32) / 255.0
        if self._base is None:
            weights, steps = fit_base(self._features, target, self.header.architecture, self.preset.iframe, generator)
            record: IFrame | PFrame = IFrame(frame, [t.cpu().numpy() for t in weights])
            self._base = weights
        else:
            reference = self._previous if self.header.mode == "sequential" else self._base
            ref = frame - 1 if self.header.mode == "sequential" else 0
            lora, steps = fit_lora(self._features, target, reference, self.header.rank, self.preset.pframe, generator)
            weights = merge(reference, lora, f"frame {frame}")
            record = PFrame(
                frame,
                ref,
                lora.rank,
                [a.cpu().numpy() for a in lora.lora_A],
                [b.cpu().numpy() for b in lora.lora_B],
            )
        entry = self._writer.write_frame(record)
        self._previous = weights
        decoded = NeuralField(self.header.architecture, weights, self._extent).render(w, h)
        return FrameReport(frame, record.type, psnr(decoded, image), entry.size, steps, time.perf_counter() - start)

    def close(self) -> None:
        """Finish the stream: write the index and footer."""
        self._writer.close()


def with_steps(preset: Preset, iframe_steps: int | None = None, pframe_steps: int | None = None) -> Preset:
    """``preset`` with its step budgets replaced where given."""
    iframe, pframe = preset.iframe, preset.pframe
    for steps in (iframe_steps, pframe_steps):
        if steps is not None and steps < 1:
            raise SettingsError(f"a step budget must be at least 1, got {steps}")
    if iframe_steps is not None:
        iframe = replace(iframe, max_steps=iframe_steps, min_steps=min(iframe.min_steps, iframe_steps))
    if pframe_steps is not None:
        pframe = replace(pframe, max_steps=pframe_steps, min_steps=min(pframe.min_steps, pframe_steps))
    return replace(preset, iframe=iframe, pframe=pframe)


@dataclass(frozen=True)
class EncodeSummary:
    """The totals of an encode, as the CLI prints them."""

    frames: int
    total_bytes: int
    iframe_bytes: list[int]
    pframe_bytes: list[int]
    psnr: list[float]
    seconds: float

    @property
    def mean_psnr(self) -> float:
        return float(np.mean(self.psnr)) if self.psnr else math.nan

    @property
    def min_psnr(self) -> float:
        return float(np.min(self.psnr)) if self.psnr else math.nan


def encode_file(
    source: str,
    output: str,
    *,
    preset: Preset,
    mode: str = "sequential",
    rank: int = 16,
    size: tuple[int | None, int | None] = (None, None),
    start: int | float = 0,
    frames: int | None = None,
    seed: int = 0,
    device: str = "auto",
    overwrite: bool = False,
    on_frame: Callable[[FrameReport, int | None], None] | None = None,
) -> EncodeSummary:
    """Encode the video file ``source`` into the stream file ``output``.

    Frames are read through PyAV and resized to ``size`` (a missing side
    keeps the aspect ratio). Each frame is on disk as soon as it is encoded;
    ``on_frame(report, total)`` is called after each (``total`` may be None
    when the clip's length is unknown). An existing ``output`` is refused
    unless ``overwrite``.
    """
    if frames is not None and frames < 1:
        raise SettingsError(f"frames must be at least 1, got {frames}")
    info = probe(source)
    width, height = fit_size((info.width, info.height), size)
    first = start if isinstance(start, int) else round(start * float(info.fps))
    total = info.frames - first if info.frames is not None else None
    if frames is not None:
        total = frames if total is None else min(frames, total)
    fps = (info.fps.numerator, info.fps.denominator)
    began = time.perf_counter()
    reports: list[FrameReport] = []
    try:
        file = open(output, "wb" if overwrite else "xb")
    except FileExistsError:
        raise OutputExistsError(f"{output}: already exists (pass --force to overwrite it)") from None
    except OSError as exc:
        raise MediaError(f"{output}: cannot write the stream here ({exc.strerror})") from None
    encoder = None
    try:
        with file:
            encoder = Encoder(file, width=width, height=height, fps=fps, preset=preset, mode=mode, rank=rank, seed=seed, device=device)
            for image in read_frames(source, (width, height), start, frames):
                reports.append(encoder.encode(image))
                if on_frame is not None:
                    on_frame(reports[-1], total)
            if not reports:
                raise MediaError(f"{source}: no frames to encode from start {start}")
            encoder.close()
            total_bytes = file.tell()
    except BaseException:
        if encoder is None or encoder.frames == 0:  # nothing worth keeping; written frames stay readable
            os.remove(output)
        raise
    return EncodeSummary(
        frames=len(reports),
        total_bytes=total_bytes,
        iframe_bytes=[r.bytes for r in reports if r.kind == IFrame.type],
        pframe_bytes=[r.bytes for r in reports if r.kind == PFrame.type],
        psnr=[r.psnr for r in reports],
        seconds=time.perf_counter() - began,
    )
