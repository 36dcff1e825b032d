"""Parallel encoding: groups of pictures, or runs of independent P-frames, as jobs.

A job holds everything a worker needs to fit consecutive frames without the
rest of the stream: the header and settings, the frames, and, for a run of
independent-mode P-frames, the I-frame network they build on. With a ``keyint``
every group starts with an I-frame and depends on nothing before it; in
independent mode without it, every P-frame depends on frame 0 only.

Workers run the same :class:`FrameFitter` as a serial encode, each on its
share of the encode's threads (:func:`~nfcodec.field.fit_threads` over the
workers, at least one), and return the records as fitted; the parent writes
them in frame order through the same writer, so the stream is byte-identical
to the serial one with the same settings.
Workers are local processes (``backend="process"``) or Ray tasks
(``backend="ray"``: a local Ray started on demand, or the cluster that
``RAY_ADDRESS`` names).
"""

from __future__ import annotations

import collections
import itertools
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import SettingsError
from ..field import fit_threads, resolve_device, thread_limit
from ..format import Header, IFrame
from .frames import FrameFitter, FrameRecord, FrameReport
from .order import FrameOrder
from .settings import EncodeSettings

BACKENDS = ("process", "ray")
#: The environment workers start in. OpenMP threads that spin while they wait would take the
#: cores from the other workers' threads: on 2 cores, 12 frames with --jobs 2 took 2.6x the
#: serial time with spinning threads and 1.1x with passive ones (docs/notes.md#parallel-encoding).
WORKER_ENVIRONMENT = {"OMP_WAIT_POLICY": "PASSIVE"}
#: Independent-mode P-frames per job when there is no keyframe interval to group by.
RUN_LENGTH = 8

FittedFrame = tuple[FrameRecord, int, float, float]  # record, iterations, PSNR, seconds


@dataclass
class Job:
    """Consecutive frames ``first``, ``first + 1``, ... to fit on their own."""

    header: Header
    settings: EncodeSettings
    device: str
    first: int
    images: list[np.ndarray]
    base: IFrame | None = None  #: the stored I-frame that independent P-frames build on
    threads: int = 1  #: the intra-op threads the worker's fits use


def run_job(job: Job) -> list[FittedFrame]:
    """Fit the frames of ``job`` exactly as a serial encode would fit them, on the job's threads
    (a Ray worker's process runs other tasks after this one, so its count is restored)."""
    with thread_limit(job.threads):
        fitter = FrameFitter(job.header, job.settings, resolve_device(job.device))
        if job.base is not None:
            fitter.take(job.base)
        order = FrameOrder(fitter, job.header, job.first)
        fitted = [f for image in job.images for f in order.push(image)] + order.flush()
    return [(f.record, f.iterations, f.psnr, f.seconds) for f in fitted]


def check_parallel(settings: EncodeSettings) -> None:
    """Refuse settings whose frames do not split into independent jobs."""
    if settings.keyint is None and (settings.mode == "sequential" or settings.target_psnr is not None):
        raise SettingsError(
            "`jobs` > 1 needs independent work: `keyint` N (each group of pictures is a job)"
            + ("" if settings.target_psnr is not None else ", or `mode` independent")
        )


class _Pool:
    """Submits jobs to local processes or Ray; ``submit`` returns something ``result`` waits on."""

    def __init__(self, workers: int, backend: str) -> None:
        if backend not in BACKENDS:
            raise SettingsError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        self.backend = backend
        if backend == "ray":
            try:
                import ray
            except ImportError:
                raise SettingsError("the Ray backend needs Ray: pip install 'nfcodec[ray]'") from None
            if not ray.is_initialized():
                ray.init(address=os.environ.get("RAY_ADDRESS"), num_cpus=None if os.environ.get("RAY_ADDRESS") else workers,
                         include_dashboard=False, log_to_driver=False, configure_logging=False)
            self._ray = ray
            environment = {name: os.environ.get(name, value) for name, value in WORKER_ENVIRONMENT.items()}
            self._task = ray.remote(num_cpus=1, runtime_env={"env_vars": environment})(run_job)
        else:
            # spawned workers copy os.environ as they start, which may be at any submit
            self._saved = {name: os.environ.get(name) for name in WORKER_ENVIRONMENT}
            for name, value in WORKER_ENVIRONMENT.items():
                os.environ.setdefault(name, value)
            self._executor = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, job: Job) -> Any:
        return self._task.remote(job) if self.backend == "ray" else self._executor.submit(run_job, job)

    def result(self, handle: Any) -> list[FittedFrame]:
        return self._ray.get(handle) if self.backend == "ray" else handle.result()

    def close(self) -> None:
        if self.backend == "process":
            self._executor.shutdown(cancel_futures=True)
            for name, value in self._saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value


def encode_parallel(
    encoder: Any,
    images: Iterable[np.ndarray],
    workers: int,
    backend: str,
    on_frame: Callable[[FrameReport], None],
) -> None:
    """Encode ``images`` as the next frames of ``encoder`` with ``workers`` jobs at a time.

    Frames before the first job boundary (the rest of a resumed group, or
    frame 0 in independent mode) are encoded here, serially. The settings
    must split (:func:`check_parallel`).
    """
    fitter = encoder.fitter
    settings: EncodeSettings = encoder.settings
    frames = iter(images)
    while not (settings.starts_group(encoder.shown) if settings.keyint else fitter.key is not None):
        image = next(frames, None)
        if image is None:
            return
        for report in encoder.encode(image):
            on_frame(report)
    for report in encoder.flush():  # the end of a resumed group, before the jobs' groups
        on_frame(report)
    base = None
    if not settings.keyint:
        base = IFrame(fitter.key[0], [w.cpu().numpy() for w in fitter.key[1]])
    pool = _Pool(workers, backend)
    threads = max(1, fit_threads() // workers)
    pending: collections.deque = collections.deque()
    first = encoder.shown

    def drain() -> None:
        for record, iterations, psnr, seconds in pool.result(pending.popleft()):
            on_frame(encoder.write(record, iterations, psnr, seconds))

    try:
        for batch in _batches(frames, settings.keyint or RUN_LENGTH):
            job = Job(header=encoder.header, settings=settings, device=str(fitter.device), first=first, images=batch,
                      base=base, threads=threads)
            pending.append(pool.submit(job))
            first += len(batch)
            if len(pending) > 2 * workers:
                drain()
        while pending:
            drain()
    finally:
        pool.close()


def _batches(items: Iterator[np.ndarray], size: int) -> Iterator[list[np.ndarray]]:
    while batch := list(itertools.islice(items, size)):
        yield batch
