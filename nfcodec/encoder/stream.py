"""Writing streams: the :class:`Encoder` (frames in, records out, crash-safe) and
:func:`encode_file`, which encodes a video file, resumes a partial one, and
spreads independent groups of pictures over workers (:mod:`.jobs`).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass
from typing import Any, BinaryIO, Callable

import numpy as np

from .. import __version__
from ..decoder import Stream
from ..errors import MediaError, NotAStreamError, OutputExistsError, SettingsError, StreamError, TruncatedStreamError
from ..field import keep_freed_memory, resolve_device
from ..format import DAMAGED, Header, IFrame, PFrame, StreamWriter, hold_writer_lock
from ..format.records import MAX_RANK, MODES
from ..media import fit_size, probe, read_frames
from .fit import DEFAULT_QUANT, QUANT_MODES, FrameFitter, FrameRecord, FrameReport, Preset
from .jobs import check_parallel, encode_parallel


class Encoder:
    """Encodes frames one at a time into an .nfv stream written to ``file``.

    Each call of :meth:`encode` fits one frame (:class:`FrameFitter`), writes
    its record (flushed to ``file`` at once, and fsynced with ``durable``) and
    returns a :class:`FrameReport`; :meth:`close` writes the index. With
    ``keyint`` N, every N-th frame is an I-frame, so seeking and damage stop
    there; ``quant`` picks how weights are stored (:data:`QUANT_MODES`);
    ``target_psnr`` turns on rate control.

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
        quant: str = DEFAULT_QUANT,
        target_psnr: float | None = None,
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
        if quant not in QUANT_MODES:
            raise SettingsError(f"quant must be one of {', '.join(QUANT_MODES)}, got {quant!r}")
        keep_freed_memory()
        self.header = Header(
            width=width,
            height=height,
            fps=fps,
            mode=mode,
            rank=rank,
            architecture=preset.architecture,
            coding=QUANT_MODES[quant],
            encoder=f"nfcodec {__version__}",
            settings={
                "quant": quant,
                "preset": preset.name,
                "iframe_steps": preset.iframe.max_steps,
                "pframe_steps": preset.pframe.max_steps,
                "seed": seed,
                "keyint": keyint or 0,
                "target_psnr": target_psnr,
                **(settings or {}),
            },
        )
        self.fitter = FrameFitter(self.header, preset, seed=seed, keyint=keyint, target_psnr=target_psnr,
                                  device=resolve_device(device))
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
                self.fitter.previous = stream.weights(intact - 1)
                break
            except StreamError:  # damaged where only decoding could tell: resume before it
                intact -= 1
        if intact == 0:
            raise StreamError(f"{stream.name}: holds no intact frame to resume from")
        key = max(k for k in range(intact) if entries[k].kind == IFrame.type)
        self.fitter.key = (key, stream.weights(key))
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

    def encode(self, image: np.ndarray) -> FrameReport:
        """Fit and write the next frame; ``image`` is (H, W, 3) uint8 RGB at the stream size."""
        h, w = self.header.height, self.header.width
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            raise SettingsError(f"frame {self.frames}: expected a ({h}, {w}, 3) uint8 image, got {image.shape} {image.dtype}")
        start = time.perf_counter()
        record, steps = self.fitter.fit(self.frames, image)
        entry, stored = self._writer.write_frame(record)
        weights = self.fitter.take(stored)
        return self._report(entry.size, stored, steps, self.fitter.score(weights, image), time.perf_counter() - start)

    def write(self, record: FrameRecord, steps: int, psnr: float, seconds: float) -> FrameReport:
        """Write a record fitted elsewhere (a worker's, see :mod:`.jobs`) as the next frame."""
        entry, stored = self._writer.write_frame(record)
        return self._report(entry.size, stored, steps, psnr, seconds)

    @staticmethod
    def _report(size: int, stored: FrameRecord, steps: int, psnr: float, seconds: float) -> FrameReport:
        rank = stored.rank if isinstance(stored, PFrame) else None
        return FrameReport(stored.frame, stored.type, psnr, size, steps, seconds, rank)

    def close(self) -> None:
        """Finish the stream: write the index and footer."""
        self._writer.close()


def _header_differences(found: Header, wanted: Header) -> list[str]:
    """What differs between a partial stream's header and the one asked for, in words."""
    differences = []
    for name in ("width", "height", "fps", "mode", "rank", "architecture", "coding", "encoder"):
        if getattr(found, name) != getattr(wanted, name):
            differences.append(f"{name} is {getattr(found, name)}, asked for {getattr(wanted, name)}")
    for key in sorted(set(found.settings) | set(wanted.settings)):
        if found.settings.get(key) != wanted.settings.get(key):
            differences.append(f"{key} is {found.settings.get(key)!r}, asked for {wanted.settings.get(key)!r}")
    return differences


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
    quant: str = DEFAULT_QUANT,
    target_psnr: float | None = None,
    jobs: int = 1,
    backend: str = "process",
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
    (e.g. stdout), written straight through, without resume. With ``jobs`` > 1
    independent groups of pictures are fitted by that many workers at once
    (local processes, or Ray with ``backend="ray"``; see :mod:`.jobs`), and
    the stream is the same, byte for byte.
    """
    if frames is not None and frames < 1:
        raise SettingsError(f"frames must be at least 1, got {frames}")
    if jobs < 1:
        raise SettingsError(f"jobs must be at least 1, got {jobs}")
    if jobs > 1:
        check_parallel(mode, keyint, target_psnr)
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
            mode=mode, rank=rank, seed=seed, device=device, keyint=keyint, quant=quant, target_psnr=target_psnr,
            settings=settings, durable=durable, resume=partial,
        )
        state.append(encoder)
        count = None if frames is None else frames - encoder.frames
        reports: list[FrameReport] = []

        def done(report: FrameReport) -> None:
            reports.append(report)
            if on_frame is not None:
                on_frame(report, total)

        if count is None or count > 0:
            images = read_frames(source, (width, height), first + encoder.frames, count)
            if jobs > 1:
                encode_parallel(encoder, images, jobs, backend, done)
            else:
                for image in images:
                    done(encoder.encode(image))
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
