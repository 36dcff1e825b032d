"""The latent-grid field, the field kind 'latent': multi-resolution grids of latents, upsampled bicubically
to any point, then a tiny ReLU MLP to RGB (SPEC.md, section 3).

Level l of an H x W stream is a grid of ceil(H / 2^l) x ceil(W / 2^l) latents
covering the whole frame, its sample (i, j) at the centre of cell (i, j). At a
point the field reads every level by Keys' cubic convolution of the 4 x 4 nearest
samples, the indices clamped to the grid, and feeds the ``levels`` values to the
MLP. At the stream's own size level 0's samples fall on the pixel centres, so it
is read exactly, whatever the kernel; at any other size it is interpolated with
a = -3/4 (:data:`FINEST_A`), every coarser level with a = -1/2 (:data:`KEYS_A`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, NamedTuple, cast

import numpy as np
import torch

from ..errors import SettingsError
from ..format import LatentArchitecture
from .blend import Blend, matrices_of, moved_reference
from .fused import MotionReaders, ReadLayout, fused_squared_error, kernel_available, moved_samples
from .kinds import FieldKind, register
from .lora import LoRA
from .network import RENDER_TILE, init_weights, mlp, to_uint8
from .sums import squared_error

#: Keys' cubic convolution parameter of the coarse levels and of the motion warp (Keys' own choice,
#: which reproduces quadratics): the reads a fit trains through.
KEYS_A = -0.5
#: The parameter for level 0 between its samples, which only renderings at other sizes than the
#: stream's read (at the native size it falls on its samples, exact for any a; the warp uses
#: KEYS_A): the sharper kernel of OpenCV's and PyTorch's bicubic resizing. On the calm sample's
#: default stream at 2x it scored 27.83 dB against 27.76 with -1/2 (bicubic upscaling 27.80).
FINEST_A = -0.75


def cubic_weights(t: torch.Tensor, a: float = KEYS_A) -> torch.Tensor:
    """Weights of the samples at offsets -1, 0, 1, 2 from the one at or left of a point
    ``t`` (in [0, 1)) grid steps past it: Keys' kernel of parameter ``a``, (N,) to (4, N), a row per offset.

    Each weight is a cubic in t (:func:`keys_polynomials`), so all four are one product
    of the powers of t: a few operations on N values rather than a dozen on 4N, which
    counts where every P-frame's warp reads all its grids' samples. A row per offset is
    the layout the warp's sums run fastest in (elementwise over N, not over rows of 4).
    At t = 0 the weights are exactly (0, 1, 0, 0).
    """
    powers = torch.stack([torch.ones_like(t), t, t * t, t * t * t])
    return _keys_polynomials(a, t.dtype, t.device).T @ powers


def cubic_slopes(t: torch.Tensor, a: float = KEYS_A) -> torch.Tensor:
    """The derivatives in t of :func:`cubic_weights`, (N,) to (4, N): the same cubics differentiated."""
    polynomials = _keys_polynomials(a, t.dtype, t.device)
    return torch.addcmul(torch.addcmul(polynomials[1, :, None], 2 * polynomials[2, :, None], t),
                         3 * polynomials[3, :, None], t * t)


def keys_polynomials(a: float) -> tuple[tuple[float, ...], ...]:
    """Keys' kernel of parameter ``a`` as the cubics of t, rows the powers 1, t, t^2, t^3 and
    columns the offsets -1, 0, 1, 2: k(t + 1), k(t), k(1 - t), k(2 - t) expanded (they sum to 1
    for every t)."""
    return (
        (0.0, 1.0, 0.0, 0.0),
        (a, 0.0, -a, 0.0),
        (-2 * a, -(a + 3), 2 * a + 3, a),
        (a, a + 2, -(a + 2), -a),
    )


@lru_cache(maxsize=16)
def _keys_polynomials(a: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """:func:`keys_polynomials` as a (4, 4) tensor, made once per parameter, dtype and device."""
    return torch.tensor(keys_polynomials(a), dtype=dtype, device=device)


def level_kernel(level: int) -> float:
    """The Keys parameter a rendering reads grid ``level`` with: :data:`FINEST_A` for level 0, else :data:`KEYS_A`."""
    return FINEST_A if level == 0 else KEYS_A


def axis_taps(u: torch.Tensor, size: int, a: float = KEYS_A) -> tuple[torch.Tensor, torch.Tensor]:
    """The 4 sample indices (clamped to [0, size)) and float32 weights (Keys' kernel of parameter
    ``a``) of each position ``u`` (float64, in grid steps: sample k sits at u = k) along an axis of
    ``size`` samples."""
    first = torch.floor(u)
    weights = cubic_weights(u - first, a).T.to(torch.float32)
    index = (first.to(torch.int64)[:, None] + torch.arange(-1, 3, device=u.device)).clamp_(0, size - 1)
    return index, weights


@lru_cache(maxsize=64)
def render_taps(length: int, size: int, device: torch.device, a: float = KEYS_A) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`axis_taps` of the pixel centres of a rendering ``length`` pixels long on an axis
    of ``size`` samples: pixel k sits at u = (2k + 1) size / (2 length) - 1/2."""
    k = torch.arange(length, dtype=torch.float64)
    index, weights = axis_taps(((2 * k + 1) * size - length) / (2 * length), size, a)
    return index.to(device), weights.to(device)


def _gather(values: torch.Tensor, dim: int, index: torch.Tensor) -> torch.Tensor:
    """``values`` indexed along ``dim`` by the tensor ``index``: the index's shape in place of that dim.

    It is ``index_select``, whose gradient (``index_add_``) adds in index order, so a fit's
    gradients are the same in every run; on the CPU the gradient of indexing by a tensor
    adds with atomics from several threads once it has 2^15 terms, in an order that
    changes from run to run. It is also about 20x faster.
    """
    picked = torch.index_select(values, dim, index.reshape(-1))
    return picked.view(*values.shape[:dim], *index.shape, *values.shape[dim + 1:])


def latent_features(grids: list[torch.Tensor], width: int, height: int,
                    rows: range | torch.Tensor | None = None, finest_picked: bool = False) -> torch.Tensor:
    """Every level's latent at the pixel centres of rows ``rows`` (a range or a tensor of
    row numbers; all by default) of a ``width`` x ``height`` rendering: (pixels, levels),
    pixels in row-major order. With ``finest_picked``, grid 0 holds those rows only (as
    :func:`warp` moves them for a fit on a batch).

    A level read between its samples is ``along_y @ grid @ along_x.T``, the matrices of
    :func:`reader` holding each pixel's 4 Keys weights: two small products that cost
    less than gathering the 4 x 4 taps of every pixel, and whose gradients are products
    too, summed in the same order in every run (no atomics).
    """
    every = rows is None or (isinstance(rows, range) and rows == range(height))
    pick = slice(None) if rows is None else slice(rows.start, rows.stop) if isinstance(rows, range) else rows
    columns = []
    shapes = tuple(tuple(grid.shape) for grid in grids)
    if finest_picked:
        picked = 0 if rows is None else len(rows)
        if shapes[0] != (picked, width):
            raise ValueError(f"grid 0 picked is {shapes[0]}: expected the {picked} rows asked for, {width} samples each")
        shapes = ((height, width),) + shapes[1:]
    for level, (grid, readers) in enumerate(zip(grids, _level_readers(shapes, width, height, grids[0].device))):
        if readers is None:  # its samples are the pixel centres: the read is exact (k(0) = 1)
            read = grid if every or (finest_picked and level == 0) else _pick(grid, pick)
        else:
            along_y, along_x = readers
            read = (along_y if every else _pick(along_y, pick)) @ grid @ along_x
        columns.append(read.reshape(-1))
    return torch.stack(columns).t()  # a level per row underneath: the layout mlp reads fastest


def _pick(rows: torch.Tensor, pick: slice | torch.Tensor) -> torch.Tensor:
    """The rows ``pick`` (a slice, or a tensor of row numbers) of ``rows``."""
    return rows[pick] if isinstance(pick, slice) else _gather(rows, 0, pick)


@lru_cache(maxsize=64)
def _level_readers(shapes: tuple[tuple[int, ...], ...], width: int, height: int,
                   device: torch.device) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
    """For each level of ``shapes`` in a ``width`` x ``height`` rendering, its :func:`reader`
    along y and its transposed reader along x (each level's kernel: :func:`level_kernel`), or
    None where its samples are the pixel centres."""
    return [None if shape == (height, width) else
            (reader(height, shape[0], device, level_kernel(level)),
             reader(width, shape[1], device, level_kernel(level)).T)
            for level, shape in enumerate(shapes)]


def warp(grids: list[torch.Tensor], motion: torch.Tensor, width: int, height: int,
         finest_rows: torch.Tensor | None = None) -> list[torch.Tensor]:
    """The grids of a ``width`` x ``height`` stream moved by a P-frame's ``motion`` (SPEC.md, section 4.1);
    with ``finest_rows``, grid 0 only at those rows (sorted row numbers), each sample as the whole warp
    gives it: a fit on a batch of image rows reads no other of grid 0's samples, three quarters of
    all at 640x360.

    ``motion`` is (2 m, n): the dy rows above the dx rows of a grid of displacements in
    pixels, read at every level's samples as a rendering of m x n samples at that level's
    size is. Sample (i, j) of a level of h x w takes the level's value at (i + dy h / H,
    j + dx w / W), read by the 4 x 4 Keys sum with clamped indices: content at p + d in
    the reference shows at p. Zero motion gives every sample exactly back.

    Every level's samples are read at once, both axes in each operation. The grids,
    padded by their edge values (two samples before, three after) to one row pitch by one
    gather, are read from four starts, each one sample further on, so that a sample's 4 x 4
    block is four gathers of a column (one per row of the block) at its corner plus a
    multiple of the pitch. A position clamped to [-1, size] reads, through the padding,
    exactly what the clamped indices would. The gathers are ``index_select`` of flat tensors,
    whose gradient adds in index order (see :func:`_gather`), so a fit through the warp is
    reproducible; of a matrix along its second axis it would add a slice per index, which was
    most of a 640x360 P-frame's backward pass.
    """
    shapes = tuple(tuple(grid.shape) for grid in grids)
    stream = (shapes, motion.shape[0] // 2, motion.shape[1], width, height, motion.device)
    layout = _warp_layout(*stream)
    if finest_rows is not None:
        if shapes[0] != (height, width):
            raise ValueError(f"a warp of grid 0's rows needs it at the frame's {height} x {width} pixels, got {shapes[0]}")
        layout = _finest_rows(_rows_kept(*stream, len(finest_rows)), finest_rows, width)
        shapes = ((len(finest_rows), shapes[0][1]),) + shapes[1:]
    read = _motion_at_samples(motion, layout)
    padded = torch.index_select(torch.cat([grid.reshape(-1) for grid in grids]), 0, layout.padding)
    values = cast(torch.Tensor, _MovedRead.apply(read, padded, layout))
    return [part.view(shape) for part, shape in zip(values.split(layout.counts), shapes)]


def _motion_at_samples(motion: torch.Tensor, layout: _WarpLayout) -> torch.Tensor:
    """dy, then dx, of ``motion`` (2 m, n) at every sample of :func:`warp`'s grids, (2, samples):
    the reader along x of every level's columns, then along y of grid 0's rows (those moved picked
    after, so that a batch's rows move as in the whole warp, bit for bit) and, in one more product,
    of all coarser levels' rows, whose blocks of their own columns are kept. One product of all
    rows and all columns took 2.5 ms of a 640x360 P-frame's iteration, its gradient as much, for
    six times the values read (a level's rows by every level's columns)."""
    rows, finest = motion.shape[0] // 2, layout.finest_width
    along_x = (motion @ layout.along_x).view(2, rows, -1)  # dy, dx at every level's columns
    fine, coarse = along_x.split([finest, along_x.shape[2] - finest], dim=2)
    fine_read = _along_y(layout.finest_along_y, fine)
    if layout.finest_rows is not None:
        fine_read = fine_read.index_select(0, layout.finest_rows)
    fine_read = fine_read.view(-1, 2, finest).transpose(0, 1).reshape(2, -1)
    coarse_read = torch.index_select(_along_y(layout.coarse_along_y, coarse).view(-1), 0, layout.coarse_at)
    return torch.cat([fine_read, coarse_read.view(2, -1)], dim=1)


def _along_y(along_y: torch.Tensor, along_x: torch.Tensor) -> torch.Tensor:
    """``along_y`` (rows, m) times dy and dx along x (2, m, columns): each row's dy values, then its dx."""
    return along_y @ along_x.transpose(0, 1).reshape(along_x.shape[1], -1)


class _MovedRead(torch.autograd.Function):
    """The read of :func:`warp`'s padded grids at the positions that the motion ``read`` gives
    (in pixels: dy, then dx, at every sample), with its gradient in ``read``.

    A fit trains the motion through the warp of its reference's grids, which are constants;
    autograd through the positions, the kernel weights and the 4 x 4 sums was most of a
    P-frame's iteration (3 of 6.7 ms at 128x72, 55 of 77 ms at 640x360). Here the forward
    pass is the same operators (the same values, bit for bit), and when the motion is trained
    it also reads each value's derivatives in the two positions (the kernel's derivative on
    one axis, the kernel on the other), so that the backward pass is one product.
    """

    @staticmethod
    def forward(ctx: Any, read: torch.Tensor, padded: torch.Tensor, layout: _WarpLayout) -> torch.Tensor:  # noqa: D102
        if ctx.needs_input_grad[1]:
            raise ValueError("the warp's gradient reaches the motion only: the grids it moves are a fit's constants")
        raw = layout.places + read.to(torch.float64) * layout.scales
        place = torch.clamp(raw, layout.lowest, layout.last)
        first = torch.floor(place)
        fraction = (place - first).view(-1).to(torch.float32)
        weights = cubic_weights(fraction).view(4, 2, -1)  # offset, axis, sample
        wy, wx = weights.unbind(1)
        corner = first.to(torch.int64)
        blocks = layout.block_starts + (corner[0] * layout.pitch + corner[1])
        length, at = padded.numel() - 3, blocks.view(-1)
        picked = [torch.index_select(padded[x:x + length], 0, at).view(4, -1) for x in range(4)]  # per x: y, sample
        along_x = _weighted_sum(picked, wx[:, None])
        if ctx.needs_input_grad[0]:
            slopes = cubic_slopes(fraction).view(4, 2, -1)
            moving = ((raw >= layout.lowest) & (raw <= layout.last)).to(torch.float32) * layout.scales.to(torch.float32)
            ctx.save_for_backward(moving * torch.stack([_weighted_sum(along_x, slopes[:, 0]),
                                                        _weighted_sum(_weighted_sum(picked, slopes[:, 1, None]), wy)]))
        return _weighted_sum(along_x, wy)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:  # noqa: D102
        (slope,) = ctx.saved_tensors
        return slope * grad, None, None


def _weighted_sum(values: torch.Tensor | list[torch.Tensor], weights: torch.Tensor) -> torch.Tensor:
    """sum_k values[k] * weights[k], accumulated from k = 0: four fused steps over a
    quarter of the data each, where a product and a reduction would make and read it whole."""
    terms, factors = (values.unbind(0) if isinstance(values, torch.Tensor) else values), weights.unbind(0)
    total = terms[0] * factors[0]
    for k in range(1, len(terms)):
        total.addcmul_(terms[k], factors[k])
    return total


def moved(matrices: list[torch.Tensor], motion: torch.Tensor, levels: int, width: int, height: int,
          finest_rows: torch.Tensor | None = None) -> list[torch.Tensor]:
    """A latent field's ``matrices`` (its ``levels`` grids, then its layers) with the grids
    :func:`warp`-ed by ``motion`` (grid 0 only at ``finest_rows``, when given) and the layers as they are."""
    return warp(matrices[:levels], motion, width, height, finest_rows) + matrices[levels:]


#: Edge samples :func:`warp` pads a grid with, before and after it on each axis: a tap reaches from
#: one sample before a position (at least -1) to two after (at most the size).
PAD_BEFORE, PAD_AFTER = 2, 3


class _WarpLayout(NamedTuple):
    """What :func:`warp` needs of the grids' shapes alone, per sample of all levels laid end to end
    (and, for a batch, the rows of grid 0 it moves)."""

    along_x: torch.Tensor  #: (n, all levels' columns): every level's reader of the motion along x, side by side
    finest_width: int  #: grid 0's columns, the first in along_x
    finest_along_y: torch.Tensor  #: (grid 0's rows, m): grid 0's reader along y
    finest_rows: torch.Tensor | None  #: the rows of grid 0 moved (None: every row)
    coarse_along_y: torch.Tensor  #: (the other levels' rows, m): their readers along y, one above the other
    coarse_at: torch.Tensor  #: dy, then dx, of each coarser sample in coarse_along_y @ (dy, dx along x of their columns)
    places: torch.Tensor  #: (2, samples): each sample's own row and column (float64)
    scales: torch.Tensor  #: (2, samples): pixels to samples of its level, along y and x
    lowest: torch.Tensor  #: -1 (float64, no dimensions, as clamp takes both bounds as tensors): positions clamp to it
    last: torch.Tensor  #: (2, samples): its level's size along y and x (float64): positions clamp to it
    padding: torch.Tensor  #: each padded sample's place in the grids laid end to end (an edge sample for the padding)
    block_starts: torch.Tensor  #: (4, samples), int64: where a block's rows lie in the padded grids at its level's (0, 0)
    pitch: int  #: the padded grids' row pitch: a floored position (row, column) moves its block by row * pitch + column
    counts: tuple[int, ...]  #: samples per level


@lru_cache(maxsize=16)
def _warp_layout(shapes: tuple[tuple[int, int], ...], rows: int, columns: int, width: int, height: int,
                 device: torch.device) -> _WarpLayout:
    """The :class:`_WarpLayout` of grids of ``shapes`` moved by an (2 ``rows``, ``columns``) motion
    grid in a ``width`` x ``height`` stream: built once per stream size, as a fit warps every step."""
    counts = tuple(h * w for h, w in shapes)
    repeat = torch.tensor(counts, device=device)
    pitch = max(w for _, w in shapes) + PAD_BEFORE + PAD_AFTER
    first_rows = np.cumsum([0] + [h + PAD_BEFORE + PAD_AFTER for h, _ in shapes[:-1]])

    def per_sample(values: list[float]) -> torch.Tensor:
        """One value per level, repeated for each of its samples (float64)."""
        return torch.repeat_interleave(torch.tensor(values, dtype=torch.float64, device=device), repeat)

    grid_rows = [torch.arange(h, dtype=torch.float64, device=device)[:, None].expand(h, w).reshape(-1) for h, w in shapes]
    grid_columns = [torch.arange(w, dtype=torch.float64, device=device)[None, :].expand(h, w).reshape(-1) for h, w in shapes]
    starts = per_sample([int(r) * pitch + (PAD_BEFORE - 1) * pitch + PAD_BEFORE - 1 for r in first_rows])
    last = torch.stack([per_sample([h for h, _ in shapes]), per_sample([w for _, w in shapes])])
    return _WarpLayout(
        along_x=torch.cat([reader(w, columns, device).T for _, w in shapes], dim=1),
        finest_width=shapes[0][1],
        finest_along_y=reader(shapes[0][0], rows, device),
        finest_rows=None,
        coarse_along_y=torch.cat([reader(h, rows, device) for h, _ in shapes[1:]]) if len(shapes) > 1
        else torch.zeros(0, rows, device=device),
        coarse_at=_coarse_at(shapes[1:], device),
        places=torch.stack([torch.cat(grid_rows), torch.cat(grid_columns)]),
        scales=torch.stack([per_sample([h / height for h, _ in shapes]), per_sample([w / width for _, w in shapes])]),
        lowest=torch.tensor(-1.0, dtype=torch.float64, device=device),
        last=last,
        padding=_padding(shapes, pitch, device),
        block_starts=(starts + torch.arange(4, dtype=torch.float64, device=device)[:, None] * pitch).to(torch.int64),
        pitch=pitch,
        counts=counts,
    )


def _finest_rows(kept: _WarpLayout, rows: torch.Tensor, width: int) -> _WarpLayout:
    """The layout of grid 0's samples in ``rows`` (of ``width`` samples each) and every other grid's,
    from ``kept``, that of as many rows (:func:`_rows_kept`): each kept sample's position, bounds
    and block as they were, so that it is moved the same.

    A fit asks this every iteration, with new rows. Only grid 0's own rows depend on which rows
    they are: its scales, bounds and block starts are the same at every sample, so those of any
    ``len(rows)`` rows are made once, where gathering them took 2.7 ms of a 640x360 P-frame's
    iteration on one core."""
    places = kept.places.clone()
    places[0, :len(rows) * width].view(len(rows), width).copy_(rows[:, None])
    return kept._replace(places=places, finest_rows=rows)


@lru_cache(maxsize=16)
def _rows_kept(shapes: tuple[tuple[int, int], ...], rows: int, columns: int, width: int, height: int,
               device: torch.device, count: int) -> _WarpLayout:
    """:func:`_warp_layout` for ``count`` rows of grid 0 and every other grid's samples, the rows'
    places along y left for :func:`_finest_rows` to fill in."""
    layout = _warp_layout(shapes, rows, columns, width, height, device)
    first, kept = layout.counts[0], count * width

    def cut(per_sample: torch.Tensor) -> torch.Tensor:
        """Grid 0's first ``count`` rows, then the other grids' samples, of a (k, samples) tensor."""
        return torch.cat([per_sample[:, :kept], per_sample[:, first:]], dim=1)

    return layout._replace(places=cut(layout.places), scales=cut(layout.scales), last=cut(layout.last),
                           block_starts=cut(layout.block_starts), counts=(kept,) + layout.counts[1:])


def _padding(shapes: tuple[tuple[int, int], ...], pitch: int, device: torch.device) -> torch.Tensor:
    """Where each sample of the padded grids of :func:`warp` (level after level, each of its
    rows ``pitch`` long) lies in the grids' samples laid end to end, row-major: the edge
    sample nearest it in its own level, as replicate padding takes."""
    places, start = [], 0
    for h, w in shapes:
        rows = np.clip(np.arange(-PAD_BEFORE, h + PAD_AFTER), 0, h - 1)
        columns = np.clip(np.arange(-PAD_BEFORE, pitch - PAD_BEFORE), 0, w - 1)
        places.append((start + rows[:, None] * w + columns).reshape(-1))
        start += h * w
    return torch.from_numpy(np.concatenate(places)).to(device)


def _coarse_at(shapes: tuple[tuple[int, int], ...], device: torch.device) -> torch.Tensor:
    """Where dy, then dx, at each sample of grids of ``shapes`` (in order, row-major) lies in the
    flattened (all rows, 2 x all columns) product of :func:`_along_y`: level l's block sits at its
    first row and, for dx, one width of all columns further on."""
    width = sum(w for _, w in shapes)
    row0, column0 = np.cumsum([0] + [h for h, _ in shapes]), np.cumsum([0] + [w for _, w in shapes])
    places = [((row0[k] + np.arange(h))[:, None] * 2 * width + column0[k] + np.arange(w)).reshape(-1)
              for k, (h, w) in enumerate(shapes)]
    flat = np.concatenate(places) if places else np.zeros(0, dtype=np.int64)
    return torch.from_numpy(np.concatenate([flat, flat + width])).to(device)


#: The largest factor between a level's width and the frame's that the fused kernel reads by phases.
PHASED_FACTOR = 64


@lru_cache(maxsize=16)
def _read_layout(shapes: tuple[tuple[int, ...], ...], width: int, height: int) -> ReadLayout:
    """How the fused kernel reads the coarse levels of ``shapes`` in a ``width`` x ``height`` frame
    (:class:`~nfcodec.field.fused.ReadLayout`): along y by :func:`render_taps`; along x where a
    level's factor f (a power of two up to :data:`PHASED_FACTOR`) divides the width, pixel j f + p
    reads samples j - 2 to j + 2 with p's weights, the same for every j (with the samples past
    each end the end's, as :func:`render_taps` clamps them), else by :func:`render_taps`."""
    cpu = torch.device("cpu")
    y_taps: list[torch.Tensor] = []
    y_weights: list[torch.Tensor] = []
    x_taps: list[torch.Tensor] = []
    x_weights: list[torch.Tensor] = []
    factors: list[int] = []
    coefs: list[torch.Tensor] = []
    for level, (rows, columns) in enumerate(shapes[1:], start=1):
        a = level_kernel(level)
        for (index, weights), taps, into in ((render_taps(height, rows, cpu, a), y_taps, y_weights),
                                             (render_taps(width, columns, cpu, a), x_taps, x_weights)):
            taps.append(index.to(torch.int32))
            into.append(weights)
        factor = width // columns
        phased = factor * columns == width and factor <= PHASED_FACTOR and factor & (factor - 1) == 0
        factors.append(factor if phased else 0)
        coefs.append(_phase_weights(factor, a).repeat(1, PHASED_FACTOR // factor) if phased else torch.zeros(5, PHASED_FACTOR))
    if not factors:  # grid 0 alone
        no_taps, no_weights = torch.zeros(1, dtype=torch.int32), torch.zeros(1)
        return ReadLayout(height, no_taps, no_weights, (), no_weights, no_taps, no_weights)
    return ReadLayout(height, torch.stack(y_taps).contiguous(), torch.stack(y_weights).contiguous(), tuple(factors),
                      torch.stack(coefs).contiguous(), torch.stack(x_taps).contiguous(), torch.stack(x_weights).contiguous())


def _phase_weights(factor: int, a: float) -> torch.Tensor:
    """The (5, factor) weights with which pixel j factor + p of an axis reads samples j - 2 to j + 2
    of a level ``factor`` times coarser (Keys' kernel of parameter ``a``; column p, one per phase)."""
    u = (2 * torch.arange(factor, dtype=torch.float64) + 1) / (2 * factor) - 0.5  # past sample j, in (-1/2, 1/2)
    first = torch.floor(u)
    places = first.to(torch.int64)[None, :] + torch.arange(1, 5)[:, None]  # samples first - 1 to first + 2 of j - 2 to j + 2
    return torch.zeros(5, factor, dtype=torch.float64).scatter_(0, places, cubic_weights(u - first, a)).to(torch.float32)


def _parts() -> int:
    """The runs an I-frame's squared error is made in: 1 in a fit's step, whose split loss already
    runs its terms on the fit's threads; 2 at once for a score, made without a gradient and alone."""
    return 1 if torch.is_grad_enabled() else 2


@lru_cache(maxsize=16)
def _motion_readers(shapes: tuple[tuple[int, ...], ...], rows: int, columns: int) -> MotionReaders:
    """How :func:`~nfcodec.field.fused.moved_samples` reads an (2 ``rows``, ``columns``) motion grid
    at the samples of grids of ``shapes``: as :func:`warp` does, by :func:`render_taps` of each level's
    size, with Keys' kernel of :data:`KEYS_A`."""
    cpu = torch.device("cpu")
    along = [[render_taps(size, motion_size, cpu) for size in sizes]
             for sizes, motion_size in (([h for h, _ in shapes], rows), ([w for _, w in shapes], columns))]
    (y_taps, y_weights), (x_taps, x_weights) = ((torch.cat([t for t, _ in axis]).t().to(torch.int32).contiguous(),
                                                 torch.cat([w for _, w in axis]).t().contiguous()) for axis in along)
    return MotionReaders(y_taps, y_weights, x_taps, x_weights, _keys_polynomials(KEYS_A, torch.float32, cpu).contiguous())


@lru_cache(maxsize=64)
def reader(length: int, size: int, device: torch.device, a: float = KEYS_A) -> torch.Tensor:
    """The (length, size) matrix that reads an axis of ``size`` samples at the pixel centres of a
    rendering ``length`` long with Keys' kernel of parameter ``a`` (:func:`render_taps`: row k
    holds pixel k's weights, clamped taps added)."""
    index, weights = render_taps(length, size, device, a)
    return torch.zeros(length, size, device=device).scatter_add_(1, index, weights)


class LatentField:
    """A latent-grid field with fixed matrices (its grids, then its layers), queried at any
    coordinates or rendered at any size (coordinates and colours as
    :class:`~nfcodec.field.kinds.Field` states them)."""

    def __init__(self, architecture: LatentArchitecture, matrices: list[torch.Tensor],
                 extent: tuple[float, float] = (1.0, 1.0)) -> None:
        self.architecture = architecture
        self.grids = matrices[:architecture.levels]
        self.weights = matrices[architecture.levels:]
        self.extent = extent

    @property
    def device(self) -> torch.device:
        """The device the matrices (and so the renderings) are on."""
        return self.weights[0].device

    def query(self, coords: torch.Tensor) -> torch.Tensor:
        """RGB at (N, 2) coordinates, as (N, 3) floats."""
        coords = coords.to(self.device, torch.float64)
        features = []
        with torch.no_grad():
            for level, grid in enumerate(self.grids):
                (yi, yw), (xi, xw) = (axis_taps((coords[:, d] / self.extent[d] + 1) * grid.shape[1 - d] / 2 - 0.5,
                                                grid.shape[1 - d], level_kernel(level)) for d in (1, 0))
                features.append((grid[yi[:, :, None], xi[:, None, :]] * yw[:, :, None] * xw[:, None, :]).sum(dim=(1, 2)))
            return mlp(self.weights, torch.stack(features).t())

    def render(self, width: int, height: int) -> np.ndarray:
        """The whole frame sampled at ``width`` x ``height`` pixel centres, as an
        (H, W, 3) uint8 RGB array, a tile of rows at a time."""
        return self.render_tensor(width, height).cpu().numpy()

    def render_tensor(self, width: int, height: int) -> torch.Tensor:
        """:meth:`render` as an (H, W, 3) uint8 tensor on the field's device."""
        out = torch.empty(height, width, 3, dtype=torch.uint8, device=self.device)
        widest = max(max(weight.shape) for weight in self.weights)
        tile = max(1, RENDER_TILE // (widest * width))
        with torch.no_grad():
            for first in range(0, height, tile):
                rows = range(first, min(first + tile, height))
                colours = mlp(self.weights, latent_features(self.grids, width, height, rows))
                to_uint8(colours, out[rows.start:rows.stop].view(-1, 3))
        return out


class LatentPixels:
    """The pixels of a ``width`` x ``height`` frame of the latent-grid field: the grids
    are read at the pixel centres each step, since the fit trains them."""

    def __init__(self, architecture: LatentArchitecture, width: int, height: int, device: torch.device) -> None:
        self.architecture = architecture
        self.width, self.height = width, height
        self.device = device

    def fresh(self, generator: torch.Generator) -> list[torch.Tensor]:
        """Zero grids and random layer weights (U(±1/√in), as ``nn.Linear`` draws them)."""
        grids = [torch.zeros(shape, device=self.device)
                 for shape in self.architecture.grid_shapes(self.width, self.height)]
        return grids + init_weights(self.architecture, generator, self.device)

    def sample(self, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        """A random batch of about ``batch_size`` pixels: whole image rows, distinct and in
        order, so that the grids are read along rows as when rendering (a few times faster
        than reading scattered pixels)."""
        count = min(self.height, max(1, round(batch_size / self.width)))
        rows = torch.randperm(self.height, generator=generator)[:count].sort().values
        return (rows[:, None] * self.width + torch.arange(self.width)).reshape(-1).to(self.device)

    def colours(self, matrices: list[torch.Tensor], rows: torch.Tensor | None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` (all by default; else whole image rows, as :meth:`sample`
        draws them) of the field of ``matrices``."""
        levels = self.architecture.levels
        return mlp(matrices[levels:], latent_features(matrices[:levels], self.width, self.height,
                                                      None if rows is None else self.image_rows(rows)))

    @property
    def fused(self) -> bool:
        """Whether :meth:`squared_error` and :meth:`adapted_squared_error` run the compiled kernels:
        on the CPU where they are built, and where every coarse level lies between the pixel centres
        (all but 1-pixel frames)."""
        grids = self.architecture.grid_shapes(self.width, self.height)
        return (self.device.type == "cpu" and kernel_available()
                and all(shape != (self.height, self.width) for shape in grids[1:]))

    def squared_error(self, matrices: list[torch.Tensor], rows: torch.Tensor, wanted: torch.Tensor) -> torch.Tensor:
        """The sum of squared errors of :meth:`colours` of ``rows`` (whole image rows) against
        ``wanted`` (3, len(rows)), with its gradient in ``matrices``: on the CPU by the fused
        kernel where it is built (:mod:`~nfcodec.field.fused`), else by torch's operators."""
        if not self.fused:
            return squared_error(self.colours(matrices, rows), wanted)
        levels = self.architecture.levels
        shapes = tuple(tuple(m.shape) for m in matrices[:levels])
        return fused_squared_error(matrices[:levels], matrices[levels:], self.image_rows(rows), wanted,
                                   _read_layout(shapes, self.width, self.height), parts=_parts())

    def adapted_squared_error(self, reference: list[torch.Tensor] | Blend, lora: LoRA, rows: torch.Tensor,
                              wanted: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """The sum of squared errors of :meth:`adapted` of ``rows`` (whole image rows) against
        ``wanted`` (3, len(rows)), with its gradient in the factors and the motion: where the kernels
        run (:attr:`fused`), the grids moved by ``warp.c`` (grid 0 at the batch's rows only) and the
        error made by the fused kernel, the batch's rows in two runs at once (P-frames are not split
        into terms: each term would warp again); else by torch's operators."""
        if not self.fused:
            return squared_error(self.adapted(reference, lora, rows, motion), wanted)
        levels = self.architecture.levels
        image_rows = self.image_rows(rows)
        matrices = matrices_of(reference)
        layers = [m + lora.delta_weight(i) for i, m in enumerate(matrices) if i >= levels]
        if motion is None:
            grids = [m + lora.delta_weight(i) for i, m in enumerate(matrices[:levels])]
        else:
            grids = self._moved_rows(reference, lora, motion, image_rows)
        shapes = tuple(tuple(grid.shape) for grid in matrices[:levels])
        return fused_squared_error(grids, layers, image_rows, wanted, _read_layout(shapes, self.width, self.height),
                                   finest_picked=motion is not None, parts=2)

    def _moved_rows(self, reference: list[torch.Tensor] | Blend, lora: LoRA, motion: torch.Tensor,
                    image_rows: torch.Tensor) -> list[torch.Tensor]:
        """The grids of ``reference`` moved by ``motion`` (:func:`~nfcodec.field.fused.moved_samples`; a
        :class:`~.blend.Blend`'s two each by its half, then blended), ``lora``'s updates added: grid 0 at
        ``image_rows`` only, as :meth:`adapted` moves it for a batch."""
        levels = self.architecture.levels

        def move(matrices: list[torch.Tensor], grid: torch.Tensor) -> list[torch.Tensor]:
            grids = matrices[:levels]
            shapes = tuple(tuple(g.shape) for g in grids)
            return [moved_samples(grids, grid, _motion_readers(shapes, grid.shape[0] // 2, grid.shape[1]),
                                  self.width, self.height, image_rows)]

        samples = moved_reference(reference, move, motion)[0]
        deltas = [lora.delta_rows(0, image_rows)] + [lora.delta_weight(i) for i in range(1, levels)]
        return [part.view(delta.shape) + delta for part, delta in zip(samples.split([d.numel() for d in deltas]), deltas)]

    def image_rows(self, pixels: torch.Tensor) -> torch.Tensor:
        """The image rows that ``pixels``, whole rows as :meth:`sample` draws them, consist of."""
        if pixels.numel() % self.width:
            raise SettingsError(f"the latent field trains on whole image rows of {self.width} pixels, "
                                f"as LatentPixels.sample draws them; got {pixels.numel()} pixels")
        return pixels[::self.width] // self.width

    def adapted(self, reference: list[torch.Tensor] | Blend, lora: LoRA, rows: torch.Tensor | None = None,
                motion: torch.Tensor | None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` with ``lora`` on top of the matrices of ``reference``, their grids
        first warped by ``motion`` when given (a :class:`~.blend.Blend`'s two networks each by its half
        of the grid, then blended; merged: every matrix is small). On a batch of rows the warp moves
        only those rows of grid 0, the only ones the batch reads."""
        matrices = matrices_of(reference)
        if motion is None:
            return self.colours([m + lora.delta_weight(i) for i, m in enumerate(matrices)], rows)
        levels = self.architecture.levels
        image_rows = None if rows is None else self.image_rows(rows)
        deltas = [lora.delta_weight(i) for i in range(len(matrices))]
        if image_rows is not None:
            deltas[0] = _gather(deltas[0], 0, image_rows)

        def move(weights: list[torch.Tensor], grid: torch.Tensor) -> list[torch.Tensor]:
            return moved(weights, grid, levels, self.width, self.height, image_rows)

        base = moved_reference(reference, move, motion)
        merged = [m + d for m, d in zip(base, deltas)]
        return mlp(merged[levels:], latent_features(merged[:levels], self.width, self.height, image_rows,
                                                    finest_picked=image_rows is not None))


@register
class LatentKind(FieldKind):
    """The latent-grid field, :class:`~nfcodec.format.LatentArchitecture`.

    A rendered pixel costs the layers' Σ in·out multiply-adds plus the bicubic reads:
    4 along y at the level's width and 4 along x per level, 4 + 4·2^-l for level l. A
    step trains grids and layers through the merged matrices, I- and P-frames alike:
    3x rendering (forward, then the gradients of activations and of parameters)."""

    encoding = "latent"
    architecture_type = LatentArchitecture
    architecture: LatentArchitecture

    def inputs(self) -> str:
        """The number of grids, and the motion's block size when P-frames move them."""
        block = self.architecture.motion_block
        return f"{self.architecture.levels} latent grids" + (f" moved by {block}x{block}-pixel motion" if block else "")

    def field(self, matrices: list[torch.Tensor], extent: tuple[float, float]) -> LatentField:
        """The :class:`LatentField` of a frame's grids and layers."""
        return LatentField(self.architecture, matrices, extent)

    def pixels(self, width: int, height: int, extent: tuple[float, float], device: torch.device) -> LatentPixels:
        """The :class:`LatentPixels` of a ``width`` x ``height`` frame (the grids span the frame
        whatever its ``extent``)."""
        return LatentPixels(self.architecture, width, height, device)

    def moved(self, matrices: list[torch.Tensor], motion: torch.Tensor, width: int, height: int) -> list[torch.Tensor]:
        """The grids :func:`warp`-ed by ``motion``, the layers as they are."""
        return moved(matrices, motion, self.architecture.levels, width, height)

    def render_macs(self) -> float:
        """The layers' Σ in·out plus Σ_l (4 + 4·2^-l) of the bicubic reads."""
        reads = sum(4 + 4 / 2**level for level in range(self.architecture.levels))
        return self.layer_macs() + reads

    def iframe_step_macs(self) -> float:
        """3x :meth:`render_macs`."""
        return 3 * self.render_macs()

    def pframe_step_macs(self, rank: int) -> float:
        """3x :meth:`render_macs`, whatever the rank: the factors are merged into the matrices."""
        return 3 * self.render_macs()
