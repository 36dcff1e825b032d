"""The neural field and its LoRA updates (torch).

Each field kind is a module that registers a :class:`~nfcodec.field.kinds.FieldKind`
under its header encoding name; importing this package registers them all.
"""

from .blend import Blend, blend, matrices_of
from .device import (
    DEVICES,
    available_cpus,
    fit_threads,
    keep_freed_memory,
    reproducible_threads,
    resolve_device,
    run_concurrently,
    thread_limit,
    useful_threads,
)
from .encoding import frame_extent, frequency_encoding, grid_features, pixel_grid
from .frames import rebuild
from .frequency import FrequencyKind, FrequencyPixels, NeuralField
from .kinds import Field, FieldKind, FramePixels, encodings, field_of, frame_pixels, kind_named, kind_of, register
from .latent import LatentField, LatentKind, LatentPixels, latent_features, moved, warp
from .lora import LoRA, adapted_mlp, factorize, init_lora, merge, truncate
from .network import init_weights, mlp, to_uint8
from .sums import average, squared_error, total

__all__ = [
    "Blend",
    "DEVICES",
    "Field",
    "FieldKind",
    "FramePixels",
    "FrequencyKind",
    "FrequencyPixels",
    "LatentField",
    "LatentKind",
    "LatentPixels",
    "LoRA",
    "NeuralField",
    "adapted_mlp",
    "available_cpus",
    "average",
    "encodings",
    "factorize",
    "field_of",
    "fit_threads",
    "frame_extent",
    "frame_pixels",
    "frequency_encoding",
    "grid_features",
    "init_lora",
    "init_weights",
    "keep_freed_memory",
    "kind_named",
    "kind_of",
    "latent_features",
    "matrices_of",
    "merge",
    "mlp",
    "moved",
    "pixel_grid",
    "rebuild",
    "blend",
    "register",
    "reproducible_threads",
    "resolve_device",
    "run_concurrently",
    "squared_error",
    "thread_limit",
    "to_uint8",
    "total",
    "truncate",
    "useful_threads",
    "warp",
]
