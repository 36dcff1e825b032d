"""Writing streams: the :class:`Encoder` (frames in, records out, crash-safe) and
:func:`encode_file`, which encodes a video file, resumes a partial one, and
spreads independent groups of pictures over workers (:mod:`.jobs`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, BinaryIO, cast

import numpy as np

from ..errors import (
    MediaError,
    NonFiniteWeightsError,
    NotAStreamError,
    OutputExistsError,
    SettingsError,
    StreamError,
    TruncatedStreamError,
)
from ..field import keep_freed_memory, resolve_device, thread_limit
from ..format import (
    DAMAGED,
    BFrame,
    Header,
    IFrame,
    IndexEntry,
    PFrame,
    StreamReader,
    StreamWriter,
    hold_writer_lock,
    partial_path,
)
from ..media import Clip, fit_size
from .estimate import EncodeEstimate, estimate_encode
from .frames import FitProgress, FrameFitter, FrameRecord, FrameReport
from .jobs import check_parallel, encode_parallel
from .order import Fitted, FrameOrder, group_order
from .settings import CLIP_KEYS, EncodeSettings


class Encoder:
    """Encodes frames one at a time into an .nfv stream written to ``file``.

    Each call of :meth:`encode` fits one frame (:class:`FrameFitter`), writes
    its record (flushed to ``file`` at once, and fsynced with ``durable``) and
    returns a :class:`FrameReport`; :meth:`close` writes the index.
    ``settings`` decide every byte; ``clip`` says what was read to make the
    stream (:data:`~.settings.CLIP_KEYS`, recorded in the header); ``device``
    is where the fits run.

    ``resume`` continues a partial stream that ``file`` holds (opened for
    reading and writing), read through ``resume``: the settings must be the
    ones it was started with, and encoding goes on after its last intact
    frame, from the networks rebuilt from its records, so the result equals an
    uninterrupted encode.
    """

    def __init__(
        self,
        file: BinaryIO,
        settings: EncodeSettings,
        *,
        width: int,
        height: int,
        fps: tuple[int, int],
        clip: dict[str, Any] | None = None,
        device: str = "auto",
        durable: bool = False,
        resume: StreamReader | None = None,
    ) -> None:
        keep_freed_memory()
        self.settings = settings
        self.header = settings.to_header(width, height, fps, clip)
        self.fitter = FrameFitter(self.header, settings, resolve_device(device))
        if resume is None:
            self._writer = StreamWriter(file, self.header, durable=durable)
        else:
            self._writer = self._continue(file, resume, durable)
        self._order = FrameOrder(self.fitter, self.header, self.frames,
                                 None if resume is None else group_order(self._writer.entries, self.fitter.plan.bframes,
                                                                          self.fitter.plan.adapt_bframes))

    def _continue(self, file: BinaryIO, reader: StreamReader, durable: bool) -> StreamWriter:
        """Cut ``file`` after the last intact frame that ``reader`` finds and take up its networks."""
        differences = _header_differences(reader.header, self.header)
        if reader.version != self.header.version:
            differences.insert(0, f"format version is {reader.version}, this encoder writes {self.header.version}")
        if differences:
            raise SettingsError(f"{reader.name}: cannot resume with other settings ({'; '.join(differences)})")
        entries = reader.entries
        intact = self._whole(entries, next((k for k, e in enumerate(entries) if e.kind == DAMAGED), len(entries)))
        while intact > 0:
            failed = self._replay(reader, intact)
            if failed is None:
                break
            intact = self._whole(entries, failed)  # damaged where only decoding could tell: resume before it
        if intact == 0:
            raise StreamError(f"{reader.name}: holds no intact frame to resume from")
        end = entries[intact - 1].offset + entries[intact - 1].size
        file.truncate(end)
        file.seek(end)
        return StreamWriter.continuing(file, self.header, entries[:intact], durable=durable)

    def _whole(self, entries: list[IndexEntry], intact: int) -> int:
        """The frames of ``entries[:intact]`` that a resumed encode keeps: up to the first B-frame
        whose later reference is not among them, and not the frames of a group's trial of B-frames
        (:mod:`.order`) that did not all land (its encode stopped before writing them)."""
        while cut := [e.frame for e in entries[:intact] if e.forward is not None and e.forward >= intact]:
            intact = min(cut)
        bframes = self.fitter.plan.bframes
        key = max((e.frame for e in entries[:intact] if e.kind == IFrame.type), default=None)
        if key is not None and self.fitter.plan.adapt_bframes and 0 < intact - key - 1 <= bframes:
            intact = key + 1
        return intact

    def _replay(self, reader: StreamReader, intact: int) -> int | None:
        """Show the fitter the records of the group before frame ``intact`` as the interrupted
        encode showed them: its I- and P-frames in order, each B-frame after its later reference;
        return the first frame whose record fails to decode (None when all do)."""
        entries = reader.entries
        key = max(k for k in range(intact) if entries[k].kind == IFrame.type)
        waiting: list[BFrame] = []
        for frame in range(key, intact):
            try:
                record = reader.read_frame(frame)
                if isinstance(record, BFrame):
                    waiting.append(record)
                    continue
                self.fitter.take(record)
                for bframe in [b for b in waiting if b.forward == frame]:
                    self.fitter.take(bframe)
            except (StreamError, NonFiniteWeightsError):
                return frame
        return None

    @property
    def frames(self) -> int:
        """Number of frames in the stream so far."""
        return len(self._writer.entries)

    @property
    def bytes_written(self) -> int:
        """Size of the stream so far, in bytes (whole, once closed)."""
        return self._writer.size

    def estimate(self, frames: int | None) -> EncodeEstimate:
        """How long encoding the next ``frames`` frames (None: an unknown number) should take here."""
        return estimate_encode(self.fitter, self.frames, frames)

    @property
    def shown(self) -> int:
        """Number of frames shown to :meth:`encode` so far, in the stream or held for the P-frame after them."""
        return self._order.next

    def encode(self, image: np.ndarray) -> list[FrameReport]:
        """Show the next frame, ``image``, (H, W, 3) uint8 RGB at the stream size; fit and write
        the frames that lets the encoder code, in order, and return their reports. With B-frames a
        frame waits for the P-frame after it, so a call may write none, as a PyAV encoder with
        B-frames returns no packet for a while; :meth:`flush` writes the frames held."""
        h, w = self.header.height, self.header.width
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            raise SettingsError(f"frame {self.shown}: expected a ({h}, {w}, 3) uint8 image, got {image.shape} {image.dtype}")
        return self._written(self._order.push(image))

    def flush(self) -> list[FrameReport]:
        """Fit and write the frames held for a P-frame that will not come (each a P-frame on the one
        before); their reports."""
        return self._written(self._order.flush())

    def _written(self, fitted: list[Fitted]) -> list[FrameReport]:
        """Write the records of ``fitted``, in order; their reports."""
        return [self.write(f.record, f.iterations, f.psnr, f.seconds) for f in fitted]

    def write(self, record: FrameRecord, iterations: int, psnr: float, seconds: float) -> FrameReport:
        """Write a record fitted elsewhere (a worker's, see :mod:`.jobs`) as the next frame."""
        entry, stored = self._writer.write_frame(record)
        return self._report(entry.size, stored, iterations, psnr, seconds)

    @staticmethod
    def _report(size: int, stored: FrameRecord, iterations: int, psnr: float, seconds: float) -> FrameReport:
        rank = stored.rank if isinstance(stored, PFrame) else None
        return FrameReport(frame=stored.frame, kind=stored.type, psnr=psnr, bytes=size, iterations=iterations, seconds=seconds,
                           rank=rank)

    def close(self) -> None:
        """Finish the stream: write the frames held (:meth:`flush`), the index and the footer."""
        self.flush()
        self._writer.close()


def _header_differences(found: Header, wanted: Header) -> list[str]:
    """What differs between a partial stream's header and the one asked for, in words:
    the frame size and rate, the encoder, the clip, and the settings (compared as
    :class:`EncodeSettings` values)."""
    differences = [
        f"{name} is {getattr(found, name)}, asked for {getattr(wanted, name)}"
        for name in ("width", "height", "fps", "architecture", "encoder")
        if getattr(found, name) != getattr(wanted, name)
    ]
    differences += [
        f"{key} is {found.settings.get(key)!r}, asked for {wanted.settings.get(key)!r}"
        for key in CLIP_KEYS
        if found.settings.get(key) != wanted.settings.get(key)
    ]
    try:
        recorded = EncodeSettings.from_header(found)
    except SettingsError as exc:
        return [*differences, str(exc)]
    return differences + recorded.differences(EncodeSettings.from_header(wanted))


@dataclass(frozen=True)
class EncodeSummary:
    """The totals of an encode, as the CLI prints them (``resumed_at`` > 0 when
    an encode was resumed: the lists then cover only the frames encoded now;
    ``already_finished`` when a resume found the stream finished, with nothing
    left to encode)."""

    frames: int
    total_bytes: int
    iframe_bytes: list[int]
    pframe_bytes: list[int]
    psnr: list[float]
    seconds: float
    resumed_at: int = 0
    already_finished: bool = False
    bframe_bytes: list[int] = field(default_factory=list)

    @property
    def mean_psnr(self) -> float:
        return float(np.mean(self.psnr)) if self.psnr else math.nan

    @property
    def min_psnr(self) -> float:
        return float(np.min(self.psnr)) if self.psnr else math.nan


def encode_file(
    source: str | os.PathLike | BinaryIO,
    output: str | os.PathLike | BinaryIO,
    settings: EncodeSettings,
    *,
    size: tuple[int | None, int | None] = (None, None),
    start: int | float = 0,
    frames: int | None = None,
    device: str = "auto",
    jobs: int = 1,
    backend: str = "process",
    threads: int | None = None,
    overwrite: bool = False,
    resume: bool = False,
    on_frame: Callable[[FrameReport, int | None], None] | None = None,
    on_iteration: Callable[[FitProgress], None] | None = None,
    on_estimate: Callable[[EncodeEstimate], None] | None = None,
) -> EncodeSummary:
    """Encode the video file ``source`` into the stream file ``output`` under ``settings``.

    ``source`` is a path, or a binary file object (stdin) carrying a stream
    FFmpeg reads front to back, such as YUV4MPEG2. Frames are read through
    PyAV from frame ``start`` (or ``start`` seconds, a float), at most
    ``frames`` of them, resized to ``size`` (a missing side keeps the aspect
    ratio). The stream is written to :func:`partial_path`
    with every frame fsynced as it is encoded, then renamed to ``output``;
    ``on_frame(report, total)`` is called after each frame (``total`` may be
    None when the clip's length is unknown), ``on_iteration(progress)`` after
    every iteration of every fit (not with ``jobs`` > 1: the fits run elsewhere),
    and ``on_estimate(estimate)`` once before the first frame, with the
    encode's expected duration from a few timed iterations. An existing ``output`` is
    refused unless ``overwrite``. With ``resume`` an existing partial stream
    is continued from its last intact frame (the settings must match); without
    one the encode starts afresh, and a finished ``output`` with the same
    settings is left as it is (``already_finished``). ``output`` may also be
    a binary file object (e.g. stdout), written straight through, without
    resume. With ``jobs`` > 1 independent groups of pictures are fitted by
    that many workers at once (local processes, or Ray with
    ``backend="ray"``; see :mod:`.jobs`), and the stream is the same, byte for
    byte. ``threads`` limits the threads the fits use (None: ``torch.get_num_threads()``,
    at most the CPUs available); the stream is the same on any number.
    """
    if frames is not None and (isinstance(frames, bool) or not isinstance(frames, int) or frames < 1):
        raise SettingsError(f"frames must be an integer of at least 1, got {frames!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise SettingsError(f"jobs must be an integer of at least 1, got {jobs!r}")
    if jobs > 1:
        check_parallel(settings)
    with thread_limit(threads), Clip(os.fspath(source) if isinstance(source, os.PathLike) else source) as media:
        run = _FileEncode.of(media, settings, size, start, frames, device=device, jobs=jobs, backend=backend,
                             on_frame=on_frame, on_iteration=on_iteration, on_estimate=on_estimate)
        if not isinstance(output, (str, os.PathLike)):
            encoder, reports = run(output, None, False)
        else:
            path = os.fspath(output)
            if resume and os.path.exists(path) and not os.path.exists(partial_path(path)) and not overwrite:
                return _finished(path, settings.to_header(run.width, run.height, run.fps, run.clip))
            encoder, reports = _encode_to_path(path, overwrite, resume, run)
    return EncodeSummary(
        frames=encoder.frames,
        total_bytes=encoder.bytes_written,
        iframe_bytes=[r.bytes for r in reports if r.kind == IFrame.type],
        pframe_bytes=[r.bytes for r in reports if r.kind == PFrame.type],
        bframe_bytes=[r.bytes for r in reports if r.kind == BFrame.type],
        psnr=[r.psnr for r in reports],
        seconds=time.perf_counter() - run.began,
        resumed_at=encoder.frames - len(reports),
    )


@dataclass
class _FileEncode:
    """What one :func:`encode_file` call encodes (the clip, its size and frame range) and how;
    called with the file to write, it runs the encode into it."""

    media: Clip
    settings: EncodeSettings
    width: int
    height: int
    fps: tuple[int, int]
    first: int  #: the clip's first frame to encode
    total: int | None  #: the frames to encode, when known
    frames: int | None  #: the ``frames`` asked for
    clip: dict[str, Any]  #: the header's record of the clip (:data:`~.settings.CLIP_KEYS`)
    device: str
    jobs: int
    backend: str
    on_frame: Callable[[FrameReport, int | None], None] | None
    on_iteration: Callable[[FitProgress], None] | None
    on_estimate: Callable[[EncodeEstimate], None] | None
    began: float = field(default_factory=time.perf_counter)
    #: The encoder of the last run, once it has started (what an interrupted run had done).
    encoder: Encoder | None = None

    @classmethod
    def of(cls, media: Clip, settings: EncodeSettings, size: tuple[int | None, int | None], start: int | float,
           frames: int | None, **how: Any) -> _FileEncode:
        """The encode of ``frames`` frames of ``media`` from ``start`` (a frame, or seconds), at ``size``."""
        info = media.info
        width, height = fit_size((info.width, info.height), size)
        first = start if isinstance(start, int) else round(start * float(info.fps))
        total = info.frames - first if info.frames is not None else None
        if frames is not None:
            total = frames if total is None else min(frames, total)
        clip = {"source": os.path.basename(media.name), "start": first, "frames": frames or 0}
        return cls(media, settings, width, height, (info.fps.numerator, info.fps.denominator), first, total, frames,
                   clip, **how)

    def __call__(self, file: BinaryIO, partial: StreamReader | None, durable: bool) -> tuple[Encoder, list[FrameReport]]:
        """Encode into ``file`` (continuing ``partial``, when given); the encoder and each new frame's report."""
        encoder = Encoder(file, self.settings, width=self.width, height=self.height, fps=self.fps, clip=self.clip,
                          device=self.device, durable=durable, resume=partial)
        self.encoder = encoder
        encoder.fitter.on_iteration = self.on_iteration
        count = None if self.frames is None else self.frames - encoder.frames
        if self.on_estimate is not None:
            left = None if self.total is None else self.total - encoder.frames
            if left is None or left > 0:
                self.on_estimate(encoder.estimate(left))
        reports: list[FrameReport] = []

        def done(report: FrameReport) -> None:
            reports.append(report)
            if self.on_frame is not None:
                self.on_frame(report, self.total)

        if count is None or count > 0:
            images = self.media.frames((self.width, self.height), self.first + encoder.frames, count)
            if self.jobs > 1:
                encode_parallel(encoder, images, self.jobs, self.backend, done)
            else:
                for image in images:
                    for report in encoder.encode(image):
                        done(report)
            for report in encoder.flush():
                done(report)
        if encoder.frames == 0:
            raise MediaError(f"{self.media.name}: no frames to encode from frame {self.first}")
        encoder.close()
        return encoder, reports


def _finished(output: str, wanted: Header) -> EncodeSummary:
    """The summary of resuming ``output``, a finished stream: nothing to do when it
    was encoded with the settings of ``wanted``; refused when it was not."""
    with _open_file(output, "rb") as file:
        reader = StreamReader(file, output)
        differences = _header_differences(reader.header, wanted)
        if differences:
            raise SettingsError(f"{output}: is a finished stream with other settings ({'; '.join(differences)}); "
                                "`overwrite` encodes it again")
        if not reader.complete:
            raise StreamError(f"{output}: has no index, so it is not a finished stream; "
                              "rename it to its .part name to resume it")
        return EncodeSummary(len(reader.entries), reader.size, [], [], [], 0.0, len(reader.entries), True)


def _open_file(path: str, mode: str) -> BinaryIO:
    """``path`` opened in binary ``mode``; a failure is a :class:`MediaError` naming it."""
    try:
        if "+" in mode:
            return cast(BinaryIO, os.fdopen(os.open(path, os.O_RDWR | os.O_CREAT, 0o644), mode))
        return cast(BinaryIO, open(path, mode))
    except OSError as exc:
        raise MediaError(f"{path}: cannot open the stream here ({exc.strerror})") from None


def _encode_to_path(output: str, overwrite: bool, resume: bool, run: _FileEncode) -> tuple[Encoder, list[FrameReport]]:
    """Run an encode into ``output``'s partial file under its writer lock, then
    rename it into place; an interrupted encode keeps every finished frame there."""
    part = partial_path(output)
    if os.path.exists(output) and not overwrite:
        raise OutputExistsError(f"{output}: already exists (`overwrite` replaces it)")
    unfinished = os.path.exists(part)
    if unfinished and not (resume or overwrite):
        raise OutputExistsError(
            f"{part}: an unfinished encode of {output} is there; `resume` continues it, `overwrite` starts over"
        )
    with _open_file(part, "r+b") as file:
        if not hold_writer_lock(file):
            raise OutputExistsError(f"{part}: another nfcodec encode is writing it")
        partial = _open_partial(file, part) if unfinished and resume else None
        if partial is None:
            file.truncate(0)
            file.seek(0)
        try:
            encoder, reports = run(file, partial, True)
        except BaseException:
            if partial is None and (run.encoder is None or run.encoder.frames == 0):  # nothing worth keeping
                os.remove(part)
            raise
        os.fsync(file.fileno())
        os.replace(part, output)
    return encoder, reports


def _open_partial(file: BinaryIO, part: str) -> StreamReader | None:
    """A reader of the partial stream to resume, or None when it holds no intact
    frame (its encoder died before finishing one), so the encode starts afresh."""
    try:
        reader = StreamReader(file, part)
    except TruncatedStreamError:  # killed while writing its header
        return None
    except NotAStreamError:
        if os.path.getsize(part) == 0:
            return None
        raise
    return reader if reader.entries else None
