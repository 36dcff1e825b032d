"""The adapters (torchcodec's, imageio's and OpenCV's APIs) and the FFmpeg pipes, each against the
real library or program it imitates, and the README's examples of them, run as written."""

from __future__ import annotations

import io
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import av
import cv2
import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from imageio.core.request import InitializationError, Request

import nfcodec
import nfcodec.decoder
from nfcodec.cli import cli
from nfcodec.cv import VideoCapture
from nfcodec.imageio import NfvPlugin
from nfcodec.media import read_frames, write_video
from nfcodec.testing import records
from nfcodec.torch import VideoDecoder

from .conftest import BBB_CALM, SYNTHETIC, encode_frames

ROOT = Path(__file__).resolve().parent.parent
FFMPEG = imageio_ffmpeg.get_ffmpeg_exe()


@pytest.fixture(scope="module")
def stream(tmp_path_factory) -> Path:
    """Seven frames of the synthetic clip at 32x24, 24 fps, an I-frame every three."""
    path = tmp_path_factory.mktemp("adapters") / "clip.nfv"
    encode_frames(path, list(read_frames(str(SYNTHETIC), (32, 24), 0, 7)), keyint=3)
    return path


@pytest.fixture(scope="module")
def reference(stream) -> list[np.ndarray]:
    """What ``nfcodec.open`` decodes: every adapter must give these frames."""
    with nfcodec.open(stream) as opened:
        return list(opened)


def run_cli(*args, input: bytes | None = None):
    return CliRunner().invoke(cli, [str(a) for a in args], input=input)


# -- torchcodec's VideoDecoder -------------------------------------------------------------


@pytest.mark.slow
def test_torch_decoder_frames_equal_the_stream(stream, reference):
    decoder = VideoDecoder(stream)
    assert len(decoder) == 7
    for k in range(7):
        assert torch.equal(decoder[k], torch.from_numpy(reference[k]).permute(2, 0, 1))
    assert torch.equal(decoder[-1], decoder[6])
    assert decoder[2:6:2].shape == (2, 3, 24, 32)
    assert torch.equal(decoder[2:6:2][1], decoder[4])
    nhwc = VideoDecoder(stream, dimension_order="NHWC")
    assert np.array_equal(nhwc[3].numpy(), reference[3])
    assert decoder[0].dtype == torch.uint8 and decoder[0].device.type == "cpu"


def test_torch_decoder_metadata_is_torchcodecs(stream):
    meta = VideoDecoder(stream).metadata
    assert (meta.num_frames, meta.width, meta.height, meta.codec) == (7, 32, 24, "nfv")
    assert meta.average_fps == 24.0
    assert meta.begin_stream_seconds == 0.0
    assert meta.end_stream_seconds == pytest.approx(7 / 24) == meta.duration_seconds
    assert meta.key_frame_indices == (0, 3, 6)
    assert meta.num_frames_from_header == meta.num_frames_from_content == 7
    assert VideoDecoder(stream)._get_key_frame_indices() == [0, 3, 6]


def test_torch_batches_render_each_distinct_frame_once_and_share_weights(stream, monkeypatch):
    decoder = VideoDecoder(stream)
    rendered, rebuilt = [], []
    frame_tensor, rebuild = nfcodec.Stream.frame_tensor, nfcodec.decoder.rebuild
    monkeypatch.setattr(nfcodec.Stream, "frame_tensor",
                        lambda self, k, size=None: rendered.append(k) or frame_tensor(self, k, size))
    monkeypatch.setattr(nfcodec.decoder, "rebuild",
                        lambda record, *a, **kw: rebuilt.append(record.frame) or rebuild(record, *a, **kw))
    batch = decoder.get_frames_at([5, 3, 5, 4])
    assert rendered == [3, 4, 5]
    assert rebuilt == [3, 4, 5]  # the I-frame once, then each update once: 5 builds on 4's weights
    assert batch.data.shape == (4, 3, 24, 32)
    assert torch.equal(batch.data[0], batch.data[2]) and torch.equal(batch.data[1], decoder[3])
    assert batch.pts_seconds.tolist() == pytest.approx([5 / 24, 3 / 24, 5 / 24, 4 / 24])
    assert batch.duration_seconds.tolist() == pytest.approx([1 / 24] * 4)
    frame = batch[1]
    assert (frame.pts_seconds, frame.duration_seconds) == pytest.approx((3 / 24, 1 / 24))
    data, pts, duration = decoder.get_frame_at(2)
    assert torch.equal(data, decoder[2]) and pts == pytest.approx(2 / 24)


def test_torch_decoder_by_time(stream):
    decoder = VideoDecoder(stream)
    for k in range(7):
        assert decoder.get_frame_played_at(k / 24).pts_seconds == pytest.approx(k / 24)
        assert decoder.get_frame_played_at((k + 0.99) / 24).pts_seconds == pytest.approx(k / 24)
    shown = decoder.get_frames_played_in_range(1 / 24, 3.5 / 24)
    assert shown.pts_seconds.tolist() == pytest.approx([1 / 24, 2 / 24, 3 / 24])
    assert len(decoder.get_frames_played_in_range(0.5 / 24, 0.5 / 24)) == 0
    assert len(decoder.get_all_frames()) == 7
    assert decoder.get_all_frames(fps=48).pts_seconds.tolist() == pytest.approx([k // 2 / 24 for k in range(14)])
    assert decoder.get_frames_played_at([0.0, 6.5 / 24]).pts_seconds.tolist() == pytest.approx([0, 6 / 24])
    assert decoder.get_frames_in_range(-3, 100).pts_seconds.tolist() == pytest.approx([4 / 24, 5 / 24, 6 / 24])
    with pytest.raises(IndexError):
        decoder.get_frame_played_at(7 / 24)
    with pytest.raises(IndexError):
        decoder.get_frame_at(7)
    with pytest.raises(ValueError):
        decoder.get_frames_played_in_range(0.1, 0.05)
    with pytest.raises(nfcodec.SettingsError):
        decoder.get_frames_played_in_range(0.0, 0.1, fps=0)
    with pytest.raises(TypeError):
        decoder["1"]


def test_torch_decoder_sources_and_size(stream, reference):
    data = stream.read_bytes()
    for source in (data, torch.frombuffer(bytearray(data), dtype=torch.uint8), io.BytesIO(data), str(stream)):
        assert torch.equal(VideoDecoder(source)[4], torch.from_numpy(reference[4]).permute(2, 0, 1))
    reader, writer = os.pipe()
    os.write(writer, data)
    os.close(writer)
    with os.fdopen(reader, "rb") as pipe:  # not seekable: read whole first
        assert len(VideoDecoder(pipe)) == 7
    resized = VideoDecoder(stream, size=(64, 48))
    assert resized[1].shape == (3, 48, 64)
    assert (resized.metadata.width, resized.metadata.height) == (64, 48)
    with nfcodec.open(stream) as opened:
        assert np.array_equal(resized[1].permute(1, 2, 0).numpy(), opened.frame(1, (64, 48)))
    with pytest.raises(nfcodec.SettingsError):
        VideoDecoder(stream, dimension_order="CHWN")
    with pytest.raises(nfcodec.SettingsError):
        VideoDecoder(stream, size=(0, 10))


def test_torchcodec_samplers_run_on_the_decoder(stream):
    samplers = pytest.importorskip(
        "torchcodec.samplers",
        reason="torchcodec does not import here: its wheels for torch 2.13 link CUDA torch (libc10_cuda, libnvrtc), "
               "older ones another torch's ABI",
        exc_type=ImportError)
    decoder = VideoDecoder(stream)
    clips = samplers.clips_at_random_indices(decoder, num_clips=2, num_frames_per_clip=3)
    assert clips.data.shape == (2, 3, 3, 24, 32)
    timed = samplers.clips_at_regular_timestamps(decoder, seconds_between_clip_starts=0.1, num_frames_per_clip=2)
    assert timed.data.shape[1:] == (2, 3, 24, 32)


# -- imageio ---------------------------------------------------------------------------------


def test_imageio_reads_the_stream(stream, reference):
    assert np.array_equal(iio.imread(stream), np.stack(reference))
    assert np.array_equal(iio.imread(stream, index=5), reference[5])
    assert np.array_equal(iio.imread(stream, index=-1), reference[6])
    assert np.array_equal(np.stack(list(iio.imiter(stream))), np.stack(reference))
    assert np.array_equal(iio.imread(stream, plugin="nfcodec", index=2), reference[2])
    data = stream.read_bytes()
    assert np.array_equal(iio.imread(data, index=3), reference[3])
    assert np.array_equal(iio.imread(io.BytesIO(data), index=4), reference[4])
    props = iio.improps(stream)
    assert (props.shape, props.n_images, props.is_batch, props.dtype) == ((7, 24, 32, 3), 7, True, np.uint8)
    assert iio.improps(stream, index=1).shape == (24, 32, 3)
    meta = iio.immeta(stream)
    assert (meta["fps"], meta["keyframes"], meta["rank"], meta["mode"]) == (24.0, [0, 3, 6], 4, "sequential")
    assert meta["duration"] == pytest.approx(7 / 24)
    assert iio.immeta(stream, index=4)["keyframe"] is False and iio.immeta(stream, index=3)["keyframe"] is True
    assert iio.imread(stream, index=0, size=(16, 12)).shape == (12, 16, 3)
    with pytest.raises(IndexError):
        iio.imread(stream, index=7)


def test_imageio_declines_other_files_and_leaves_them_to_other_plugins(tmp_path):
    with pytest.raises(InitializationError):
        NfvPlugin(Request(str(BBB_CALM), "r"))
    assert iio.imread(BBB_CALM, index=0).shape == (72, 128, 3)  # pyav still reads mp4 with nfcodec registered
    fake = tmp_path / "fake.nfv"
    fake.write_bytes(b"not a stream" * 40)
    with pytest.raises(OSError):
        iio.imread(fake, plugin="nfcodec")


def test_imageio_writes_a_stream(tmp_path, reference):
    frames = np.stack(reference[:3])
    out = tmp_path / "written.nfv"
    iio.imwrite(out, frames, fps=30, preset="draft", iframe_iterations=20, pframe_iterations=3, keyint=2)
    with nfcodec.open(out) as written:
        assert (len(written), written.width, written.height, float(written.fps)) == (3, 32, 24, 30.0)
        assert written.keyframes == [0, 2]
    encoded = iio.imwrite("<bytes>", list(frames[:2]), extension=".nfv", preset="draft", iframe_iterations=20,
                          pframe_iterations=3)
    assert len(iio.imread(encoded)) == 2
    with pytest.raises(nfcodec.SettingsError, match="EncodeSettings"):
        iio.imwrite(tmp_path / "bad.nfv", frames, colour="blue")


# -- OpenCV's VideoCapture --------------------------------------------------------------------


def capture_script(cap) -> list:
    """What a user's calls see: properties, read results and seeks, in one sequence."""
    props = (cv2.CAP_PROP_FRAME_COUNT, cv2.CAP_PROP_FPS, cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT,
             cv2.CAP_PROP_POS_FRAMES, cv2.CAP_PROP_POS_MSEC)

    def state() -> list[float]:
        return [round(cap.get(p), 6) for p in props]  # to the microsecond: the two sum times differently

    seen = [cap.isOpened(), state()]
    steps = [lambda: cap.read()[0], lambda: cap.read()[0], lambda: cap.set(cv2.CAP_PROP_POS_FRAMES, 5),
             lambda: cap.read()[0], lambda: cap.read()[0], lambda: cap.read()[0], lambda: cap.read(),
             lambda: cap.set(cv2.CAP_PROP_POS_MSEC, 125), lambda: (cap.grab(), cap.retrieve()[0]),
             lambda: cap.set(cv2.CAP_PROP_POS_FRAMES, -4), lambda: cap.set(cv2.CAP_PROP_POS_FRAMES, 99),
             lambda: cap.read(), lambda: cap.retrieve(), lambda: cap.get(cv2.CAP_PROP_BRIGHTNESS),
             lambda: cap.set(cv2.CAP_PROP_BRIGHTNESS, 1), lambda: cap.set(cv2.CAP_PROP_FPS, 10)]
    for step in steps:
        seen += [step(), state()]
    cap.release()
    seen += [cap.isOpened(), cap.read(), cap.grab(), state()]
    return seen


def test_video_capture_behaves_as_opencvs_on_the_same_clip(stream, reference, tmp_path):
    mp4 = tmp_path / "same.mp4"
    write_video(str(mp4), reference, nfcodec.open(stream).fps)
    assert capture_script(VideoCapture(stream)) == capture_script(cv2.VideoCapture(str(mp4)))


def test_video_capture_frames_are_the_streams_in_bgr(stream, reference):
    cap = VideoCapture(stream)
    for k in range(7):
        ok, frame = cap.read()
        assert ok and np.array_equal(frame, reference[k][:, :, ::-1])
    assert cap.set(cv2.CAP_PROP_POS_FRAMES, 4)
    assert np.array_equal(cap.read()[1], reference[4][:, :, ::-1])
    assert cap.set(cv2.CAP_PROP_FRAME_WIDTH, 64) and cap.set(cv2.CAP_PROP_FRAME_HEIGHT, 48)
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (64, 48)
    with nfcodec.open(stream) as opened:
        assert np.array_equal(cap.read()[1], opened.frame(5, (64, 48))[:, :, ::-1])
    buffer = np.zeros((48, 64, 3), np.uint8)
    assert cap.set(cv2.CAP_PROP_POS_FRAMES, 6) and cap.grab()
    ok, into = cap.retrieve(buffer)
    assert ok and into is buffer and buffer.any()
    assert cap.getBackendName() == "NFCODEC"


def test_video_capture_of_a_bad_file_is_not_opened(tmp_path, stream):
    with pytest.warns(RuntimeWarning, match="no such file"):
        cap = VideoCapture(tmp_path / "missing.nfv")
    assert not cap.isOpened() and cap.read() == (False, None) and "no such file" in cap.error
    with pytest.warns(RuntimeWarning, match="cameras are OpenCV's"):
        assert not VideoCapture(0).isOpened()
    damaged = tmp_path / "damaged.nfv"
    data = bytearray(stream.read_bytes())
    offset, size = records(bytes(data))[2]  # frame 1's record
    data[offset + size - 5] ^= 0xFF
    damaged.write_bytes(bytes(data))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cap = VideoCapture(damaged)
    assert cap.read()[0] is True
    assert cap.read() == (False, None) and "frame 1" in cap.error
    assert cap.read() == (False, None)  # frame 2 depends on frame 1
    assert cap.read()[0] is True        # frame 3 is an I-frame


# -- FFmpeg pipes, with the real ffmpeg program ---------------------------------------------------


def test_play_marks_iframes_as_key_frames_and_y_overwrites(tmp_path, stream):
    out = tmp_path / "keys.mp4"
    assert run_cli("play", stream, "-o", out).exit_code == 0
    refused = run_cli("play", stream, "-o", out)
    assert refused.exit_code == 1 and "--force" in refused.output
    assert run_cli("play", stream, "-o", out, "-y").exit_code == 0
    with av.open(str(out)) as video:
        keys = [frame.key_frame for frame in video.decode(video=0)]
    assert [k for k, key in enumerate(keys) if key][:3] == [0, 3, 6]


@pytest.mark.slow
def test_a_reader_that_quits_ends_playback_quietly(stream):
    """PyAV reports the closed pipe of a NUT muxer as its own error: still the end of playback."""
    command = f'set -o pipefail; "{sys.executable}" -m nfcodec play "{stream}" --format nut | head -c 10 >/dev/null'
    result = subprocess.run(["bash", "-c", command], capture_output=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 0 and b"Traceback" not in result.stderr, result.stderr


def test_encode_from_stdin_needs_an_output_and_a_clip(tmp_path):
    result = run_cli("encode", "-")
    assert result.exit_code == 2 and result.output.count("\n") == 1 and "needs -o" in result.output
    result = run_cli("encode", "-", "-o", tmp_path / "x.nfv", input=b"not a y4m stream")
    assert result.exit_code == 1 and result.output.count("\n") == 1 and "not a video FFmpeg can read" in result.output
    assert not (tmp_path / "x.nfv").exists() and not (tmp_path / "x.nfv.part").exists()


# -- the README's examples, run as written ---------------------------------------------------------


def readme_examples(language: str) -> list[str]:
    """The ``language`` code blocks of the README's section on other tools."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## In the tools you already use"):]
    section = section[:section.index("\n## ", 3)]
    return re.findall(rf"```{language}\n(.*?)```", section, re.S)


@pytest.fixture
def readme_dir(tmp_path, monkeypatch) -> Path:
    """A directory laid out as after the README's set-up: the sample clip and a 50-frame stream of it
    (small and quickly trained), with ``nfcodec`` and ``ffmpeg`` on the PATH."""
    (tmp_path / "samples").mkdir()
    shutil.copy(BBB_CALM, tmp_path / "samples" / BBB_CALM.name)
    encode_frames(tmp_path / "samples" / "bbb_calm_128x72.nfv", list(read_frames(str(BBB_CALM), (32, 18))),
                  iframe_iterations=20, pframe_iterations=2, keyint=25)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "ffmpeg").symlink_to(FFMPEG)
    (bin_dir / "nfcodec").write_text(f'#!/bin/sh\nPYTHONPATH="{ROOT}" exec "{sys.executable}" -m nfcodec "$@"\n')
    (bin_dir / "nfcodec").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.slow
def test_readme_python_examples_run(readme_dir):
    examples = readme_examples("python")
    assert len(examples) == 3
    for code in examples:
        exec(compile(code, "README.md", "exec"), {})
    assert len(nfcodec.open(readme_dir / "copy.nfv")) == 3


@pytest.mark.slow
def test_readme_pipe_examples_run(readme_dir):
    """The README's pipes with the real ffmpeg: YUV4MPEG2 into ``encode -``, and every ``play``
    format out, NUT and rawvideo losslessly."""
    (script,) = readme_examples("sh")
    result = subprocess.run(["bash", "-euo", "pipefail", "-c", script], capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and "frame 3 P" in result.stderr  # progress of a clip of unknown length
    with nfcodec.open(readme_dir / "piped.nfv") as piped:
        assert (len(piped), piped.width, piped.height, piped.fps) == (3, 128, 72, 25)
        expected = np.stack(list(piped))
    for name, exact in (("piped.mkv", True), ("raw.mkv", True), ("y4m.mkv", False)):
        with av.open(str(readme_dir / name)) as video:
            frames = np.stack([frame.to_ndarray(format="rgb24") for frame in video.decode(video=0)])
        assert frames.shape == expected.shape
        difference = np.abs(frames.astype(int) - expected).mean()
        assert difference == 0 if exact else difference < 2, name  # y4m is 4:4:4 YUV: rounding only
    with av.open(str(readme_dir / "piped.mp4")) as video:
        assert sum(1 for _ in video.decode(video=0)) == 3
