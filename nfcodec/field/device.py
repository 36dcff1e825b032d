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


@contextmanager
def reproducible_threads() -> Iterator[None]:
    """Run the block (or, as a decorator, each call) with :func:`fit_threads` intra-op
    threads, then restore the count."""
    before = torch.get_num_threads()
    wanted = fit_threads()
    if before != wanted:
        torch.set_num_threads(wanted)
    try:
        yield
    finally:
        if before != wanted:
            torch.set_num_threads(before)
