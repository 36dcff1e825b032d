"""The latent field's compiled kernels (CPU): a batch's squared error with its gradient in one
pass, and a P-frame fit's warp of its reference grids; and the building of such kernels.

A fit's distortion on a large frame under torch is some forty operators, each of which
reads and writes all of a batch's activations: at 2^16 pixels a hidden layer's 16 rows are
4 MiB, past a core's cache, so most of an iteration waits on memory (ReLU's gradient alone
took 0.9 ms a call where a product of the same size took 0.1). ``fused.c`` does the same
arithmetic a pixel row at a time: each coarse level read along y (4 taps), then 64 pixels at a
time, the tile's activations in the cache, each level read along x (a factor's 5 phase weights
where the level's factor divides the width, else each pixel's 4 taps), the MLP, the squared
error, and back through them. A P-frame's fit trains the motion that warps its reference's
grids: under torch some thirty operators over every moved sample (float64 positions, four gathers
of four), 16 ms of a 640x360 iteration's 41; ``warp.c`` moves the samples in one pass, keeping
each one's slopes in the motion for the backward pass (:func:`moved_samples`).

A kernel's C source (these two, and the rate term's in ``nfcodec/encoder/rate.c``) is compiled
at first use by the system's C compiler (``$CC``, else ``cc``) with
``-O3 -march=native`` into the user's cache (``$XDG_CACHE_HOME/nfcodec``, else
``~/.cache/nfcodec``), one library per source, compiler and CPU. Without a compiler, or with
``NFCODEC_FUSED=0``, :func:`kernel_available` is False and the fits use torch's operators (a
compiler that fails to build it says so once, a ``RuntimeWarning``): the same loss to float
rounding, so an encode's bytes then differ in places (a seed still gives the same bytes on one
machine, whatever the thread count).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any, NamedTuple, cast

import torch
from torch.autograd.function import once_differentiable

from .device import run_concurrently

SOURCE = Path(__file__).with_name("fused.c")
#: The C source of a P-frame fit's warp (:func:`moved_samples`).
WARP_SOURCE = Path(__file__).with_name("warp.c")
FLAGS = ("-O3", "-march=native", "-shared", "-fPIC", "-std=gnu11")
#: The environment variable that turns the kernel off ("0").
SWITCH = "NFCODEC_FUSED"
_lock = threading.Lock()


class ReadLayout(NamedTuple):
    """How the kernel reads a frame's coarse levels (levels 1 and up, in order): along y each
    image row's 4 taps and weights (levels - 1, height, 4); along x a level's factor (its width
    times the factor is the frame's, a power of two up to 64) and its 5 x 64 phase weights, or
    factor 0 and every pixel's 4 taps and weights (levels - 1, width, 4). ``height`` is the frame's."""

    height: int
    y_taps: torch.Tensor
    y_weights: torch.Tensor
    factors: tuple[int, ...]
    coefs: torch.Tensor
    x_taps: torch.Tensor
    x_weights: torch.Tensor


def kernel_available() -> bool:
    """Whether the kernels run here: built (or found built), and not turned off by ``NFCODEC_FUSED=0``."""
    return compiled(SOURCE) is not None and compiled(WARP_SOURCE) is not None


def fused_squared_error(grids: list[torch.Tensor], weights: list[torch.Tensor], image_rows: torch.Tensor,
                        wanted: torch.Tensor, layout: ReadLayout, *, finest_picked: bool = False,
                        parts: int = 1) -> torch.Tensor:
    """The sum of squared errors of image rows ``image_rows`` (distinct, int64) of the latent field of
    ``grids`` (grid 0 the frame's size, or with ``finest_picked`` those rows of it only) and ``weights``
    (the layers, (out, in + 1)) against ``wanted`` (a channel per row, (3, rows x width)), with its
    gradient in the grids and the weights: what ``total((mlp(weights, latent_features(grids, width,
    height, image_rows, finest_picked)).t() - wanted) ** 2)`` gives, the levels read as ``layout``
    says (:func:`~nfcodec.field.latent_features` reads them with the same weights).

    With ``parts`` > 1 the rows are cut into that many runs, made at once on the fit's threads
    (:func:`~nfcodec.field.run_concurrently`), each with gradients of its own, added in order:
    the same bits on any thread count."""
    return cast(torch.Tensor, _SquaredError.apply(image_rows, wanted, layout, (len(grids), finest_picked, parts),
                                                  *grids, *weights))


class _SquaredError(torch.autograd.Function):
    """:func:`fused_squared_error`: the kernel makes the gradients with the value; backward scales them."""

    @staticmethod
    def forward(ctx: Any, image_rows: torch.Tensor, wanted: torch.Tensor, layout: ReadLayout,  # noqa: D102
                how: tuple[int, bool, int], *matrices: torch.Tensor) -> torch.Tensor:
        levels, finest_picked, parts = how
        inputs = [m.detach().to(torch.float32).contiguous() for m in matrices]
        image_rows, wanted = image_rows.to(torch.int64).contiguous(), wanted.to(torch.float32).contiguous()
        width = inputs[0].shape[1]
        rows, step = len(image_rows), max(1, -(-len(image_rows) // parts))

        def run(start: int, stop: int) -> tuple[float, list[torch.Tensor]]:
            grads = [torch.zeros_like(m) for m in inputs]
            finest = torch.arange(start, stop) if finest_picked else image_rows[start:stop]
            total = _call(image_rows[start:stop], finest, wanted[:, start * width:stop * width].contiguous(), layout,
                          inputs[:levels], inputs[levels:], grads[:levels], grads[levels:])
            return total, grads

        runs: list[Callable[[], tuple[float, list[torch.Tensor]]]] = [
            functools.partial(run, start, min(start + step, rows)) for start in range(0, max(rows, 1), step)]
        made = run_concurrently(runs, min(len(runs), torch.get_num_threads()))
        total, grads = made[0]
        for part_total, part_grads in made[1:]:
            total += part_total
            for into, more in zip(grads, part_grads):
                into.add_(more)
        ctx.save_for_backward(*grads)
        return inputs[0].new_tensor(total)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # noqa: D102
        return (None, None, None, None, *(grad * g for g in ctx.saved_tensors))


def _call(image_rows: torch.Tensor, finest_rows: torch.Tensor, wanted: torch.Tensor, layout: ReadLayout,
          grids: list[torch.Tensor], weights: list[torch.Tensor], g_grids: list[torch.Tensor],
          g_weights: list[torch.Tensor]) -> float:
    """Run the kernel on contiguous float32 CPU tensors, adding the gradients into ``g_grids`` and ``g_weights``."""
    library = _loaded(SOURCE)
    width, height = grids[0].shape[1], layout.height
    dims = [weights[0].shape[1] - 1] + [w.shape[0] for w in weights]
    inside = len(image_rows) == 0 or (int(image_rows.min()) >= 0 and int(image_rows.max()) < height
                                      and int(finest_rows.min()) >= 0 and int(finest_rows.max()) < grids[0].shape[0])
    if (dims[0] != len(grids) or wanted.shape != (dims[-1], len(image_rows) * width) or not inside
            or len(layout.factors) != len(grids) - 1):
        raise ValueError(f"fused_squared_error: {len(image_rows)} rows (of {height}) of {len(grids)} grids, {width} "
                         f"wide, against wanted {tuple(wanted.shape)}, a first layer of {dims[0]} inputs and a layout "
                         f"of {len(layout.factors) + 1} levels")
    total = library.nf_squared_error(
        len(image_rows), _address(image_rows), _address(finest_rows), width, height, len(grids), _addresses(grids),
        _ints(g.shape[1] for g in grids), _address(layout.y_taps),
        _address(layout.y_weights), _ints(layout.factors), _address(layout.coefs), _address(layout.x_taps),
        _address(layout.x_weights), len(weights), _ints(dims), _addresses(weights), _address(wanted),
        _addresses(g_grids), _addresses(g_weights))
    if total < 0:
        raise MemoryError("the fused kernel could not allocate its tiles")
    return float(total)


class MotionReaders(NamedTuple):
    """How the warp's kernel reads a motion grid of m x n at each level's samples (levels in order,
    concatenated): every grid row's 4 taps into the m rows and their weights (4, rows of all levels),
    every grid column's into the n columns (4, columns of all levels); and Keys' kernel of the warp as
    its cubics in t (4 powers x 4 offsets, :func:`~nfcodec.field.latent.keys_polynomials`)."""

    y_taps: torch.Tensor
    y_weights: torch.Tensor
    x_taps: torch.Tensor
    x_weights: torch.Tensor
    kernel: torch.Tensor


def moved_samples(grids: list[torch.Tensor], motion: torch.Tensor, readers: MotionReaders, width: int, height: int,
                  finest_rows: torch.Tensor) -> torch.Tensor:
    """The samples of ``grids`` (constants) moved by ``motion`` (2 m, n: dy rows above dx rows, in
    pixels) in a ``width`` x ``height`` frame, laid end to end: grid 0 at rows ``finest_rows`` only,
    then every coarser grid's, row-major. What :func:`~nfcodec.field.latent.warp` gives, a sample at a
    time in ``warp.c``, with its gradient in the motion; ``readers`` are the motion's readers at the
    grids' samples. ValueError where the arguments do not fit together (the kernel trusts them)."""
    rows = finest_rows.to(torch.int64).contiguous()
    _check_warp(grids, motion, readers, width, height, rows)
    trained = torch.is_grad_enabled() and motion.requires_grad  # Function.forward runs with grad off: asked here
    return cast(torch.Tensor, _Warp.apply(motion, readers, (width, height, trained), rows, *grids))


def _check_warp(grids: list[torch.Tensor], motion: torch.Tensor, readers: MotionReaders, width: int, height: int,
                rows: torch.Tensor) -> None:
    """ValueError unless :func:`moved_samples`' arguments fit together: CPU tensors, grid 0 of the frame's
    size, a motion grid of 2 m x n (m, n >= 1), readers of every grid row and column with taps inside the
    motion grid, rows of grid 0, and grids that need no gradient."""
    m, n = (motion.shape[0] // 2, motion.shape[1]) if motion.dim() == 2 else (0, 0)
    taps = [(readers.y_taps, sum(g.shape[0] for g in grids), m), (readers.x_taps, sum(g.shape[1] for g in grids), n)]
    fits = (all(t.device.type == "cpu" for t in [motion, rows, *grids, *readers]) and all(g.dim() == 2 for g in grids)
            and tuple(grids[0].shape) == (height, width) and m >= 1 and n >= 1 and motion.shape[0] == 2 * m
            and all(t.dtype == torch.int32 and tuple(t.shape) == (4, count) and int(t.min()) >= 0 and int(t.max()) < size
                    for t, count, size in taps)
            and tuple(readers.y_weights.shape) == (4, taps[0][1]) and tuple(readers.x_weights.shape) == (4, taps[1][1])
            and tuple(readers.kernel.shape) == (4, 4)
            and (len(rows) == 0 or (int(rows.min()) >= 0 and int(rows.max()) < height)))
    if not fits:
        raise ValueError(f"moved_samples: grids {[tuple(g.shape) for g in grids]} in a {width} x {height} frame, a "
                         f"motion grid of {tuple(motion.shape)} (2 m x n), readers of {tuple(readers.y_taps.shape)} and "
                         f"{tuple(readers.x_taps.shape)} taps, {len(rows)} rows of grid 0 (each under {height}), on the CPU")
    if torch.is_grad_enabled() and any(g.requires_grad for g in grids):
        raise ValueError("moved_samples: the warp's gradient reaches the motion only, and the grids it moves need one")


class _Warp(torch.autograd.Function):
    """:func:`moved_samples`: the forward pass keeps each value's derivatives in the motion read at
    it; the backward pass is their product with the gradient, read back through the motion's reader.
    Grid 0 and the coarser grids (about as many samples in a batch at 640x360) are two calls made
    at once on the fit's threads, each backward pass into a gradient of its own, added in order."""

    @staticmethod
    def forward(ctx: Any, motion: torch.Tensor, readers: MotionReaders, how: tuple[int, int, bool],  # noqa: D102
                finest_rows: torch.Tensor, *grids: torch.Tensor) -> torch.Tensor:
        width, height, trained = how
        grids = tuple(g.detach().to(torch.float32).contiguous() for g in grids)
        moving = motion.detach().to(torch.float32).contiguous()
        shapes = (_ints(g.shape[0] for g in grids), _ints(g.shape[1] for g in grids))
        samples = len(finest_rows) * grids[0].shape[1] + sum(g.numel() for g in grids[1:])
        values = torch.empty(samples, dtype=torch.float32)
        slopes = torch.empty(2, samples, dtype=torch.float32) if trained else None
        library, addresses = _loaded(WARP_SOURCE), _addresses(list(grids))

        def part(first: int, last: int) -> int:
            return library.nf_warp(len(grids), first, last, addresses, *shapes, height, width, _address(moving),
                                   moving.shape[0] // 2, moving.shape[1], *(_address(t) for t in readers),
                                   len(finest_rows), _address(finest_rows), _address(values),
                                   None if slopes is None else _address(slopes))

        _in_parts(part, len(grids))
        if slopes is not None:
            ctx.save_for_backward(slopes, finest_rows)
            ctx.readers, ctx.shapes, ctx.motion = readers, shapes, (tuple(motion.shape), motion.dtype)
        return values

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # noqa: D102
        slopes, finest_rows = ctx.saved_tensors
        (rows, columns), dtype = ctx.motion
        levels, grad, library = len(ctx.shapes[0]), grad.to(torch.float32).contiguous(), _loaded(WARP_SOURCE)
        g_motion = [torch.zeros(rows, columns, dtype=torch.float32) for _ in range(2)]

        def part(first: int, last: int) -> int:
            return library.nf_warp_gradient(
                levels, first, last, *ctx.shapes, rows // 2, columns, *(_address(t) for t in ctx.readers[:4]),
                len(finest_rows), _address(finest_rows), _address(grad), _address(slopes),
                _address(g_motion[0 if first == 0 else 1]))

        _in_parts(part, levels)
        return (g_motion[0].add_(g_motion[1]).to(dtype), None, None, None, *(None for _ in range(levels)))


def _in_parts(part: Callable[[int, int], int], levels: int) -> None:
    """``part(first, last)`` for grid 0 and for the coarser grids, at once on the fit's threads
    (:func:`~nfcodec.field.run_concurrently`); MemoryError where a part could not allocate its row."""
    ranges = [(0, 1), (1, levels)] if levels > 1 else [(0, 1)]
    done = run_concurrently([functools.partial(part, *r) for r in ranges], min(len(ranges), torch.get_num_threads()))
    if any(status != 0 for status in done):
        raise MemoryError("the warp's kernel could not allocate its row")


def _loaded(source: Path) -> ctypes.CDLL:
    """The built library of ``source``, its functions' C types declared; RuntimeError where it is not built."""
    library = compiled(source)
    if library is None:
        raise RuntimeError(f"the compiled kernel {source.name} is not built (see nfcodec.field.fused.kernel_available)")
    if source == SOURCE:
        library.nf_squared_error.restype = ctypes.c_double
    return library


def _addresses(tensors: list[torch.Tensor]) -> Any:
    """A C array of the tensors' data pointers (one element at least, as C wants)."""
    return (ctypes.c_void_p * max(1, len(tensors)))(*(t.data_ptr() for t in tensors))


def _ints(values: Any) -> Any:
    """A C array of ints (one element at least)."""
    values = list(values)
    return (ctypes.c_int * max(1, len(values)))(*values)


def _address(t: torch.Tensor) -> ctypes.c_void_p:
    """A tensor's data pointer for C."""
    return ctypes.c_void_p(t.data_ptr())


def compiled(source: Path) -> ctypes.CDLL | None:
    """The library of the C file ``source``, built into the cache on first use as this module's
    docstring says; None where it cannot be built or loaded, or where ``NFCODEC_FUSED=0`` turns
    the compiled kernels off."""
    return None if os.environ.get(SWITCH, "1") == "0" else _library(source)


@cache
def _library(source: Path) -> ctypes.CDLL | None:
    """:func:`compiled`, once a process for each source."""
    with _lock:
        path = _built(source)
        try:
            return None if path is None else ctypes.CDLL(str(path))
        except OSError as error:
            warnings.warn(f"nfcodec: the compiled kernel {path} did not load ({error}); the fits use torch's operators",
                          RuntimeWarning, stacklevel=3)
            return None


def _built(source_path: Path) -> Path | None:
    """The library's path in the cache, compiling it there (atomically: concurrent encodes may race) when
    missing; None without a compiler (``$CC``, which may carry arguments, else ``cc``) or where it fails."""
    command = shlex.split(os.environ.get("CC", "cc"))
    compiler = shutil.which(command[0]) if command else None
    if compiler is None:
        return None
    source = source_path.read_bytes()
    command = [compiler, *command[1:], *FLAGS]
    key = hashlib.sha256(b"\0".join([source, " ".join(command).encode(), _cpu().encode()])).hexdigest()[:16]
    try:
        folder = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "nfcodec"
        path = folder / f"{source_path.stem}-{key}.so"
        if path.exists():
            return path
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as scratch:
            built = Path(scratch) / path.name
            done = subprocess.run([*command, "-o", str(built), str(source_path)], capture_output=True, timeout=120)
            if done.returncode != 0:
                said = [line for line in done.stderr.decode(errors="replace").splitlines() if "error" in line]
                raise OSError(f"{' '.join(command)} exited {done.returncode}" + (f": {said[0].strip()}" if said else ""))
            os.replace(built, path)
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:  # RuntimeError: no home folder
        warnings.warn(f"nfcodec: {source_path.name} did not build ({error}); the fits use torch's operators",
                      RuntimeWarning, stacklevel=2)
        return None
    return path


def _cpu() -> str:
    """What names this CPU for ``-march=native``: the machine and, on Linux, the first core's model and flags."""
    described = [platform.machine(), sys.platform]
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as info:
            described += [line for line in info.read().split("\n\n")[0].splitlines()
                          if line.startswith(("model name", "flags", "Features"))]
    except OSError:
        pass
    return "\n".join(described)
