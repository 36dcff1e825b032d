"""B-frames (format 13): the encoder's order, its choice of them per group, and their settings."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest

import nfcodec
from nfcodec.encoder import Encoder, EncodeSettings
from nfcodec.encoder.order import FrameOrder
from nfcodec.errors import SettingsError
from nfcodec.format import StreamReader

from ..conftest import LATENT, encode_frames

#: Every group with B-frames: nothing tried.
FIXED = replace(LATENT, adapt_bframes=False)


def kinds(path) -> list[tuple[str, int | None, int | None]]:
    with nfcodec.open(path, device="cpu") as stream:
        return [(e.kind, e.ref, e.forward) for e in stream.index]


def test_a_frame_waits_for_the_p_frame_after_it_and_flush_writes_what_waits(synthetic_frames):
    buffer = io.BytesIO()
    encoder = Encoder(buffer, FIXED, width=32, height=24, fps=(24, 1), device="cpu")
    assert [r.kind for r in encoder.encode(synthetic_frames[0])] == ["iframe"]
    assert encoder.encode(synthetic_frames[1]) == [] and encoder.frames == 1 and encoder.shown == 2
    assert [(r.frame, r.kind) for r in encoder.encode(synthetic_frames[2])] == [(1, "bframe"), (2, "pframe")]
    assert encoder.encode(synthetic_frames[3]) == []
    assert [(r.frame, r.kind) for r in encoder.flush()] == [(3, "pframe")]
    encoder.close()
    buffer.seek(0)
    with nfcodec.open(buffer, device="cpu") as stream:
        assert [(e.kind, e.ref, e.forward) for e in stream.index] == [
            ("iframe", None, None), ("bframe", 0, 2), ("pframe", 0, None), ("pframe", 2, None)]


def test_an_i_frame_leaves_the_fitter_no_reference_before_it(synthetic_frames):
    """A resume replays a group after a failed replay of more frames: nothing before its I-frame stays."""
    encoder = Encoder(io.BytesIO(), replace(FIXED, keyint=3), width=32, height=24, fps=(24, 1), device="cpu")
    for image in synthetic_frames[:3]:
        encoder.encode(image)
    assert sorted(encoder.fitter._anchors) == [0, 2]
    encoder.encode(synthetic_frames[3])
    assert sorted(encoder.fitter._anchors) == [3]


def test_no_b_frame_refers_across_an_i_frame(tmp_path, synthetic_frames):
    encode_frames(tmp_path / "k.nfv", synthetic_frames, FIXED, keyint=3)
    assert kinds(tmp_path / "k.nfv") == [
        ("iframe", None, None), ("bframe", 0, 2), ("pframe", 0, None),
        ("iframe", None, None), ("bframe", 3, 5), ("pframe", 3, None)]
    encode_frames(tmp_path / "k4.nfv", synthetic_frames[:4], FIXED, keyint=2)  # one frame after each I-frame
    assert [k for k, _, _ in kinds(tmp_path / "k4.nfv")] == ["iframe", "pframe"] * 2


@pytest.mark.parametrize("costs, bidirectional", [((1.08, 1.0), False), ((1.03, 1.0), True), ((0.5, 1.0), True)])
def test_each_group_keeps_b_frames_unless_its_first_frames_cost_more_with_them(tmp_path, synthetic_frames, monkeypatch,
                                                                               costs, bidirectional):
    """The trial's streams: with B-frames over BFRAME_MARGIN (1.05) times the low delay's cost, the
    records of an encode without B-frames; else those of an encode that gives every group B-frames."""
    costs = iter(costs * 2)  # each group's: the B-frames', then the low delay's
    real = FrameOrder._cost
    monkeypatch.setattr(FrameOrder, "_cost", lambda self, fitted: real(self, fitted) * 0 + next(costs))
    encode_frames(tmp_path / "tried.nfv", synthetic_frames, LATENT, keyint=3)
    monkeypatch.undo()
    encode_frames(tmp_path / "fixed.nfv", synthetic_frames, LATENT, keyint=3,
                  **({"adapt_bframes": False} if bidirectional else {"bframes": 0}))
    with open(tmp_path / "tried.nfv", "rb") as a, open(tmp_path / "fixed.nfv", "rb") as b:
        tried, fixed = StreamReader(a, "tried"), StreamReader(b, "fixed")
        assert [(e.kind, e.ref, e.size) for e in tried.entries] == [(e.kind, e.ref, e.size) for e in fixed.entries]
        for k in range(len(tried.entries)):
            assert all(np.array_equal(x, y) for x, y in zip(_tensors(tried.read_frame(k)), _tensors(fixed.read_frame(k))))
    assert ("bframe" in [k for k, _, _ in kinds(tmp_path / "tried.nfv")]) == bidirectional


def _tensors(record) -> list[np.ndarray]:
    return record.matrices if record.type == "iframe" else record.tensors()


def test_b_frames_need_a_moving_field_in_sequence_without_rate_control():
    assert EncodeSettings().bframe_count == 1 and EncodeSettings(bframes=0).bframe_count == 0
    assert EncodeSettings(mode="independent").bframe_count == 0 and EncodeSettings(target_psnr=30).bframe_count == 0
    assert EncodeSettings(preset="mlp").bframe_count == 0 and EncodeSettings(bframes=1).bframes is None  # the default
    for changes, message in (({"mode": "independent"}, "sequential mode"), ({"target_psnr": 30.0}, "rate control"),
                             ({"preset": "draft"}, "a field with motion")):
        with pytest.raises(SettingsError, match=message):
            EncodeSettings(bframes=2, **changes)
    with pytest.raises(SettingsError, match="adapt_bframes must be True or False"):
        EncodeSettings(adapt_bframes=1)
    header = EncodeSettings(bframes=0).to_header(32, 24, (24, 1))
    assert header.settings["bframes"] == 0 and EncodeSettings.from_header(header).bframe_count == 0


def test_the_summary_counts_b_frames_apart(capsys):
    from nfcodec.cli import _print_summary
    from nfcodec.encoder import EncodeSummary

    _print_summary("x.nfv", EncodeSummary(3, 900, [600], [200], [30.0, 31.0, 32.0], 1.0, bframe_bytes=[40]))
    assert "1 I-frames, 600 B each; 1 P-frames, 200 B each; 1 B-frames, 40 B each); PSNR" in capsys.readouterr().out
