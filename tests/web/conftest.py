"""Streams of every preset and mode for the browser player's tests, and what nfcodec decodes them to."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import nfcodec
from nfcodec.encoder import EncodeSettings

from ..conftest import LATENT, TINY, encode_frames

GOLDEN = Path(__file__).resolve().parent.parent / "format" / "golden"
#: Few iterations: the tests check decoding, not quality.
QUICK = {"iframe_iterations": 20, "pframe_iterations": 3}
#: The 50-frame stream of the seek tests: an I-frame every KEYINT frames.
KEYINT = 10


@pytest.fixture(scope="session")
def web_streams(tmp_path_factory, synthetic_frames) -> dict[str, Path]:
    """{name: path}: golden streams of versions 10 and 5, and fresh encodes of each preset and mode,
    among them ``seek_keyint``, 50 frames of the default field with an I-frame every KEYINT."""
    folder = tmp_path_factory.mktemp("web_streams")
    streams = {}
    for name in ("v10_default", "v10_moving", "v5_mlp_draft", "v5_latent"):
        streams[name] = Path(shutil.copy(GOLDEN / f"{name}.nfv", folder))
    small = [f[::2, ::2] for f in synthetic_frames]
    latent = replace(LATENT, iframe_iterations=20, pframe_iterations=2)
    encodes = {
        "default_sequential": (latent, synthetic_frames, {}),
        "default_independent": (latent, synthetic_frames, {"mode": "independent"}),
        "draft_sequential": (TINY, synthetic_frames, {}),
        "mlp": (EncodeSettings(preset="mlp", **QUICK), small[:3], {}),
        "paper": (EncodeSettings(preset="paper", **QUICK), small[:3], {}),
        "seek_keyint": (latent, (small * 9)[:50], {"keyint": KEYINT}),
    }
    for name, (settings, frames, changes) in encodes.items():
        streams[name] = folder / f"{name}.nfv"
        encode_frames(streams[name], frames, settings, **changes)
    return streams


@pytest.fixture(scope="session")
def fixtures_folder(web_streams, tmp_path_factory) -> Path:
    """The streams with what ``nfcodec.open`` decodes them to, for tests/web/decoder.test.mjs:
    ``manifest.json`` and, per stream, its weights (float32, every matrix of every frame) and frames (uint8 RGB)."""
    folder = tmp_path_factory.mktemp("web_fixtures")
    manifest = []
    for name, path in web_streams.items():
        with nfcodec.open(path, device="cpu") as stream:
            weights = [w.numpy().astype("<f4").ravel() for k in range(len(stream)) for w in stream.weights(k)]
            frames = np.stack([stream.frame(k) for k in range(len(stream))])
            count = len(stream)
        shutil.copy(path, folder / path.name)
        np.concatenate(weights).tofile(folder / f"{name}.weights")
        frames.tofile(folder / f"{name}.pixels")
        manifest.append({"name": name, "file": path.name, "frames": count, "weights": f"{name}.weights",
                         "pixels": f"{name}.pixels", "keyint": KEYINT})
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder
