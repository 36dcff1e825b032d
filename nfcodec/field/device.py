"""Where the field's tensors live."""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache

import torch

from ..errors import SettingsError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present, else the CPU; ``cuda`` without CUDA is an error."""
    if name not in DEVICES:
        raise SettingsError(f"device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise SettingsError("device cuda: no CUDA device is available to PyTorch")
    return torch.device(name)


@cache
def keep_freed_memory() -> bool:
    """Ask glibc to keep freed large blocks for reuse instead of unmapping them.

    Training allocates and frees the same few megabyte-sized activations every
    step, and decoding a frame a few megabytes of temporaries in blocks of up to
    0.8 MiB; by default glibc returns them to the kernel and the next step or
    frame pays page faults to get them back: about a fifth of the encode time on
    a CPU, and 450 to 600 faults a frame, 0.5 to 1 ms of a 2.5 ms frame, when
    decoding the default preset at 128x72. This raises glibc's mmap and trim
    thresholds to 1 GiB for the whole process (the effect PyTorch's CPU tuning
    guide gets from jemalloc or tcmalloc). Returns whether the setting took;
    elsewhere than glibc it does nothing.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(libc.mallopt(m_mmap_threshold, 1 << 30)) and bool(libc.mallopt(m_trim_threshold, 1 << 30))


@cache
def fit_threads() -> int:
    """The intra-op thread count of every encoder computation: the CPUs this process may run on.

    A float reduction that PyTorch or the BLAS splits across threads adds its
    parts in an order that depends on the thread count, so the same fit run
    with another count can round differently and end in other bytes. Fixing
    the count per machine, whatever ``OMP_NUM_THREADS``,
    ``torch.set_num_threads`` or ``--jobs`` say, makes a seed reproduce a
    stream on that machine.
    """
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@cache
def _openmp_runtime() -> ctypes.CDLL | None:
    """The OpenMP runtime among this process's libraries (PyTorch's libgomp, or an
    LLVM or Intel one, which export the same ``GOMP_parallel``), the one in PyTorch's
    own folder first; None where there is none or no ``/proc/self/maps`` to find it
    in (not on Linux)."""
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "/lib" in line and "omp" in line.rsplit("/", 1)[-1]}
    except OSError:
        return None
    own = os.path.dirname(torch.__file__)
    for path in sorted(paths, key=lambda path: (not path.startswith(own), path)):
        if os.path.basename(path).startswith(("libgomp", "libiomp5", "libomp")):
            try:
                runtime = ctypes.CDLL(path)
                runtime.GOMP_parallel.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
                return runtime
            except (OSError, AttributeError):
                continue
    return None


@cache
def _fesetround() -> ctypes.c_void_p | None:
    """The address of C's ``fesetround`` (glibc's libm), or None where there is none."""
    try:
        return ctypes.cast(ctypes.CDLL("libm.so.6").fesetround, ctypes.c_void_p)
    except (OSError, AttributeError):
        return None


def round_to_nearest(threads: int) -> bool:
    """Set round-to-nearest, C's default, on this thread and the ``threads`` - 1
    OpenMP threads that PyTorch's CPU kernels run on; return whether it could.

    Floating-point rounding is per-thread state that any library may change and
    a thread created meanwhile inherits. In about one test process in 40 to 300
    on a 2-core machine, and once in CI, every frame of an encode came out with
    other bytes; the first group's were exactly those of an encode run with the
    main thread rounding downwards (what set it was not found). A fit that
    starts from round-to-nearest on every thread reproduces its stream whatever
    the process did before. The threads are left rounding to nearest.

    Runs ``fesetround(FE_TONEAREST)`` as the body of one OpenMP parallel region
    (FE_TONEAREST is 0 on x86-64 and AArch64, the null data pointer).
    """
    runtime, fesetround = _openmp_runtime(), _fesetround()
    if runtime is None or fesetround is None:
        return False
    runtime.GOMP_parallel(fesetround, None, threads, 0)
    return True


@contextmanager
def reproducible_threads() -> Iterator[None]:
    """Run the block (or, as a decorator, each call) with :func:`fit_threads` intra-op
    threads rounding to nearest (:func:`round_to_nearest`), then restore the count."""
    before = torch.get_num_threads()
    wanted = fit_threads()
    if before != wanted:
        torch.set_num_threads(wanted)
    round_to_nearest(wanted)
    try:
        yield
    finally:
        if before != wanted:
            torch.set_num_threads(before)
