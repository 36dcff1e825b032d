"""Media I/O: option parsing, reading clips, writing video and YUV4MPEG2."""

from __future__ import annotations

import io

import av
import numpy as np
import pytest

from nfcodec.errors import MediaError, MissingFileError, SettingsError
from nfcodec.media import fit_size, parse_size, parse_start, probe, read_frames, write_video, write_y4m

from .conftest import BBB_CALM, SYNTHETIC


@pytest.mark.parametrize("text, size", [("128x72", (128, 72)), ("64", (64, None)), ("64x", (64, None)),
                                        ("x36", (None, 36)), (" 10 X 20 ", (10, 20))])
def test_parse_size(text, size):
    assert parse_size(text) == size


@pytest.mark.parametrize("text", ["", "x", "abc", "0x10", "10x10x10", "-5"])
def test_parse_size_rejects(text):
    with pytest.raises(SettingsError):
        parse_size(text)


def test_fit_size_keeps_aspect():
    assert fit_size((1280, 720), (None, None)) == (1280, 720)
    assert fit_size((1280, 720), (128, None)) == (128, 72)
    assert fit_size((1280, 720), (None, 90)) == (160, 90)
    assert fit_size((1280, 720), (100, 100)) == (100, 100)


def test_parse_start():
    assert parse_start("12") == 12 and isinstance(parse_start("12"), int)
    assert parse_start("1.5s") == 1.5 and parse_start("2s") == 2.0
    with pytest.raises(SettingsError):
        parse_start("soon")


def test_probe_and_read_a_range():
    info = probe(str(BBB_CALM))
    assert (info.width, info.height, info.fps, info.frames) == (128, 72, 25, 50)
    all_frames = list(read_frames(str(BBB_CALM), count=6))
    later = list(read_frames(str(BBB_CALM), start=2, count=3))
    assert len(later) == 3 and all(np.array_equal(a, b) for a, b in zip(later, all_frames[2:5]))
    by_time = list(read_frames(str(BBB_CALM), start=0.2, count=1))  # 0.2 s at 25 fps is frame 5
    assert np.array_equal(by_time[0], all_frames[5])
    small = next(read_frames(str(BBB_CALM), size=(64, 36)))
    assert small.shape == (36, 64, 3)


def test_read_errors(tmp_path):
    with pytest.raises(MissingFileError):
        list(read_frames(str(tmp_path / "none.mp4")))
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 10)
    with pytest.raises(MediaError, match="not a video FFmpeg can read"):
        probe(str(junk))


def test_write_video_is_playable(tmp_path):
    frames = list(read_frames(str(SYNTHETIC), size=(33, 25), count=5))  # odd sides get padded
    out = tmp_path / "out.mp4"
    assert write_video(str(out), frames, 24) == 5
    with av.open(str(out)) as container:
        stream = container.streams.video[0]
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        assert (stream.width, stream.height) == (34, 26)
        assert stream.average_rate == 24
    assert len(decoded) == 5
    error = np.abs(decoded[0][:25, :33].astype(int) - frames[0].astype(int)).mean()
    assert error < 6


def test_y4m_stream():
    frames = list(read_frames(str(SYNTHETIC), size=(16, 8), count=2))
    out = io.BytesIO()
    assert write_y4m(out, frames, 24) == 2
    data = out.getvalue()
    header, rest = data.split(b"\n", 1)
    assert header == b"YUV4MPEG2 W16 H8 F24:1 Ip A1:1 C444 XCOLORRANGE=LIMITED"
    assert rest.count(b"FRAME\n") >= 2 and len(rest) == 2 * (6 + 3 * 16 * 8)


def test_ffmpeg_reads_our_y4m(tmp_path):
    """FFmpeg's own YUV4MPEG2 demuxer (through PyAV) reads what `play` writes to pipes."""
    frames = list(read_frames(str(SYNTHETIC), size=(32, 24), count=3))
    path = tmp_path / "out.y4m"
    with open(path, "wb") as out:
        write_y4m(out, frames, 24)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.average_rate == 24 and stream.format.name == "yuv444p"
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    assert len(decoded) == 3
    assert np.abs(decoded[1].astype(int) - frames[1].astype(int)).mean() < 3
