"""The Python decoder API: random access, accumulation, sizes, PyAV frames, errors."""

from __future__ import annotations

import random

import av
import numpy as np
import pytest
import torch

import nfcodec
from nfcodec.errors import FrameNotFoundError, MissingFileError, NotAStreamError
from nfcodec.field import NeuralField, moved

from .conftest import SYNTHETIC


def test_random_access_equals_front_to_back(tiny_stream, latent_stream):
    for path in (tiny_stream, latent_stream):
        _random_access_equals_front_to_back(path)


def _random_access_equals_front_to_back(tiny_stream) -> None:
    with nfcodec.open(tiny_stream) as stream:
        sequence = list(stream)
    order = list(range(len(sequence)))
    random.Random(0).shuffle(order)
    with nfcodec.open(tiny_stream) as stream:
        for k in order + order[::-1]:
            assert np.array_equal(stream[k], sequence[k]), k


def test_stream_properties(tiny_stream):
    with nfcodec.open(tiny_stream) as stream:
        assert len(stream) == 6 and stream.width == 32 and stream.height == 24
        assert stream.fps == 24 and stream.duration == pytest.approx(0.25)
        assert stream.complete
        assert stream[0].shape == (24, 32, 3) and stream[0].dtype == np.uint8
        assert np.array_equal(stream[-1], stream[5])
        assert "6 frames" in repr(stream)


def test_seeking_renders_only_the_frame_asked_for(tiny_stream, monkeypatch):
    calls = []
    original = NeuralField.render_tensor
    monkeypatch.setattr(NeuralField, "render_tensor", lambda self, w, h: calls.append((w, h)) or original(self, w, h))
    with nfcodec.open(tiny_stream) as stream:
        stream[5]
    assert calls == [(32, 24)]


def test_weights_accumulate_the_factors(tiny_stream, latent_stream):
    for path in (tiny_stream, latent_stream):
        _weights_accumulate_the_factors(path)


def _weights_accumulate_the_factors(tiny_stream) -> None:
    """Each matrix adds (B @ A) / r, r its own factors' rank (a latent grid's may be below the record's),
    after the record's motion has moved the reference's grids, and the finest grid its residual after that;
    a B-frame's reference is the blend of its two, each weighed by the other's distance, each moved first
    by its own half of the B-frame's motion (SPEC.md section 4); a repeat (rank 0) is its reference as it is."""
    with nfcodec.open(tiny_stream, device="cpu") as stream:
        reader = stream._reader
        base = [torch.from_numpy(w) for w in reader.read_frame(0).matrices]
        expected = {0: base}
        records = [reader.read_frame(k) for k in range(len(stream))]
        for k in sorted(range(1, len(stream)), key=lambda k: (records[k].type == "bframe", k)):  # P before B
            record = records[k]
            ref = expected[record.ref] if stream.mode == "sequential" else base
            motion = None if record.motion is None else torch.from_numpy(record.motion)
            levels = getattr(stream.header.architecture, "levels", 0)
            if record.type == "bframe":
                back, ahead = k - record.ref, record.forward - k
                a, b = torch.tensor(ahead / (back + ahead)), torch.tensor(back / (back + ahead))
                pair = [ref, expected[record.forward]]
                if motion is not None:
                    half = len(motion) // 2
                    pair = [moved(w, m, levels, stream.width, stream.height) for w, m in zip(pair, motion.split(half))]
                    motion = None
                ref = [x * a + y * b for x, y in zip(*pair)]
            if motion is not None:
                ref = moved(ref, motion, levels, stream.width, stream.height)
            matrices = [w + (torch.from_numpy(b) @ torch.from_numpy(a)) / a.shape[0] if record.rank else w
                        for w, a, b in zip(ref, record.lora_A, record.lora_B)]  # rank 0: a repeat of ref
            if record.residual is not None:
                matrices[0] = matrices[0] + torch.from_numpy(record.residual)
            expected[k] = matrices
        assert stream.version != 14 or stream.mode != "sequential" or "bframe" in [r.type for r in records]
        for k in range(1, len(stream)):
            assert all(torch.equal(g, e) for g, e in zip(stream.weights(k), expected[k])), k


def test_render_at_another_size(tiny_stream):
    with nfcodec.open(tiny_stream) as stream:
        native = stream[2].astype(np.float64)
        big = stream.frame(2, size=(64, 48)).astype(np.float64)
        small = stream.frame(2, size=(16, 12))
    assert big.shape == (48, 64, 3) and small.shape == (12, 16, 3)
    pooled = big.reshape(24, 2, 32, 2, 3).mean(axis=(1, 3))
    assert np.abs(pooled - native).mean() < 12  # the same picture, sampled finer


def test_av_frames(tiny_stream):
    with nfcodec.open(tiny_stream) as stream:
        frame = stream.av_frame(3)
        assert isinstance(frame, av.VideoFrame)
        assert (frame.width, frame.height, frame.format.name) == (32, 24, "rgb24")
        assert frame.pts == 3 and frame.time_base == stream.fps ** -1
        assert np.array_equal(frame.to_ndarray(), stream[3])
        assert [f.pts for f in stream.av_frames()] == list(range(6))


def test_open_a_file_object(tiny_stream):
    with open(tiny_stream, "rb") as file, nfcodec.open(file) as stream:
        assert len(stream) == 6
        stream[1]
    with nfcodec.open(tiny_stream) as stream:
        pass
    assert stream._file.closed


def test_errors(tiny_stream, tmp_path):
    with nfcodec.open(tiny_stream) as stream:
        with pytest.raises(FrameNotFoundError, match="frame 6 out of range"):
            stream[6]
        with pytest.raises(IndexError):
            stream[-7]
        with pytest.raises(TypeError):
            stream["1"]
        with pytest.raises(nfcodec.SettingsError):
            stream.frame(0, size=(0, 10))
    with pytest.raises(MissingFileError):
        nfcodec.open(tmp_path / "nothing.nfv")
    with pytest.raises(FileNotFoundError):
        nfcodec.open(tmp_path / "nothing.nfv")
    with pytest.raises(NotAStreamError):
        nfcodec.open(SYNTHETIC)
    assert issubclass(NotAStreamError, nfcodec.NfcodecError) and issubclass(NotAStreamError, ValueError)
