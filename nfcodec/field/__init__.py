"""The neural field and its LoRA updates (torch)."""

from .device import DEVICES, fit_threads, keep_freed_memory, reproducible_threads, resolve_device
from .encoding import frame_extent, frequency_encoding, grid_features, pixel_grid
from .fields import FramePixels, FrequencyPixels, LatentPixels, field_of, frame_pixels
from .frames import rebuild
from .latent import LatentField, latent_features, moved, warp
from .lora import LoRA, adapted_mlp, factorize, init_lora, merge, truncate
from .network import NeuralField, init_weights, mlp, to_uint8

__all__ = [
    "DEVICES",
    "FramePixels",
    "FrequencyPixels",
    "LatentField",
    "LatentPixels",
    "LoRA",
    "NeuralField",
    "adapted_mlp",
    "factorize",
    "field_of",
    "frame_pixels",
    "fit_threads",
    "frame_extent",
    "frequency_encoding",
    "grid_features",
    "init_lora",
    "init_weights",
    "keep_freed_memory",
    "latent_features",
    "merge",
    "mlp",
    "moved",
    "pixel_grid",
    "rebuild",
    "reproducible_threads",
    "resolve_device",
    "to_uint8",
    "truncate",
    "warp",
]
