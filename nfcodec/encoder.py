"""The encoder: fits an I-frame network, then one LoRA per P-frame, and writes the stream.

Frame 0 is an I-frame, a base network overfit to it (:func:`fit_base`). Every
later frame is a P-frame (:func:`fit_lora`): LoRA factors trained on top of
its reference network, the previous frame's (``sequential``) or frame 0's
(``independent``). The reference is always the network the decoder will
rebuild from the stream, so encoder and decoder never drift apart.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass, replace
from typing import Any, BinaryIO, Callable

import numpy as np
import torch

from . import __version__
from .decoder import Stream
from .errors import MediaError, NotAStreamError, OutputExistsError, SettingsError, StreamError, TruncatedStreamError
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
from .format import DAMAGED, Architecture, Header, IFrame, PFrame, StreamWriter, hold_writer_lock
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
    ``file`` at once, and fsynced with ``durable``) and returns a
    :class:`FrameReport`; :meth:`close` writes the index. With ``keyint`` N,
    every N-th frame is an I-frame, so seeking and damage stop there.

    ``resume`` continues a partial stream that ``file`` holds (opened for
    reading and writing): the settings must be the ones it was started with,
    and encoding goes on after its last intact frame, from the networks the
    decoder rebuilds, so the result equals an uninterrupted encode.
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
        keyint: int | None = None,
        settings: dict[str, Any] | None = None,
        durable: bool = False,
        resume: Stream | None = None,
    ) -> None:
        if mode not in MODES:
            raise SettingsError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if not 1 <= rank <= MAX_RANK:
            raise SettingsError(f"rank must be in [1, {MAX_RANK}], got {rank}")
        if keyint is not None and keyint < 1:
            raise SettingsError(f"keyint must be at least 1, got {keyint}")
        self.preset = preset
        self.seed = seed
        self.keyint = keyint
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
            settings={
                "preset": preset.name,
                "iframe_steps": preset.iframe.max_steps,
                "pframe_steps": preset.pframe.max_steps,
                "seed": seed,
                "keyint": keyint or 0,
                **(settings or {}),
            },
        )
        self._extent = frame_extent(width, height)
        self._features = grid_features(width, height, self._extent, preset.architecture.frequencies, self.device)
        self._key: tuple[int, list[torch.Tensor]] | None = None
        self._previous: list[torch.Tensor] | None = None
        if resume is None:
            self._writer = StreamWriter(file, self.header, durable=durable)
        else:
            self._writer = self._continue(file, resume, durable)

    def _continue(self, file: BinaryIO, stream: Stream, durable: bool) -> StreamWriter:
        """Cut ``file`` after the last intact frame of ``stream`` and take up its networks."""
        differences = _header_differences(stream.header, self.header)
        if differences:
            raise SettingsError(f"{stream.name}: cannot resume with other settings ({'; '.join(differences)})")
        entries = stream.index
        intact = next((k for k, e in enumerate(entries) if e.kind == DAMAGED), len(entries))
        while intact > 0:
            try:
                self._previous = stream.weights(intact - 1)
                break
            except StreamError:  # damaged where only decoding could tell: resume before it
                intact -= 1
        if intact == 0:
            raise StreamError(f"{stream.name}: holds no intact frame to resume from")
        key = max(k for k in range(intact) if entries[k].kind == IFrame.type)
        self._key = (key, stream.weights(key))
        end = entries[intact - 1].offset + entries[intact - 1].size
        file.truncate(end)
        file.seek(end)
        return StreamWriter.continuing(file, self.header, entries[:intact], durable=durable)

    @property
    def frames(self) -> int:
        """Number of frames in the stream so far."""
        return len(self._writer.entries)

    @property
    def bytes_written(self) -> int:
        """Size of the stream so far, in bytes (whole, once closed)."""
        return self._writer.size

    def _starts_group(self, frame: int) -> bool:
        return self._key is None or (self.keyint is not None and frame % self.keyint == 0)

    def encode(self, image: np.ndarray) -> FrameReport:
        """Fit and write the next frame; ``image`` is (H, W, 3) uint8 RGB at the stream size."""
        h, w = self.header.height, self.header.width
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            raise SettingsError(f"frame {self.frames}: expected a ({h}, {w}, 3) uint8 image, got {image.shape} {image.dtype}")
        start = time.perf_counter()
        frame = self.frames
        generator = frame_generator(self.seed, frame)
        target = torch.from_numpy(image).to(self.device).reshape(-1, 3).to(torch.float32) / 255.0
        if self._starts_group(frame):
            weights, steps = fit_base(self._features, target, self.header.architecture, self.preset.iframe, generator)
            record: IFrame | PFrame = IFrame(frame, [t.cpu().numpy() for t in weights])
            self._key = (frame, weights)
        else:
            assert self._key is not None and self._previous is not None
            sequential = self.header.mode == "sequential"
            reference = self._previous if sequential else self._key[1]
            ref = frame - 1 if sequential else self._key[0]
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


def _header_differences(found: Header, wanted: Header) -> list[str]:
    """What differs between a partial stream's header and the one asked for, in words."""
    differences = []
    for name in ("width", "height", "fps", "mode", "rank", "architecture", "dtype", "encoder"):
        if getattr(found, name) != getattr(wanted, name):
            differences.append(f"{name} is {getattr(found, name)}, asked for {getattr(wanted, name)}")
    for key in sorted(set(found.settings) | set(wanted.settings)):
        if found.settings.get(key) != wanted.settings.get(key):
            differences.append(f"{key} is {found.settings.get(key)!r}, asked for {wanted.settings.get(key)!r}")
    return differences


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
    """The totals of an encode, as the CLI prints them (``resumed_at`` > 0 when
    an encode was resumed: the lists then cover only the frames encoded now)."""

    frames: int
    total_bytes: int
    iframe_bytes: list[int]
    pframe_bytes: list[int]
    psnr: list[float]
    seconds: float
    resumed_at: int = 0

    @property
    def mean_psnr(self) -> float:
        return float(np.mean(self.psnr)) if self.psnr else math.nan

    @property
    def min_psnr(self) -> float:
        return float(np.min(self.psnr)) if self.psnr else math.nan


def partial_path(output: str) -> str:
    """Where an encode writes ``output`` until it finishes: ``output + ".part"``.

    A finished stream only ever appears under its final name by an atomic
    rename, so a crash never leaves a broken file there.
    """
    return output + ".part"


def encode_file(
    source: str,
    output: str | BinaryIO,
    *,
    preset: Preset,
    mode: str = "sequential",
    rank: int = 16,
    size: tuple[int | None, int | None] = (None, None),
    start: int | float = 0,
    frames: int | None = None,
    seed: int = 0,
    device: str = "auto",
    keyint: int | None = None,
    overwrite: bool = False,
    resume: bool = False,
    on_frame: Callable[[FrameReport, int | None], None] | None = None,
) -> EncodeSummary:
    """Encode the video file ``source`` into the stream file ``output``.

    Frames are read through PyAV and resized to ``size`` (a missing side
    keeps the aspect ratio). The stream is written to :func:`partial_path`
    with every frame fsynced as it is encoded, then renamed to ``output``;
    ``on_frame(report, total)`` is called after each frame (``total`` may be
    None when the clip's length is unknown). An existing ``output`` is
    refused unless ``overwrite``. With ``resume`` an existing partial stream
    is continued from its last intact frame (the settings must match); without
    one the encode starts afresh. ``output`` may also be a binary file object
    (e.g. stdout), written straight through, without resume.
    """
    if frames is not None and frames < 1:
        raise SettingsError(f"frames must be at least 1, got {frames}")
    info = probe(source)
    width, height = fit_size((info.width, info.height), size)
    first = start if isinstance(start, int) else round(start * float(info.fps))
    total = info.frames - first if info.frames is not None else None
    if frames is not None:
        total = frames if total is None else min(frames, total)
    settings = {"source": os.path.basename(source), "start": first, "frames": frames or 0}
    began = time.perf_counter()

    def run(file: BinaryIO, partial: Stream | None, durable: bool) -> tuple[Encoder, list[FrameReport]]:
        encoder = Encoder(
            file, width=width, height=height, fps=(info.fps.numerator, info.fps.denominator), preset=preset,
            mode=mode, rank=rank, seed=seed, device=device, keyint=keyint, settings=settings, durable=durable,
            resume=partial,
        )
        state.append(encoder)
        count = None if frames is None else frames - encoder.frames
        reports: list[FrameReport] = []
        if count is None or count > 0:
            for image in read_frames(source, (width, height), first + encoder.frames, count):
                reports.append(encoder.encode(image))
                if on_frame is not None:
                    on_frame(reports[-1], total)
        if encoder.frames == 0:
            raise MediaError(f"{source}: no frames to encode from start {start}")
        encoder.close()
        return encoder, reports

    state: list[Encoder] = []
    if isinstance(output, (str, os.PathLike)):
        encoder, reports = _encode_to_path(os.fspath(output), overwrite, resume, device, run, state)
    else:
        encoder, reports = run(output, None, False)
    return EncodeSummary(
        frames=encoder.frames,
        total_bytes=encoder.bytes_written,
        iframe_bytes=[r.bytes for r in reports if r.kind == IFrame.type],
        pframe_bytes=[r.bytes for r in reports if r.kind == PFrame.type],
        psnr=[r.psnr for r in reports],
        seconds=time.perf_counter() - began,
        resumed_at=encoder.frames - len(reports),
    )


def _encode_to_path(
    output: str,
    overwrite: bool,
    resume: bool,
    device: str,
    run: Callable[[BinaryIO, Stream | None, bool], tuple[Encoder, list[FrameReport]]],
    state: list[Encoder],
) -> tuple[Encoder, list[FrameReport]]:
    """Run an encode into ``output``'s partial file under its writer lock, then
    rename it into place; an interrupted encode keeps every finished frame there."""
    part = partial_path(output)
    if os.path.exists(output) and not overwrite:
        raise OutputExistsError(f"{output}: already exists (pass --force to overwrite it)")
    unfinished = os.path.exists(part)
    if unfinished and not (resume or overwrite):
        raise OutputExistsError(
            f"{part}: an unfinished encode of {output} is there; pass --resume to continue it or --force to start over"
        )
    try:
        file = os.fdopen(os.open(part, os.O_RDWR | os.O_CREAT, 0o644), "r+b")
    except OSError as exc:
        raise MediaError(f"{part}: cannot write the stream here ({exc.strerror})") from None
    with file:
        if not hold_writer_lock(file):
            raise OutputExistsError(f"{part}: another nfcodec encode is writing it")
        partial = _open_partial(part, device) if unfinished and resume else None
        if partial is None:
            file.truncate(0)
        try:
            with partial or contextlib.nullcontext():
                encoder, reports = run(file, partial, True)
        except BaseException:
            if partial is None and (not state or state[-1].frames == 0):  # nothing worth keeping
                os.remove(part)
            raise
        os.fsync(file.fileno())
        os.replace(part, output)
    return encoder, reports


def _open_partial(part: str, device: str) -> Stream | None:
    """The partial stream to resume, or None when it holds no intact frame (its
    encoder died before finishing one), so the encode starts afresh."""
    try:
        stream = Stream(part, device=device)
    except TruncatedStreamError:  # killed while writing its header
        return None
    except NotAStreamError:
        if os.path.getsize(part) == 0:
            return None
        raise
    if len(stream) == 0:
        stream.close()
        return None
    return stream
