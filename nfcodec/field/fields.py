"""What the rest of nfcodec asks of a field, whichever architecture a stream holds.

:func:`field_of` makes the queryable field of a frame's matrices;
:func:`frame_pixels` gives what a fit trains through: the colours of a
stream-size frame's pixels as a function of the matrices, with or without a
LoRA update on top.
"""

from __future__ import annotations

import torch

from ..errors import SettingsError
from ..format import Architecture, FieldArchitecture, LatentArchitecture
from .encoding import grid_features
from .latent import LatentField, latent_features, moved
from .lora import LoRA, adapted_mlp
from .network import NeuralField, init_weights, mlp


def field_of(architecture: FieldArchitecture, matrices: list[torch.Tensor],
             extent: tuple[float, float]) -> NeuralField | LatentField:
    """The field a frame's ``matrices`` (as :meth:`~nfcodec.format.IFrame` orders them) make."""
    if isinstance(architecture, LatentArchitecture):
        return LatentField(architecture, matrices, extent)
    return NeuralField(architecture, matrices, extent)


class FrequencyPixels:
    """The pixels of a ``width`` x ``height`` frame of the frequency-encoded MLP: its
    encoding of the pixel centres is computed once and shared by every fit."""

    def __init__(self, architecture: Architecture, width: int, height: int, extent: tuple[float, float],
                 device: torch.device) -> None:
        self.architecture = architecture
        self.width, self.height = width, height
        self.device = device
        self.features = grid_features(width, height, extent, architecture.frequencies, device)

    def fresh(self, generator: torch.Generator) -> list[torch.Tensor]:
        """Random layer weights to start an I-frame's fit from."""
        return init_weights(self.architecture, generator, self.device)

    def sample(self, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        """A random batch of ``batch_size`` pixels (drawn with replacement)."""
        return torch.randint(self.width * self.height, (batch_size,), generator=generator).to(self.device)

    def colours(self, matrices: list[torch.Tensor], rows: torch.Tensor | None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` (all by default) of the field of ``matrices``."""
        return mlp(matrices, self.features if rows is None else self.features[rows])

    def adapted(self, matrices: list[torch.Tensor], lora: LoRA, rows: torch.Tensor | None = None,
                motion: None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` with ``lora`` on top of ``matrices``, without merging them
        (this field has no motion grid)."""
        if motion is not None:
            raise SettingsError("the frequency-encoded field has no motion grid")
        return adapted_mlp(matrices, lora, self.features if rows is None else self.features[rows])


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
                                                      None if rows is None else self._image_rows(rows)))

    def _image_rows(self, pixels: torch.Tensor) -> torch.Tensor:
        """The image rows that ``pixels``, whole rows as :meth:`sample` draws them, consist of."""
        if pixels.numel() % self.width:
            raise SettingsError(f"the latent field trains on whole image rows of {self.width} pixels, "
                                f"as LatentPixels.sample draws them; got {pixels.numel()} pixels")
        return pixels[::self.width] // self.width

    def adapted(self, matrices: list[torch.Tensor], lora: LoRA, rows: torch.Tensor | None = None,
                motion: torch.Tensor | None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` with ``lora`` on top of ``matrices``, their grids first
        warped by ``motion`` when given (merged: every matrix is small)."""
        if motion is not None:
            matrices = moved(matrices, motion, self.architecture.levels, self.width, self.height)
        return self.colours([m + lora.delta_weight(i) for i, m in enumerate(matrices)], rows)


FramePixels = FrequencyPixels | LatentPixels


def frame_pixels(architecture: FieldArchitecture, width: int, height: int, extent: tuple[float, float],
                 device: torch.device) -> FramePixels:
    """The pixels a fit of a ``width`` x ``height`` frame of ``architecture`` trains through."""
    if isinstance(architecture, LatentArchitecture):
        return LatentPixels(architecture, width, height, device)
    return FrequencyPixels(architecture, width, height, extent, device)
