"""The encoder: I-frame and LoRA fits, modes, determinism, progressive writing, quality."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import nfcodec
from nfcodec.encoder import PRESETS, Encoder, EncodeSettings, Schedule, encode_file, partial_path, psnr, with_iterations
from nfcodec.errors import SettingsError
from nfcodec.format import VERSION
from nfcodec.media import read_frames

from ..conftest import BBB_CALM, LATENT, SAMPLES, SYNTHETIC, TINY, encode_frames


@pytest.mark.slow
def test_same_seed_gives_the_same_bytes(tmp_path, synthetic_frames):
    a, b, c = tmp_path / "a.nfv", tmp_path / "b.nfv", tmp_path / "c.nfv"
    encode_frames(a, synthetic_frames[:3], seed=7)
    encode_frames(b, synthetic_frames[:3], seed=7)
    encode_frames(c, synthetic_frames[:3], seed=8)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


@pytest.mark.parametrize("mode, refs", [("sequential", [0, 1, 2]), ("independent", [0, 0, 0])])
def test_modes_choose_the_reference(tmp_path, synthetic_frames, mode, refs):
    path = tmp_path / "s.nfv"
    encode_frames(path, synthetic_frames[:4], mode=mode, rank=3)
    with nfcodec.open(path) as stream:
        assert stream.mode == mode
        assert [e.kind for e in stream.index] == ["iframe", "pframe", "pframe", "pframe"]
        assert [e.ref for e in stream.index[1:]] == refs
        assert stream.header.rank == 3


def test_sequential_frame_k_is_a_rank_r_times_k_update_of_the_base(tmp_path, synthetic_frames):
    path = tmp_path / "s.nfv"
    encode_frames(path, synthetic_frames[:4], rank=2)
    with nfcodec.open(path, device="cpu") as stream:
        base = stream.weights(0)[1].clone()
        for k in (1, 2, 3):
            delta = stream.weights(k)[1] - base  # hidden layer, 32 x 33
            assert torch.linalg.matrix_rank(delta).item() <= 2 * k


def test_encoder_reports_the_psnr_the_decoder_gives(tmp_path, synthetic_frames):
    path = tmp_path / "s.nfv"
    reports = encode_frames(path, synthetic_frames[:3])
    with nfcodec.open(path) as stream:
        for report, source in zip(reports, synthetic_frames):
            assert report.psnr == pytest.approx(psnr(stream[report.frame], source))
            assert report.bytes == stream.index[report.frame].size


def test_each_frame_is_on_disk_when_encoded(tmp_path, synthetic_frames):
    path = tmp_path / "live.nfv"
    with open(path, "wb") as file:
        encoder = Encoder(file, TINY, width=32, height=24, fps=(24, 1), device="cpu")
        for k, image in enumerate(synthetic_frames[:3]):
            encoder.encode(image)
            with nfcodec.open(path) as partial:
                assert len(partial) == k + 1 and not partial.complete
                partial[k]
        encoder.close()
    with nfcodec.open(path) as stream:
        assert stream.complete and len(stream) == 3


def test_encoder_rejects_frames_of_the_wrong_size(tmp_path, synthetic_frames):
    with open(tmp_path / "x.nfv", "wb") as file:
        encoder = Encoder(file, TINY, width=16, height=16, fps=(24, 1), device="cpu")
        with pytest.raises(SettingsError, match="expected a \\(16, 16, 3\\) uint8 image"):
            encoder.encode(synthetic_frames[0])


@pytest.mark.parametrize("kwargs, message", [
    ({"mode": "bidirectional"}, "mode must be one of"), ({"rank": 0}, "rank must be an integer in \\[1, 4096\\]"),
    ({"rank": True}, "rank must be"), ({"keyint": 0}, "keyint must be an integer at least 1"),
    ({"rd_lambda": -1e-4}, "rd_lambda must be a number in \\[0, 1\\]"), ({"rd_lambda": float("nan")}, "rd_lambda must be"),
    ({"rd_lambda": "high"}, "rd_lambda must be"), ({"target_psnr": float("nan")}, "target_psnr must be"),
    ({"target_psnr": 101}, "target_psnr must be"), ({"seed": -1}, "seed must be"), ({"preset": "huge"}, "preset must be"),
    ({"iframe_iterations": 0}, "iframe_iterations must be"),
])
def test_settings_are_validated_once_when_made(kwargs, message):
    with pytest.raises(SettingsError, match=message):
        EncodeSettings(**kwargs)


def test_the_encoder_refuses_an_unknown_device(tmp_path):
    with open(tmp_path / "x.nfv", "wb") as file, pytest.raises(SettingsError, match="device must be one of"):
        Encoder(file, TINY, width=16, height=16, fps=(24, 1), device="tpu")


def test_settings_travel_through_the_header_and_back():
    for settings in (TINY, EncodeSettings(), EncodeSettings(preset="paper", mode="independent", rank=3, rd_lambda=1e-3,
                                                            keyint=5, target_psnr=31.5, seed=9, pframe_iterations=7)):
        header = settings.to_header(32, 24, (24, 1), {"source": "clip.mp4", "start": 0, "frames": 3})
        assert EncodeSettings.from_header(header) == settings
        moves = settings.fits.architecture.motion_shape(32, 24) is not None  # the default latent field moves
        assert header.coding is None and header.version == (VERSION if moves else 5)
        assert header.steps == settings.fits.step_codes(32, 24)
    assert TINY.to_header(32, 24, (24, 1)).settings["keyint"] == 0  # "no keyframe interval" has one spelling
    older = EncodeSettings(preset="mlp").to_header(32, 24, (24, 1))  # 0.4 called this field "default"
    older = replace(older, settings={**older.settings, "preset": "default"})
    with pytest.raises(SettingsError, match="lacks the field and steps of preset 'default' as this version defines them"):
        EncodeSettings.from_header(older)
    with pytest.raises(SettingsError, match="lacks version 5 to 7 coding"):  # 0.5 and 0.6 wrote version 4
        EncodeSettings.from_header(replace(EncodeSettings().to_header(32, 24, (24, 1)), steps=None))


def test_a_step_budget_equal_to_the_presets_is_no_override():
    same = EncodeSettings(iframe_iterations=PRESETS["default"].iframe.max_iterations)
    assert same == EncodeSettings() and same.iframe_iterations is None


def test_the_group_rule():
    assert [EncodeSettings(keyint=3).starts_group(k) for k in range(7)] == [True, False, False, True, False, False, True]
    assert [EncodeSettings().starts_group(k) for k in range(3)] == [True, False, False]


@pytest.mark.parametrize("changes, message", [
    ({"patience": 0}, "patience must be at least 1"), ({"lr": 0.0}, "lr must be a positive"),
    ({"min_iterations": 20}, "min_iterations must be in"), ({"final_lr": 2.0}, "final_lr must be"),
    ({"batch_size": 0}, "batch_size must be"), ({"large": Schedule(lr=1.0, max_iterations=3)}, "needs a batch_size"),
    ({"beta2": 1.0}, "beta2 must be in"), ({"candidates": 0}, "candidates must be"), ({"trial": 1.5}, "trial must be"),
])
def test_schedules_are_validated(changes, message):
    with pytest.raises(SettingsError, match=message):
        Schedule(**{"lr": 1e-2, "max_iterations": 10, **changes})


def test_with_steps_replaces_budgets():
    preset = with_iterations(PRESETS["default"], iframe_iterations=10, pframe_iterations=5)
    assert preset.iframe.max_iterations == 10 and preset.iframe.min_iterations == 10
    assert preset.pframe.max_iterations == 5 and preset.architecture == PRESETS["default"].architecture
    with pytest.raises(SettingsError):
        with_iterations(preset, iframe_iterations=0)


@pytest.mark.parametrize("settings", [EncodeSettings(), EncodeSettings(rank=16, iframe_iterations=400)],
                         ids=["default", "rank 16"])
@pytest.mark.slow
def test_default_preset_reaches_30_db_on_big_buck_bunny(tmp_path, settings):
    """The claim of docs/notes.md#first-measurements on a shorter run: 4 frames of the calm BBB sample, the default settings,
    and rank 16 (on an I-frame of 400 steps and 600 rounded, to keep the suite short)."""
    frames = list(read_frames(str(BBB_CALM), count=4))
    path = tmp_path / "bbb.nfv"
    encode_frames(path, frames, settings)
    with nfcodec.open(path) as stream:
        scores = [psnr(decoded, source) for decoded, source in zip(stream, frames)]
    assert len(scores) == 4
    assert np.mean(scores) >= 30.0, scores
    assert min(scores) >= 29.0, scores


def test_interrupt_right_after_a_frame_is_written_keeps_it(tmp_path, monkeypatch):
    """The window between a record reaching the disk and encode() returning must not lose it."""
    original = Encoder.encode

    def encode_then_interrupt(self, image):
        original(self, image)
        raise KeyboardInterrupt

    monkeypatch.setattr(Encoder, "encode", encode_then_interrupt)
    out = tmp_path / "cut.nfv"
    with pytest.raises(KeyboardInterrupt):
        encode_file(str(SYNTHETIC), str(out), TINY, size=(32, 24), device="cpu")
    assert not out.exists()
    with nfcodec.open(partial_path(str(out))) as stream:
        assert len(stream) == 1


def test_failure_before_any_frame_leaves_no_file(tmp_path):
    out = tmp_path / "none.nfv"
    with pytest.raises(nfcodec.MediaError, match="no frames"):
        encode_file(str(SYNTHETIC), str(out), TINY, start=1000, device="cpu")
    assert not out.exists() and not os.path.exists(partial_path(str(out)))


def interrupt_after(monkeypatch, frames: int) -> None:
    """Make the encoder stop with KeyboardInterrupt once ``frames`` frames are written."""
    original = Encoder.encode

    def encode(self, image):
        if self.frames == frames:
            raise KeyboardInterrupt
        return original(self, image)

    monkeypatch.setattr(Encoder, "encode", encode)


def encode_interrupted(monkeypatch, out: Path, settings: EncodeSettings, written: int, **options) -> None:
    """Encode the synthetic clip to ``out`` until ``written`` frames are on disk, then stop as Ctrl-C does."""
    with monkeypatch.context() as patch:
        interrupt_after(patch, written)
        with pytest.raises(KeyboardInterrupt):
            encode_file(str(SYNTHETIC), str(out), settings, device="cpu", **options)


@pytest.mark.parametrize("base,mode,keyint", [(TINY, "sequential", None), (TINY, "sequential", 2),
                                              (TINY, "independent", 2), (LATENT, "sequential", 2),
                                              (LATENT, "sequential", None), (replace(LATENT, adapt_bframes=False),
                                                                              "sequential", None)])
@pytest.mark.slow
def test_resume_gives_the_bytes_of_an_uninterrupted_encode(tmp_path, monkeypatch, base, mode, keyint):
    settings = replace(base, mode=mode, keyint=keyint, seed=3)
    options = dict(size=(32, 24), frames=5, device="cpu")
    whole = tmp_path / "whole" / "clip.nfv"
    whole.parent.mkdir()
    encode_file(str(SYNTHETIC), str(whole), settings, **options)
    out = tmp_path / "clip.nfv"
    encode_interrupted(monkeypatch, out, settings, 3, size=(32, 24), frames=5)
    part = partial_path(str(out))
    with open(part, "ab") as file:  # the encoder died while writing the next record
        file.write(b"NFRC\x00\x10\x00\x00")
    summary = encode_file(str(SYNTHETIC), str(out), settings, resume=True, **options)
    assert summary.resumed_at == 3 and summary.frames == 5 and len(summary.psnr) == 2
    assert out.read_bytes() == whole.read_bytes()
    assert not os.path.exists(part)
    again = encode_file(str(SYNTHETIC), str(out), settings, resume=True, **options)  # finished: nothing to do
    assert again.already_finished and again.frames == 5 and out.read_bytes() == whole.read_bytes()


def test_resume_refuses_other_settings_and_keeps_the_partial_stream(tmp_path, monkeypatch):
    out = tmp_path / "clip.nfv"
    encode_interrupted(monkeypatch, out, TINY, 2, size=(32, 24))
    with pytest.raises(nfcodec.SettingsError, match="rank is 4, asked for 8"):
        encode_file(str(SYNTHETIC), str(out), replace(TINY, rank=8), size=(32, 24), resume=True, device="cpu")
    with pytest.raises(nfcodec.SettingsError, match="width is 32, asked for 16"):
        encode_file(str(SYNTHETIC), str(out), TINY, size=(16, 12), resume=True, device="cpu")
    with pytest.raises(nfcodec.SettingsError, match="preset is 'draft', asked for 'default'"):
        encode_file(str(SYNTHETIC), str(out), LATENT, size=(32, 24), resume=True, device="cpu")
    with pytest.raises(nfcodec.OutputExistsError, match="`resume` continues it"):
        encode_file(str(SYNTHETIC), str(out), TINY, size=(32, 24), device="cpu")
    with nfcodec.open(partial_path(str(out))) as stream:
        assert len(stream) == 2


@pytest.mark.slow
def test_resume_refuses_a_stream_of_another_format_version(tmp_path):
    """A partial version 11 stream (the golden one of the default preset, cut before its index as if
    its writer died) is not continued with version 12 records, and is left as it was."""
    from nfcodec.testing import records

    out = tmp_path / "clip.nfv"
    data = (Path(__file__).resolve().parents[1] / "format" / "golden" / "v11_default.nfv").read_bytes()
    part = Path(partial_path(str(out)))
    cut = data[:records(data)[-1][0]]
    part.write_bytes(cut)
    with pytest.raises(nfcodec.SettingsError, match=f"format version is 11, this encoder writes {VERSION}"):
        encode_file(str(SYNTHETIC), str(out), LATENT, size=(16, 12), resume=True, device="cpu")
    assert part.read_bytes() == cut


def test_a_forced_encode_leaves_the_finished_stream_until_it_finishes(tmp_path, monkeypatch):
    out = tmp_path / "clip.nfv"
    encode_file(str(SYNTHETIC), str(out), TINY, size=(32, 24), frames=3, device="cpu")
    finished = out.read_bytes()
    with pytest.raises(nfcodec.OutputExistsError):
        encode_file(str(SYNTHETIC), str(out), TINY, size=(32, 24), frames=3, device="cpu")
    with pytest.raises(nfcodec.SettingsError, match="is a finished stream with other settings"):
        encode_file(str(SYNTHETIC), str(out), TINY, size=(32, 24), frames=2, resume=True, device="cpu")
    encode_interrupted(monkeypatch, out, TINY, 1, size=(16, 12), overwrite=True)
    assert out.read_bytes() == finished
    encode_file(str(SYNTHETIC), str(out), TINY, size=(16, 12), frames=2, overwrite=True, device="cpu")
    with nfcodec.open(out) as stream:
        assert (stream.width, len(stream)) == (16, 2)


def test_random_batches_train_and_are_seeded(synthetic_frames):
    from nfcodec.encoder import fit_base, frame_generator
    from nfcodec.field import frame_extent, frame_pixels

    pixels = frame_pixels(TINY.fits.architecture, 32, 24, frame_extent(32, 24), torch.device("cpu"))
    target = torch.from_numpy(synthetic_frames[0]).reshape(-1, 3).float() / 255
    schedule = replace(TINY.fits.iframe, max_iterations=60, min_iterations=60, batch_size=64)
    first, steps = fit_base(pixels, target, schedule, frame_generator(0, 0))
    again, _ = fit_base(pixels, target, schedule, frame_generator(0, 0))
    untrained, _ = fit_base(pixels, target, replace(schedule, max_iterations=1, min_iterations=1), frame_generator(0, 0))
    assert steps == 60 and all(torch.equal(a, b) for a, b in zip(first, again))
    loss = lambda w: torch.mean((pixels.colours(w) - target) ** 2).item()  # noqa: E731
    assert loss(first) < 0.5 * loss(untrained)


def test_a_fit_from_fresh_matrices_goes_on_from_its_best_trial(synthetic_frames):
    from nfcodec.encoder import fit_base, fit_full, frame_generator
    from nfcodec.field import frame_extent, frame_pixels

    pixels = frame_pixels(TINY.fits.architecture, 32, 24, frame_extent(32, 24), torch.device("cpu"))
    target = torch.from_numpy(synthetic_frames[0]).reshape(-1, 3).float() / 255
    schedule = replace(TINY.fits.iframe, max_iterations=40, min_iterations=40, candidates=3, trial=0.25)
    weights, steps = fit_base(pixels, target, schedule, frame_generator(0, 0))
    assert steps == 3 * 10 + 40

    generator = frame_generator(0, 0)
    trial = replace(schedule, max_iterations=10, min_iterations=10, candidates=1, trial=0.0)
    trials = [fit_full(pixels, target, pixels.fresh(generator), trial, generator)[0] for _ in range(3)]
    loss = lambda w: torch.mean((pixels.colours(w) - target) ** 2).item()  # noqa: E731
    assert len({loss(w) for w in trials}) == 3, "the draws should differ"
    best = min(trials, key=loss)
    expected, _ = fit_full(pixels, target, best, replace(schedule, candidates=1), generator)
    assert all(torch.equal(a, b) for a, b in zip(weights, expected))


def test_the_rounded_phase_ends_on_the_lowest_loss_it_saw():
    """Straight-through steps make rounded values jump about their optimum: a fit keeps the best it saw."""
    from nfcodec.encoder.optimise import optimise
    from nfcodec.encoder.rate import rounded

    value = torch.zeros(1, requires_grad=True)

    def loss_of(rows, rounding):
        loss = (((rounded(value, 1.0) if rounding else value) - 5.0) ** 2).sum()
        return loss, loss

    class OnePixel:
        width = height = 1
        device = torch.device("cpu")

    seen = []
    schedule = Schedule(lr=1.0, max_iterations=2, min_iterations=2, final_lr=1.0, rounded_phase=10)
    steps = optimise([value], loss_of, OnePixel(), schedule, torch.Generator(), with_rounded_phase=True,
                      on_iteration=lambda step, planned, mse: seen.append(float(mse)))
    assert steps == 22 and 0.0 in seen[2:] and seen[-1] > 0, "the rounded phase should pass its optimum and leave it"
    assert loss_of(None, True)[0].item() == 0.0


def test_a_rounded_phase_on_batches_keeps_the_best_values_scored_on_every_pixel_and_stops_after_its_patience():
    """On random batches the rounded phase scores its values on every pixel every tenth iteration
    (the first included), ends on the best of them and stops 200 iterations after it."""
    from nfcodec.encoder.optimise import ROUNDED_CHECK_ITERATIONS, ROUNDED_PATIENCE, optimise
    from nfcodec.encoder.rate import rounded

    value = torch.zeros(1, requires_grad=True)
    scored = []  # (value, loss on every pixel) of each score the rounded phase took

    def loss_of(rows, rounding):
        if len(rows) == 1:  # every batch (of one of the two pixels) pulls the value up, past the whole frame's optimum
            loss = ((value - 1000.0) ** 2).sum()
            return loss, loss
        assert rows.tolist() == [0, 1], "a batched fit scores its values as one batch of every pixel, in order"
        loss = ((rounded(value, 1.0) - 45.0) ** 2).sum()
        if rounding:
            scored.append((value.item(), loss.item()))
        return loss, loss

    class TwoPixels:
        width, height = 2, 1
        device = torch.device("cpu")
        fused = True  # the kernels run: a score is one batch of every pixel

        def sample(self, batch_size, generator):
            return torch.tensor([0])

    schedule = Schedule(lr=1.0, max_iterations=30, min_iterations=30, final_lr=1.0, rounded_phase=10, batch_size=1)
    steps = optimise([value], loss_of, TwoPixels(), schedule, torch.Generator(), with_rounded_phase=True)
    checks, final = scored[:-1], scored[-1]  # the last score is of the values the phase ended on
    best = min(range(len(checks)), key=lambda k: checks[k][1])
    assert 0 < best < len(checks) - 1 and final[1] > checks[best][1], "the values should pass the optimum and leave it"
    assert steps == 30 + best * ROUNDED_CHECK_ITERATIONS + ROUNDED_PATIENCE < 30 + 300
    assert value.item() == checks[best][0]


def test_paper_preset_encodes(tmp_path, synthetic_frames):
    frames = [f[:12, :16].copy() for f in synthetic_frames[:2]]
    path = tmp_path / "paper.nfv"
    encode_frames(path, frames, EncodeSettings(preset="paper", iframe_iterations=3, pframe_iterations=3))
    with nfcodec.open(path) as stream:
        assert stream.header.architecture.hidden_width == 256 and len(stream) == 2
        assert stream[1].shape == (12, 16, 3)


@pytest.mark.parametrize("rd_lambda", [0.0, 2e-4, 1e-2])
def test_coded_streams_decode_to_the_networks_the_encoder_trained_against(tmp_path, synthetic_frames, rd_lambda,
                                                                         monkeypatch):
    """Each P-frame trains on top of the previous frame's *stored* network, so nothing drifts."""
    references = []
    original = Encoder.encode

    def encode(self, image):
        report = original(self, image)
        references.append([w.clone() for w in self.fitter.previous])
        return report

    monkeypatch.setattr(Encoder, "encode", encode)
    path = tmp_path / "coded.nfv"
    h, w = synthetic_frames[0].shape[:2]
    with open(path, "wb") as file:
        encoder = Encoder(file, replace(TINY, rd_lambda=rd_lambda), width=w, height=h, fps=(24, 1), device="cpu")
        reports = [report for f in synthetic_frames[:4] for report in encoder.encode(f)]
        encoder.close()
    with nfcodec.open(path, device="cpu") as stream:
        assert stream.version == 5
        for k in range(4):
            assert all(torch.equal(a, b) for a, b in zip(stream.weights(k), references[k])), k
            assert psnr(stream[k], synthetic_frames[k]) == reports[k].psnr


def test_lambda_trades_bytes_for_quality(tmp_path, synthetic_frames):
    sizes, scores = {}, {}
    for rd_lambda in (0.0, 1e-3, 2e-2):
        path = tmp_path / f"{rd_lambda}.nfv"
        h, w = synthetic_frames[0].shape[:2]
        with open(path, "wb") as file:
            encoder = Encoder(file, replace(TINY, rd_lambda=rd_lambda), width=w, height=h, fps=(24, 1), device="cpu")
            scores[rd_lambda] = np.mean([r.psnr for f in synthetic_frames for r in encoder.encode(f)])
            encoder.close()
        sizes[rd_lambda] = path.stat().st_size
    assert sizes[2e-2] < sizes[1e-3] < sizes[0.0]
    assert scores[2e-2] < scores[0.0] and scores[1e-3] > scores[0.0] - 3


@pytest.mark.slow
def test_rate_control_reaches_its_target_with_the_fewest_bytes():
    import io

    calm = list(read_frames(str(BBB_CALM), (64, 36), 0, 4))
    action = list(read_frames(str(SAMPLES / "bbb_action_128x72.mp4"), (64, 36), 0, 1))
    frames = [calm[0], calm[1], calm[1], calm[2], calm[3], action[0]]  # a still frame, then a scene cut
    # lambda 0: the rate term can stop a P-frame short of the target (docs/notes.md#coding)
    plain = EncodeSettings(preset="draft", rank=8, iframe_iterations=600, pframe_iterations=200, rd_lambda=0.0)
    # the target lies just above the I-frame (about 26 dB; the fit does not depend on the target),
    # so every P-frame must train on top of it to reach the target. With rate control's 1 dB margin
    # that took about 145 of the 200 steps; 0.2 dB above the I-frame took all 200 on some CPUs.
    probe = Encoder(io.BytesIO(), plain, width=64, height=36, fps=(25, 1), device="cpu")
    target = round(probe.encode(frames[0])[0].psnr + 0.05, 2)
    settings = replace(plain, target_psnr=target)
    buffer = io.BytesIO()
    encoder = Encoder(buffer, settings, width=64, height=36, fps=(25, 1), device="cpu")
    reports = [report for f in frames for report in encoder.encode(f)]
    encoder.close()
    assert [r.kind for r in reports] == ["iframe"] + ["pframe"] * 4 + ["iframe"]
    assert reports[0].psnr < target and all(r.psnr >= target for r in reports[1:5]), [r.psnr for r in reports]
    assert 0 < reports[1].iterations < settings.fits.pframe.max_iterations  # stopped once the target was reached
    assert reports[2].rank == 0 and reports[2].bytes < 100 and reports[2].iterations == 0  # the still frame is free
    assert reports[1].bytes > 10 * reports[2].bytes
    buffer.seek(0)
    with nfcodec.open(buffer, device="cpu") as stream:
        assert [e.ref for e in stream.index] == [None, 0, 1, 2, 3, None]
        assert [psnr(stream[k], frames[k]) for k in range(6)] == [r.psnr for r in reports]


def test_large_frames_train_p_frames_on_random_batches():
    pframe = PRESETS["mlp"].pframe
    assert pframe.for_pixels(128 * 72) is pframe and pframe.batch_size == 128 * 72 // 2  # halves of a small frame
    assert 64 * 48 < pframe.batch_size  # a frame smaller than a batch trains on every pixel
    large = pframe.for_pixels(512 * 512)
    assert large.batch_size == 1 << 14 and large.max_iterations > pframe.max_iterations
    capped = with_iterations(PRESETS["mlp"], pframe_iterations=5).pframe
    assert capped.max_iterations == 5 and capped.for_pixels(512 * 512).max_iterations == 5



def test_a_rounded_phase_is_a_fraction_of_a_schedules_iterations():
    from nfcodec.encoder.presets import rounded_iterations

    assert rounded_iterations(150, Schedule(lr=1e-2, max_iterations=150)) == 15  # a tenth unless a schedule says otherwise
    assert rounded_iterations(1000, PRESETS["default"].iframe) == 1000
    assert rounded_iterations(1000, PRESETS["default"].iframe.for_pixels(1 << 17)) == 600
    assert PRESETS["default"].iframe.for_pixels(1 << 17).max_iterations == 1000  # a large frame's budget of its own
    assert rounded_iterations(3, Schedule(lr=1e-2, max_iterations=3)) == 1
    assert rounded_iterations(3, Schedule(lr=1e-2, max_iterations=3, rounded_phase=0)) == 0
    with pytest.raises(SettingsError, match="rounded_phase must be a fraction"):
        Schedule(lr=1e-2, max_iterations=3, rounded_phase=-0.5)


def test_a_larger_rank_is_a_cap_that_never_costs_a_p_frame_more(tmp_path):
    """At --rank 4 the default preset fits each P-frame at its own rank 1 and at 4 and keeps the
    lower cost (MSE + lambda x bits per pixel): frame 1, on the same I-frame as the rank-1
    stream's, costs at most what it costs there."""
    frames = list(read_frames(str(BBB_CALM), count=2))
    costs, ranks = [], []
    for rank in (1, 4):
        settings = replace(LATENT, rank=rank)
        report = encode_frames(tmp_path / f"r{rank}.nfv", frames, settings)[1]
        ranks.append(report.rank)
        costs.append(10 ** (-report.psnr / 10) + settings.rd_lambda / (128 * 72) * 8 * report.bytes)
    assert ranks[0] == 1 and ranks[1] in (1, 4)
    assert costs[1] <= costs[0]


def test_near_lambda_zero_the_default_climbs_to_a_larger_rank_and_reaches_a_higher_psnr(tmp_path):
    """The default preset's cap is rank 16: at --lambda 1e-7 frame 1 climbs past rank 1 and its
    stored frame is closer to the source than under --rank 1 (a single fit) at that lambda."""
    frames = list(read_frames(str(BBB_CALM), (64, 36), 0, 2))
    reports = {rank: encode_frames(tmp_path / f"{rank}.nfv", frames, LATENT, rd_lambda=1e-7, rank=rank)[1]
               for rank in (None, 1)}
    assert reports[1].rank == 1 and reports[None].rank > 1
    assert reports[None].psnr > reports[1].psnr and reports[None].iterations > reports[1].iterations


def test_a_p_frame_climbs_every_eighth_frame_and_else_keeps_the_rank_before(tmp_path):
    """The whole ladder is tried by the group's first P-frame and every CLIMB_EVERY-th frame after
    it; any other P-frame at rank 1 and at the rank the frame taken before it kept."""
    from nfcodec.encoder.frames import CLIMB_EVERY

    frames = list(read_frames(str(BBB_CALM), (64, 36), 0, 2))
    with open(tmp_path / "a.nfv", "wb") as file:
        encoder = Encoder(file, replace(LATENT, rd_lambda=1e-7, bframes=0), width=64, height=36, fps=(24, 1),
                          device="cpu")
        encoder.encode(frames[0])
        fitter = encoder.fitter
        ladders = [fitter._ladder(frame, 1) for frame in range(1, 2 * CLIMB_EVERY + 2)]
        kept = encoder.encode(frames[1])[0].rank
        after = [fitter._ladder(frame, 1) for frame in (2, CLIMB_EVERY + 1)]
    climbs = [frame for frame, ladder in enumerate(ladders, 1) if ladder == (1, 4, 16)]
    assert climbs == [1, CLIMB_EVERY + 1, 2 * CLIMB_EVERY + 1] and all(ladder in ((1,), (1, 4, 16)) for ladder in ladders)
    assert kept > 1 and after == [(1, kept), (1, 4, 16)]


def test_a_p_frame_keeps_a_residual_of_its_finest_grid_where_that_costs_less(tmp_path, monkeypatch):
    """Format 12: where the ladder climbs, a P-frame is fitted with and without a residual of its
    finest grid and the cheaper kept. A patch of noise that the frame before lacks (of full rank,
    which a low-rank update pays for row by row) keeps a residual at --lambda 1e-6, and the stream
    costs less (MSE plus lambda x bits per pixel) than the same encode without the choice."""
    from nfcodec.encoder.frames import FrameFitter
    from nfcodec.format import StreamReader

    frames = list(read_frames(str(BBB_CALM), (64, 36), 0, 2))
    frames[1] = frames[0].copy()
    frames[1][10:18, 20:28] = np.random.default_rng(0).integers(0, 256, (8, 8, 3), dtype=np.uint8)

    def encoded(name: str) -> tuple[float, np.ndarray]:
        report = encode_frames(tmp_path / name, frames, LATENT, rd_lambda=1e-6)[1]
        with open(tmp_path / name, "rb") as file:
            residual = StreamReader(file, name).read_frame(1).residual
        return 10 ** (-report.psnr / 10) + 1e-6 / (64 * 36) * 8 * report.bytes, residual

    chosen, residual = encoded("chosen.nfv")
    monkeypatch.setattr(FrameFitter, "_residual_options", lambda self, frame, distance: (False,))
    without, none = encoded("without.nfv")
    assert residual.shape == (36, 64) and np.count_nonzero(residual) > 0 and not np.any(none)
    assert chosen < without


def test_between_climbs_a_p_frame_fits_the_residual_choice_the_frame_before_kept(tmp_path):
    """Only where the ladder climbs are both fits made; the frames between fit with a residual
    exactly when the frame taken before them kept a non-zero one."""
    from nfcodec.encoder.frames import CLIMB_EVERY
    from nfcodec.format import PFrame

    frames = list(read_frames(str(BBB_CALM), (64, 36), 0, 1))
    with open(tmp_path / "a.nfv", "wb") as file:
        encoder = Encoder(file, LATENT, width=64, height=36, fps=(24, 1), device="cpu")
        encoder.encode(frames[0])
        fitter = encoder.fitter
        assert [fitter._residual_options(k, 1) for k in (1, 2, CLIMB_EVERY + 1)] == [(False, True), (False,), (False, True)]
        assert [fitter._residual_options(k, 2) for k in (2, 4, CLIMB_EVERY + 2)] == [(False, True), (False,), (False, True)]
        shapes = fitter.plan.architecture.factor_shapes(1, 64, 36)
        half = len(shapes) // 2
        factors = [np.zeros(shape, np.float32) for shape in shapes]
        motion = np.zeros(fitter.plan.architecture.motion_shape(64, 36), np.float32)
        residual = np.zeros((36, 64), np.float32)
        residual[3, 5] = 0.0625
        fitter.take(PFrame(1, 0, 1, factors[:half], factors[half:], list(fitter.plan.pframe_codes), motion, residual))
        assert [fitter._residual_options(k, 1) for k in (2, CLIMB_EVERY + 1)] == [(True,), (False, True)]
        fitter.take(PFrame(2, 1, 1, factors[:half], factors[half:], list(fitter.plan.pframe_codes), motion, 0 * residual))
        assert fitter._residual_options(3, 1) == (False,)


def test_rate_control_fits_p_frames_without_a_residual(tmp_path):
    """Under --target-psnr a P-frame's fit stops at the target, before the rate term would have
    pruned a residual, so it fits none: its record's residual is all zeros (format 12)."""
    from nfcodec.format import StreamReader

    frames = list(read_frames(str(BBB_CALM), (64, 36), 0, 2))
    reports = encode_frames(tmp_path / "a.nfv", frames, LATENT, target_psnr=40.0)
    with open(tmp_path / "a.nfv", "rb") as file:
        record = StreamReader(file, "a.nfv").read_frame(1)
    assert reports[1].kind == "pframe" and record.rank > 0
    assert record.residual is not None and not np.any(record.residual)
