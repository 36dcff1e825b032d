"""Field kinds: what nfcodec asks of a field, found by the header's encoding name.

A stream's header names its field's ``encoding`` ('frequency', 'latent'); the
:class:`FieldKind` registered under that name knows the field: its architecture
dataclass (format's, which knows the shapes), how to build the pixels a fit
trains through at a frame size and device, how to render a frame's matrices,
how a P-frame's motion moves them, and what a pixel costs. Everything outside
the kind's own module asks :func:`kind_of`, so a new field kind is one new
module that defines its kind with :func:`register` (imported by
:mod:`nfcodec.field`), besides its architecture in :mod:`nfcodec.format`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar, Protocol, TypeVar

import numpy as np
import torch

from ..errors import SettingsError
from .blend import Blend
from .lora import LoRA


class ArchitectureShapes(Protocol):
    """What a field kind reads of its architecture (a :mod:`nfcodec.format` dataclass): the
    encoding name its header map writes, and the shapes of its matrices."""

    @property
    def encoding(self) -> str:
        """The header map's ``encoding`` name."""

    def to_body(self) -> dict[str, Any]:
        """The header's architecture map, ``encoding`` among its keys."""

    def layer_shapes(self) -> list[tuple[int, int]]:
        """Shape (out, in + 1) of each linear layer's weight, bias as the last column."""

    def grid_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """(rows, columns) of each latent grid of a ``width`` x ``height`` stream."""

    def matrix_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The parameter matrices of a ``width`` x ``height`` stream, as an I-frame stores them."""

    def motion_shape(self, width: int, height: int) -> tuple[int, int] | None:
        """(rows, columns) of a P-frame's motion grid; None without motion."""


class Field(Protocol):
    """A frame's field with fixed matrices: queried at any coordinates or rendered at any size.

    The frame covers x in [-extent[0], extent[0]] and y in [-extent[1], extent[1]]
    (the longer side spans [-1, 1], see :func:`~nfcodec.field.frame_extent`); colours
    are RGB in [0, 1] (unclamped from :meth:`query`, clamped and rounded to uint8 by
    :meth:`render`)."""

    @property
    def device(self) -> torch.device:
        """The device the field's matrices (and so its renderings) are on."""

    def query(self, coords: torch.Tensor) -> torch.Tensor:
        """RGB at (N, 2) coordinates, as (N, 3) floats."""

    def render(self, width: int, height: int) -> np.ndarray:
        """The frame sampled at ``width`` x ``height`` pixel centres, as an (H, W, 3) uint8 RGB array."""

    def render_tensor(self, width: int, height: int) -> torch.Tensor:
        """:meth:`render` as an (H, W, 3) uint8 tensor on the field's device."""


class FramePixels(Protocol):
    """The pixels of a stream-size frame as a function of the field's matrices: what a fit trains through."""

    width: int
    height: int
    device: torch.device

    @property
    def fused(self) -> bool:
        """Whether :meth:`squared_error` and :meth:`adapted_squared_error` run compiled kernels (:mod:`~nfcodec.field.fused`)."""

    def fresh(self, generator: torch.Generator) -> list[torch.Tensor]:
        """The matrices an I-frame's fit starts from (random layers, drawn from ``generator``)."""

    def sample(self, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        """A random batch of about ``batch_size`` pixel numbers (row-major) to train a step on."""

    def colours(self, matrices: list[torch.Tensor], rows: torch.Tensor | None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` (all by default; else as :meth:`sample` draws them) of the field of ``matrices``."""

    def squared_error(self, matrices: list[torch.Tensor], rows: torch.Tensor, wanted: torch.Tensor) -> torch.Tensor:
        """The sum of squared errors of :meth:`colours` of ``rows`` against ``wanted`` (3, len(rows): a
        channel per row), with its gradient in ``matrices``."""

    def adapted(self, reference: list[torch.Tensor] | Blend, lora: LoRA, rows: torch.Tensor | None = None,
                motion: torch.Tensor | None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` with ``lora`` on top of the matrices of ``reference`` (moved by
        ``motion`` first, when given: a B-frame's :class:`~.blend.Blend` each of its two by its half)."""

    def adapted_squared_error(self, reference: list[torch.Tensor] | Blend, lora: LoRA, rows: torch.Tensor,
                              wanted: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """The sum of squared errors of :meth:`adapted` of ``rows`` against ``wanted`` (3, len(rows)),
        with its gradient in the factors and the motion."""


class FieldKind(ABC):
    """One kind of field, bound to a stream's architecture of that kind.

    A subclass names its header ``encoding`` and the format dataclass it reads
    (``architecture_type``), and implements building, rendering, motion and cost;
    the shapes come from the architecture, which format already validates."""

    encoding: ClassVar[str]
    architecture_type: ClassVar[type]

    def __init__(self, architecture: ArchitectureShapes) -> None:
        if not isinstance(architecture, self.architecture_type):
            raise SettingsError(f"field kind {self.encoding!r}: expected a {self.architecture_type.__name__}, "
                                f"got {type(architecture).__name__}")
        self.architecture = architecture

    def matrix_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The field's parameter matrices of a ``width`` x ``height`` stream, as an I-frame stores them."""
        return self.architecture.matrix_shapes(width, height)

    def layer_sizes(self) -> list[tuple[int, int]]:
        """(in, out) of each layer of the field's MLP, without the bias column."""
        return [(columns - 1, rows) for rows, columns in self.architecture.layer_shapes()]

    def layer_macs(self) -> int:
        """Multiply-adds per pixel of the field's MLP (bias adds and activations left out)."""
        return sum(i * o for i, o in self.layer_sizes())

    @abstractmethod
    def inputs(self) -> str:
        """What the field's MLP reads, in a few words, as ``nfcodec info`` describes the field."""

    @abstractmethod
    def field(self, matrices: list[torch.Tensor], extent: tuple[float, float]) -> Field:
        """The field a frame's ``matrices`` (as :meth:`matrix_shapes` orders them) make, over ``extent``."""

    @abstractmethod
    def pixels(self, width: int, height: int, extent: tuple[float, float], device: torch.device) -> FramePixels:
        """The pixels a fit of a ``width`` x ``height`` frame of half-extent ``extent`` trains through, on ``device``."""

    @abstractmethod
    def moved(self, matrices: list[torch.Tensor], motion: torch.Tensor, width: int, height: int) -> list[torch.Tensor]:
        """A ``width`` x ``height`` frame's ``matrices`` moved by a P-frame's ``motion`` grid
        (of :meth:`~nfcodec.format.Architecture.motion_shape`), before its update is added."""

    @abstractmethod
    def render_macs(self) -> float:
        """Multiply-adds per rendered pixel."""

    @abstractmethod
    def iframe_step_macs(self) -> float:
        """Multiply-adds per pixel of an I-frame training step (forward and backward)."""

    @abstractmethod
    def pframe_step_macs(self, rank: int) -> float:
        """Multiply-adds per pixel of a P-frame training step at ``rank`` (forward and backward)."""


_KINDS: dict[str, type[FieldKind]] = {}

Kind = TypeVar("Kind", bound=type[FieldKind])


def register(kind: Kind) -> Kind:
    """Make ``kind`` the field kind of its ``encoding`` name (a class decorator).

    Raises :class:`~nfcodec.errors.SettingsError` when another kind holds the name."""
    if _KINDS.get(kind.encoding, kind) is not kind:
        raise SettingsError(f"field kind {kind.__name__}: encoding {kind.encoding!r} is already "
                            f"{_KINDS[kind.encoding].__name__}'s")
    _KINDS[kind.encoding] = kind
    return kind


def encodings() -> list[str]:
    """The encoding names of every registered field kind, in registration order."""
    return list(_KINDS)


def kind_named(encoding: str) -> type[FieldKind]:
    """The field kind registered for header ``encoding``; :class:`~nfcodec.errors.SettingsError` if none is."""
    try:
        return _KINDS[encoding]
    except KeyError:
        raise SettingsError(f"expected a field encoding among {encodings()}, got {encoding!r}") from None


def kind_of(architecture: ArchitectureShapes) -> FieldKind:
    """The field kind of ``architecture`` (a header's), found by the encoding name its header map
    writes, bound to it."""
    return kind_named(architecture.encoding)(architecture)


def field_of(architecture: ArchitectureShapes, matrices: list[torch.Tensor], extent: tuple[float, float]) -> Field:
    """The field a frame's ``matrices`` (as :meth:`~nfcodec.format.IFrame` orders them) make."""
    return kind_of(architecture).field(matrices, extent)


def frame_pixels(architecture: ArchitectureShapes, width: int, height: int, extent: tuple[float, float],
                 device: torch.device) -> FramePixels:
    """The pixels a fit of a ``width`` x ``height`` frame of ``architecture`` trains through."""
    return kind_of(architecture).pixels(width, height, extent, device)
