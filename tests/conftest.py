"""Shared fixtures: sample clips and small streams encoded once per session."""

from __future__ import annotations

import os

# Set before anything loads torch, which reads it once: the suite shares the machine with its own
# subprocesses, and OpenMP threads that wait passively give their core away instead of spinning
# (docs/notes.md#sharing-the-cpu), as the nfcodec command's do.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from nfcodec.encoder import Encoder, EncodeSettings
from nfcodec.media import read_frames

SAMPLES = Path(__file__).resolve().parent.parent / "samples"
SYNTHETIC = SAMPLES / "synthetic_64x48.mp4"
BBB_CALM = SAMPLES / "bbb_calm_128x72.mp4"
BBB_ACTION = SAMPLES / "bbb_action_128x72.mp4"

#: A network and schedule small enough for tests that check behaviour, not quality.
TINY = EncodeSettings(preset="draft", rank=4, iframe_iterations=60, pframe_iterations=8)
#: The default latent-grid field with few steps.
LATENT = EncodeSettings(iframe_iterations=80, pframe_iterations=10)


def encode_frames(path: Path, frames: list[np.ndarray], settings: EncodeSettings = TINY, **changes) -> list:
    """Encode ``frames`` into ``path`` with the Python API under ``settings`` with
    ``changes`` (e.g. ``mode="independent"``); return the frame reports."""
    h, w = frames[0].shape[:2]
    with open(path, "wb") as file:
        encoder = Encoder(file, replace(settings, **changes), width=w, height=h, fps=(24, 1), device="cpu")
        reports = [report for f in frames for report in encoder.encode(f)] + encoder.flush()
        encoder.close()
    return reports


@pytest.fixture(scope="session")
def synthetic_frames() -> list[np.ndarray]:
    """The first six frames of the synthetic sample, at 32x24."""
    return list(read_frames(str(SYNTHETIC), size=(32, 24), count=6))


@pytest.fixture(scope="session", params=["sequential", "independent"])
def tiny_stream(request, tmp_path_factory, synthetic_frames) -> Path:
    """A six-frame stream of the synthetic clip in each mode."""
    path = tmp_path_factory.mktemp("streams") / f"tiny_{request.param}.nfv"
    encode_frames(path, synthetic_frames, mode=request.param)
    return path


@pytest.fixture(scope="session", params=["sequential", "independent"])
def latent_stream(request, tmp_path_factory, synthetic_frames) -> Path:
    """A six-frame stream of the synthetic clip in each mode, of the default latent-grid field (in the
    sequential mode with B-frames in every group: frames 1 and 3 B-frames, 5 a P-frame on 4)."""
    path = tmp_path_factory.mktemp("streams") / f"latent_{request.param}.nfv"
    encode_frames(path, synthetic_frames, LATENT, mode=request.param, adapt_bframes=False)
    return path
