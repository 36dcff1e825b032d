"""The encoder: fits an I-frame network, then one LoRA per P-frame, and writes the stream.

:mod:`.settings` holds :class:`EncodeSettings`, the one value that decides an
encode; :mod:`.presets` the schedules and presets; :mod:`.rate` the rate term
of the fits, :mod:`.optimise` the optimiser loop they run, :mod:`.fits` the
fits; :mod:`.frames` decides each frame; :mod:`.stream` writes streams
(crash-safe, resumable); :mod:`.jobs` runs independent groups of pictures in
parallel, locally or on Ray.
"""

from .estimate import EncodeEstimate, estimate_encode
from .fits import fit_base, fit_full, fit_lora
from .frames import SCENE_CUT_DB, TARGET_MARGIN_DB, FitProgress, FrameFitter, FrameReport, frame_generator, psnr
from .presets import PRESETS, Preset, Schedule, with_iterations
from .settings import EncodeSettings
from .stream import Encoder, EncodeSummary, encode_file, partial_path

__all__ = [
    "PRESETS",
    "SCENE_CUT_DB",
    "TARGET_MARGIN_DB",
    "EncodeEstimate",
    "EncodeSettings",
    "EncodeSummary",
    "Encoder",
    "FitProgress",
    "FrameFitter",
    "FrameReport",
    "Preset",
    "Schedule",
    "encode_file",
    "estimate_encode",
    "fit_base",
    "fit_full",
    "fit_lora",
    "frame_generator",
    "partial_path",
    "psnr",
    "with_iterations",
]
