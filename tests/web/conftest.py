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
from nfcodec.format import StreamReader, StreamWriter

from ..conftest import LATENT, TINY, encode_frames

GOLDEN = Path(__file__).resolve().parent.parent / "format" / "golden"
#: Few iterations: the tests check decoding, not quality.
QUICK = {"iframe_iterations": 20, "pframe_iterations": 3}
#: The 50-frame stream of the seek tests: an I-frame every KEYINT frames.
KEYINT = 10


@pytest.fixture(scope="session")
def web_streams(tmp_path_factory, synthetic_frames) -> dict[str, Path]:
    """{name: path}: golden streams of versions 14 to 10 and 5, and fresh encodes of each preset and mode
    (the default's with B-frames and without), among them ``seek_keyint``, 50 frames of the default field
    without B-frames, with an I-frame every KEYINT."""
    folder = tmp_path_factory.mktemp("web_streams")
    streams = {}
    for name in ("v14_default", "v14_bframes", "v13_default", "v13_bframes", "v12_default", "v12_moving",
                 "v11_default", "v11_modelled", "v10_default", "v10_moving", "v5_mlp_draft", "v5_latent"):
        streams[name] = Path(shutil.copy(GOLDEN / f"{name}.nfv", folder))
    small = [f[::2, ::2] for f in synthetic_frames]
    latent = replace(LATENT, iframe_iterations=20, pframe_iterations=2)
    encodes = {
        "default_sequential": (latent, synthetic_frames, {"adapt_bframes": False}),
        "default_low_delay": (latent, synthetic_frames, {"bframes": 0}),
        "default_independent": (latent, synthetic_frames, {"mode": "independent"}),
        "draft_sequential": (TINY, synthetic_frames, {}),
        "mlp": (EncodeSettings(preset="mlp", **QUICK), small[:3], {}),
        # The paper's 256 x 6 MLP is 330 000 multiply-adds a pixel: 8x6 pixels are enough.
        "paper": (EncodeSettings(preset="paper", **QUICK), [f[::4, ::4] for f in synthetic_frames[:3]], {}),
    }
    for name, (settings, frames, changes) in encodes.items():
        streams[name] = folder / f"{name}.nfv"
        encode_frames(streams[name], frames, settings, **changes)
    streams["seek_keyint"] = fifty_frames(streams["default_low_delay"], folder / "seek_keyint.nfv")
    return streams


def fifty_frames(source: Path, path: Path) -> Path:
    """A 50-frame stream with an I-frame every KEYINT frames, from the records of ``source``
    (6 frames, sequential) written again with new frame numbers: group g is frames 10 g to
    10 g + 9, its I-frame ``source``'s and its P-frames ``source``'s 1 to 5 in turn."""
    with source.open("rb") as stored:
        reader = StreamReader(stored, str(source))
        records = [reader.read_frame(k) for k in range(6)]
    with path.open("wb") as file:
        writer = StreamWriter(file, reader.header)
        for k in range(50):
            record = records[0] if k % KEYINT == 0 else records[1 + (k % KEYINT - 1) % 5]
            writer.write_frame(replace(record, frame=k, **({} if k % KEYINT == 0 else {"ref": k - 1})))
        writer.close()
    return path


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
