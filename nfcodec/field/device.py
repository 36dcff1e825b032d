"""Where the field's tensors live."""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import cache
from typing import TypeVar, cast

import torch

from ..errors import SettingsError

DEVICES = ("auto", "cpu", "cuda")
Result = TypeVar("Result")
#: Where the kernel says which cgroups this process is in, and where cgroup files are mounted.
PROC_CGROUP = "/proc/self/cgroup"
CGROUP_ROOT = "/sys/fs/cgroup"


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


def available_cpus() -> int:
    """The CPUs this process may run on: its affinity mask (``taskset``), lowered to a
    cgroup's CPU quota where one is set (a container given 1 CPU), at least 1."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    quota = _cgroup_quota()
    return max(1, min(cpus, quota) if quota is not None else cpus)


def _cgroup_quota() -> int | None:
    """The CPUs this process's cgroup CPU quota allows (cgroup v2 ``cpu.max``, or v1
    ``cpu.cfs_quota_us`` over ``cpu.cfs_period_us``), rounded up; None where no quota
    is set or none can be read."""
    try:
        with open(PROC_CGROUP) as file:
            lines = [line.rstrip("\n").split(":", 2) for line in file]
    except OSError:
        return None
    for fields in lines:
        if len(fields) != 3:
            continue
        hierarchy, controllers, path = fields
        if hierarchy == "0":
            quota = _read_quota(os.path.join(CGROUP_ROOT + path, "cpu.max"))
        elif "cpu" in controllers.split(","):
            folder = os.path.join(CGROUP_ROOT, controllers) + path
            quota = _read_quota(os.path.join(folder, "cpu.cfs_quota_us"), os.path.join(folder, "cpu.cfs_period_us"))
        else:
            continue
        if quota is not None:
            return quota
    return None


def _read_quota(path: str, period_path: str | None = None) -> int | None:
    """CPUs from a ``cpu.max`` file ("quota period", or "max"), or from a v1 quota file and its
    period file ("-1": none); None where there is no quota or no file."""
    try:
        with open(path) as file:
            fields = file.read().split()
        if period_path is not None:
            with open(period_path) as file:
                fields.append(file.read().strip())
        quota, period = fields[0], int(fields[1])
    except (OSError, IndexError, ValueError):
        return None
    if quota in ("max", "-1") or period <= 0 or not quota.isdigit():
        return None
    return max(1, -(-int(quota) // period))


def fit_threads() -> int:
    """The intra-op threads a fit runs on: the caller's count (``torch.get_num_threads()``,
    which ``OMP_NUM_THREADS``, ``torch.set_num_threads`` and ``--threads`` set), at most
    :func:`available_cpus`. The bytes a fit writes do not depend on it (:func:`reproducible_threads`)."""
    return max(1, min(torch.get_num_threads(), available_cpus()))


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
def thread_limit(threads: int | None) -> Iterator[None]:
    """Run the block on at most ``threads`` intra-op threads (None: the caller's count as it is).

    A limit, not a target: :func:`fit_threads` still caps it at the CPUs available.
    """
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise SettingsError(f"threads must be an integer of at least 1, got {threads!r}")
    before = torch.get_num_threads()
    if threads is not None and threads != before:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


@cache
def _mkl_local_threads() -> Callable[[int], int] | None:
    """MKL's ``MKL_Set_Num_Threads_Local`` (the calling thread's BLAS thread count; returns
    the previous one, 0 for "the global count") from PyTorch's own library, or None
    where PyTorch's BLAS is not MKL."""
    if not torch.backends.mkl.is_available():
        return None
    folder = os.path.join(os.path.dirname(torch.__file__), "lib")
    for name in ("libtorch_cpu.so", "libtorch_cpu.dylib", "torch_cpu.dll"):
        try:
            function = ctypes.CDLL(os.path.join(folder, name)).MKL_Set_Num_Threads_Local
        except (OSError, AttributeError):
            continue
        function.argtypes, function.restype = [ctypes.c_int], ctypes.c_int
        return cast(Callable[[int], int], function)
    return None


#: Pixels an iteration must see for each thread it runs on. On 2 cores, with threads that wait
#: passively, a second thread made the default preset's fits slower at 36 864 pixels an
#: iteration (256x144: 66 to 71 s against 60 s on one) and no slower at 2^16 (320x240 and
#: past: 62 s against 58 to 63 s), docs/notes.md#sharing-the-cpu; a thread that is not
#: started cannot spin or wait for a core either.
PIXELS_PER_THREAD = 1 << 15


def useful_threads(pixels: int) -> int:
    """The threads worth running a computation over ``pixels`` pixels on (:data:`PIXELS_PER_THREAD`)."""
    return max(1, pixels // PIXELS_PER_THREAD)


@contextmanager
def reproducible_threads(most: int | None = None) -> Iterator[None]:
    """Run the block so that its arithmetic rounds the same on any number of threads, on
    :func:`fit_threads` of them (at most ``most``); then restore the caller's count.

    The matrix products run on one BLAS thread: MKL splits a product such as (7, 16) x
    (16, 65 600) between threads in a way that rounds differently on one thread and two
    (MKL's own reproducibility mode, ``MKL_CBWR``, did not help: it made smaller products
    depend on the thread count instead). Elementwise work and reductions to many values
    still use every thread; reductions to one value go through :mod:`.sums`. Where the
    BLAS is not MKL the whole block runs on one thread. Every thread starts rounding to
    nearest (:func:`round_to_nearest`).
    """
    before = torch.get_num_threads()
    set_blas = _mkl_local_threads()
    allowed = fit_threads()
    wanted = 1 if set_blas is None else min(allowed, most) if most else allowed
    if before != wanted:
        torch.set_num_threads(wanted)
    blas_before = set_blas(1) if set_blas is not None else None
    round_to_nearest(wanted)
    try:
        yield
    finally:
        if set_blas is not None:
            set_blas(cast(int, blas_before))
        if before != wanted:
            torch.set_num_threads(before)


def run_concurrently(tasks: list[Callable[[], Result]], workers: int) -> list[Result]:
    """The results of ``tasks``, in order: on ``workers`` threads of one intra-op thread each
    when more than one (each task on whichever is free), else one after another here.

    A task's arithmetic is the same on one thread as on any count (:func:`reproducible_threads`),
    so where it ran does not change its result. Two tasks at once each on one core beat one
    after the other on two: a fit's matrix products run on one BLAS thread, and its elementwise
    operators over a few hundred thousand values are bound by memory more than by cores.
    """
    if workers <= 1 or len(tasks) <= 1:
        return [task() for task in tasks]
    return list(_pool(workers).map(_on_one_thread, tasks))


@cache
def _pool(workers: int) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` threads for :func:`run_concurrently`, made on first use."""
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="nfcodec-term")


def _on_one_thread(task: Callable[[], Result]) -> Result:
    """``task()`` run on this thread alone: one intra-op thread, one BLAS thread, rounding to nearest."""
    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    set_blas = _mkl_local_threads()
    if set_blas is not None:
        set_blas(1)
    round_to_nearest(1)
    return task()
