"""The frequency-encoded field f(p) = MLP(γ(p)) (paper, section 3): the field kind 'frequency'.

Its matrices are the MLP's layers, at any frame size; its input is the frequency
encoding γ of the pixel's coordinates (:mod:`nfcodec.field.encoding`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import SettingsError
from ..format import Architecture
from .blend import Blend, matrices_of
from .encoding import frequency_encoding, grid_features, pixel_grid
from .kinds import FieldKind, register
from .lora import LoRA, adapted_mlp
from .network import RENDER_TILE, init_weights, mlp, to_uint8
from .sums import squared_error

#: Renderings up to this many pixels keep their encoded grid for the next frame;
#: larger ones encode each tile as they go, so memory stays bounded.
CACHED_PIXELS = 1 << 18


class NeuralField:
    """A frequency-encoded field with fixed weights, queried at any coordinates or rendered at
    any size (coordinates and colours as :class:`~nfcodec.field.kinds.Field` states them)."""

    def __init__(
        self, architecture: Architecture, weights: list[torch.Tensor], extent: tuple[float, float] = (1.0, 1.0)
    ) -> None:
        self.architecture = architecture
        self.weights = weights
        self.extent = extent

    @property
    def device(self) -> torch.device:
        """The device the weights (and so the renderings) are on."""
        return self.weights[0].device

    def query(self, coords: torch.Tensor) -> torch.Tensor:
        """RGB at (N, 2) coordinates, as (N, 3) floats."""
        with torch.no_grad():
            features = frequency_encoding(coords.to(self.device, torch.float32), self.architecture.frequencies)
            return mlp(self.weights, features)

    def render(self, width: int, height: int) -> np.ndarray:
        """The whole frame sampled at ``width`` x ``height`` pixel centres, as an
        (H, W, 3) uint8 RGB array."""
        return self.render_tensor(width, height).cpu().numpy()

    def render_tensor(self, width: int, height: int) -> torch.Tensor:
        """:meth:`render` as an (H, W, 3) uint8 tensor on the field's device."""
        pixels = width * height
        cached = pixels <= CACHED_PIXELS
        if cached:
            features = grid_features(width, height, self.extent, self.architecture.frequencies, self.device)
        out = torch.empty(pixels, 3, dtype=torch.uint8, device=self.device)
        widest = max(max(shape) for shape in self.architecture.layer_shapes())
        step = max(1, RENDER_TILE // widest)
        with torch.no_grad():
            for first in range(0, pixels, step):
                last = min(first + step, pixels)
                if cached:
                    tile = features[first:last]
                else:
                    rows = range(first // width, (last - 1) // width + 1)
                    coords = pixel_grid(width, height, self.extent, self.device, rows)
                    tile = frequency_encoding(coords[first - rows.start * width : last - rows.start * width],
                                              self.architecture.frequencies)
                to_uint8(mlp(self.weights, tile), out[first:last])
        return out.reshape(height, width, 3)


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

    #: The frequency-encoded field's squared error is torch's operators'.
    fused = False

    def squared_error(self, matrices: list[torch.Tensor], rows: torch.Tensor, wanted: torch.Tensor) -> torch.Tensor:
        """The sum of squared errors of :meth:`colours` of ``rows`` against ``wanted`` (3, len(rows))."""
        return squared_error(self.colours(matrices, rows), wanted)

    def adapted(self, reference: list[torch.Tensor] | Blend, lora: LoRA, rows: torch.Tensor | None = None,
                motion: torch.Tensor | None = None) -> torch.Tensor:
        """RGB of pixels ``rows`` with ``lora`` on top of the matrices of ``reference``, without merging
        them (this field has no motion grid: ``motion`` must be None)."""
        if motion is not None:
            raise SettingsError(_NO_MOTION)
        matrices = matrices_of(reference)
        return adapted_mlp(matrices, lora, self.features if rows is None else self.features[rows])

    def adapted_squared_error(self, reference: list[torch.Tensor] | Blend, lora: LoRA, rows: torch.Tensor,
                              wanted: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """The sum of squared errors of :meth:`adapted` of ``rows`` against ``wanted`` (3, len(rows))."""
        return squared_error(self.adapted(reference, lora, rows, motion), wanted)


_NO_MOTION = "the frequency-encoded field has no motion grid"


@register
class FrequencyKind(FieldKind):
    """The frequency-encoded MLP, :class:`~nfcodec.format.Architecture`.

    Costs count the layers' multiply-adds (ReLU, bias and the encoding left out):
    rendering Σ in·out per pixel; an I-frame step (every weight trained) 3·Σ in·out,
    less in·out for the first layer, whose input needs no gradient; a P-frame step
    (frozen W, LoRA factors trained, the factored forward of
    :func:`~nfcodec.field.adapted_mlp`) 2·in·out + 3·r·(in + out) per layer, less
    in·out + r·in for the first layer."""

    encoding = "frequency"
    architecture_type = Architecture
    architecture: Architecture

    def inputs(self) -> str:
        """'frequency encoding L=' and the number of octaves."""
        return f"frequency encoding L={self.architecture.frequencies}"

    def field(self, matrices: list[torch.Tensor], extent: tuple[float, float]) -> NeuralField:
        """The :class:`NeuralField` of a frame's layer weights."""
        return NeuralField(self.architecture, matrices, extent)

    def pixels(self, width: int, height: int, extent: tuple[float, float], device: torch.device) -> FrequencyPixels:
        """The :class:`FrequencyPixels` of a ``width`` x ``height`` frame."""
        return FrequencyPixels(self.architecture, width, height, extent, device)

    def moved(self, matrices: list[torch.Tensor], motion: torch.Tensor, width: int, height: int) -> list[torch.Tensor]:
        """Refused: this field's P-frames carry no motion."""
        raise SettingsError(_NO_MOTION)

    def render_macs(self) -> float:
        """Σ in·out of the layers."""
        return self.layer_macs()

    def iframe_step_macs(self) -> float:
        """3·Σ in·out less the first layer's in·out."""
        first_in, first_out = self.layer_sizes()[0]
        return 3 * self.layer_macs() - first_in * first_out

    def pframe_step_macs(self, rank: int) -> float:
        """Σ (2·in·out + 3·r·(in + out)) less the first layer's in·out + r·in."""
        layers = self.layer_sizes()
        first_in, first_out = layers[0]
        return sum(2 * i * o + 3 * rank * (i + o) for i, o in layers) - first_in * first_out - rank * first_in
