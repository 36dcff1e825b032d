"""The encoder: fits an I-frame network, then one LoRA per P-frame, and writes the stream.

:mod:`.settings` holds :class:`EncodeSettings`, the one value that decides an
encode; :mod:`.fit` holds the schedules, presets and fits and decides each
frame; :mod:`.stream` writes streams (crash-safe, resumable); :mod:`.jobs`
runs independent groups of pictures in parallel, locally or on Ray.
"""

from .estimate import EncodeEstimate, estimate_encode
from .fit import (
    PRESETS,
    SCENE_CUT_DB,
    TARGET_MARGIN_DB,
    FitProgress,
    FrameFitter,
    FrameReport,
    Preset,
    Schedule,
    fit_base,
    fit_full,
    fit_lora,
    frame_generator,
    psnr,
    with_steps,
)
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
    "with_steps",
]
