"""The nfcodec command: encode, info, play, and one-line errors."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import av
import pytest
from click.testing import CliRunner

import nfcodec
from nfcodec.cli import cli

from .conftest import SYNTHETIC

#: The checkout whose nfcodec the subprocesses run, wherever pytest was started.
ROOT = Path(__file__).resolve().parent.parent

FAST = ["--preset", "draft", "--iframe-iterations", "40", "--pframe-iterations", "5", "--size", "32x24", "--frames", "4"]


def run(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "clip.nfv"
    result = run("encode", SYNTHETIC, "-o", out, "--rank", "4", *FAST)
    assert result.exit_code == 0, result.output
    return out, result


def test_encode_prints_progress_and_summary(encoded):
    out, result = encoded
    assert "frame 4/4" in result.output
    assert "4 frames" in result.output and "PSNR mean" in result.output
    with nfcodec.open(out) as stream:
        assert len(stream) == 4 and stream.width == 32 and stream.fps == 24


def test_encode_defaults_the_output_name(tmp_path):
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(SYNTHETIC.read_bytes())
    result = run("encode", clip, "--quiet", *FAST)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "clip.nfv").exists() and "frame 1" not in result.output


def test_encode_independent_with_start(tmp_path):
    out = tmp_path / "i.nfv"
    result = run("encode", SYNTHETIC, "-o", out, "--mode", "independent", "--start", "10", *FAST)
    assert result.exit_code == 0, result.output
    with nfcodec.open(out) as stream:
        assert stream.mode == "independent" and [e.ref for e in stream.index] == [None, 0, 0, 0]


def test_info_text_and_json(encoded):
    out, _ = encoded
    text = run("info", out)
    assert text.exit_code == 0 and "32x24" in text.output and "pframe" in text.output and "kbit/s" in text.output
    facts = json.loads(run("info", out, "--json").output)
    assert facts["frames"] == 4 and facts["mode"] == "sequential" and facts["rank"] == 4
    assert facts["records"]["iframe"]["count"] == 1 and facts["records"]["pframe"]["count"] == 3
    assert facts["bytes"] == out.stat().st_size
    frame_bytes = facts["records"]["iframe"]["bytes"] + facts["records"]["pframe"]["bytes"]
    assert 0 < facts["overhead_bytes"] == facts["bytes"] - frame_bytes
    assert facts["bitrate_bps"] == pytest.approx(out.stat().st_size * 8 / (4 / 24), rel=1e-3)
    for kind in ("iframe", "pframe"):  # every byte of a record kind is framing, metadata, scales or payload
        stats = facts["records"][kind]
        assert stats["bytes"] == sum(stats[part] for part in ("framing", "metadata", "scales", "payload"))
        assert stats["payload"] > stats["scales"] > 0 and 9 * stats["count"] <= stats["framing"] <= 12 * stats["count"]
    assert "bytes of framing" in text.output and "payload" in text.output


def test_play_to_a_video_file(encoded, tmp_path):
    out, _ = encoded
    video = tmp_path / "out.mp4"
    result = run("play", out, "-o", video)
    assert result.exit_code == 0, result.output
    with av.open(str(video)) as container:
        assert len(list(container.decode(video=0))) == 4
    again = run("play", out, "-o", video)
    assert again.exit_code == 1 and "already exists" in again.output
    assert run("play", out, "-o", video, "--force", "--size", "64x").exit_code == 0
    with av.open(str(video)) as container:
        assert container.streams.video[0].width == 64


def test_play_to_a_pipe_writes_y4m(encoded):
    out, _ = encoded
    result = CliRunner().invoke(cli, ["play", str(out)])
    assert result.exit_code == 0
    assert result.stdout_bytes.startswith(b"YUV4MPEG2 W32 H24 F24:1")
    assert result.stdout_bytes.count(b"FRAME\n") == 4


@pytest.mark.slow
def test_play_on_a_terminal_without_a_window_says_so(encoded):
    """stdout a real pseudo-terminal, no DISPLAY: play decodes everything and explains."""
    import pty

    out, _ = encoded
    leader, follower = pty.openpty()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.run([sys.executable, "-m", "nfcodec", "play", str(out)], stdout=follower,
                          stderr=subprocess.PIPE, text=True, env=env, timeout=120)
    os.close(follower)
    os.close(leader)
    assert proc.returncode == 0
    assert "no window to play in" in proc.stderr and "Decoded all 4 frames" in proc.stderr
    assert "| ffplay -" in proc.stderr


@pytest.mark.parametrize(
    "args, status, message",
    [
        (["info", "missing.nfv"], 1, "missing.nfv: no such file"),
        (["play", "missing.nfv"], 1, "no such file"),
        (["info", SYNTHETIC], 1, "not an .nfv stream"),
        (["encode", "missing.mp4"], 1, "missing.mp4: no such file"),
        (["encode", SYNTHETIC, "--rank", "0"], 2, "--rank"),
        (["encode", SYNTHETIC, "--size", "big"], 2, "size 'big'"),
        (["encode", SYNTHETIC, "--mode", "sideways"], 2, "--mode"),
        (["encode", SYNTHETIC, "--start", "later"], 2, "start 'later'"),
        (["encode", SYNTHETIC, "--bframes", "1", "--mode", "independent"], 2,
         "--bframes needs the sequential mode without rate control (--target-psnr); set --bframes 0"),
        (["encode", SYNTHETIC, "--bframes", "16"], 2, "--bframes: bframes must be an integer in [0, 15]"),
        (["frobnicate"], 2, "No such command"),
    ],
)
def test_errors_are_one_line(args, status, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = run(*args)
    assert result.exit_code == status, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nfcodec: error: ") and message in lines[0], result.output


def test_a_cut_stream_is_an_error_of_the_file_not_an_interrupt(tmp_path, encoded):
    """TruncatedStreamError is an EOFError, which click's main takes for end of input (exit 130)."""
    out, _ = encoded
    cut = tmp_path / "cut.nfv"
    cut.write_bytes(out.read_bytes()[:40])
    result = run("info", cut)
    assert result.exit_code == 1, result.output
    assert result.output.strip().splitlines() == [f"nfcodec: error: {cut}: header at byte 12: "
                                                  f"{result.output.split('header at byte 12: ')[1].strip()}"]
    assert "interrupted" not in result.output


def test_unreadable_video_and_existing_output(tmp_path, encoded):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00" * 500)
    result = run("encode", junk, "-o", tmp_path / "j.nfv")
    assert result.exit_code == 1 and "not a video FFmpeg can read" in result.output
    assert not (tmp_path / "j.nfv").exists()
    out, _ = encoded
    before = out.read_bytes()
    result = run("encode", SYNTHETIC, "-o", out, *FAST)
    assert result.exit_code == 1 and "already exists" in result.output
    assert out.read_bytes() == before


def test_resume_on_a_finished_stream_says_so_and_succeeds(encoded):
    out, _ = encoded
    before = out.read_bytes()
    result = run("encode", SYNTHETIC, "-o", out, "--rank", "4", *FAST, "--resume")
    assert result.exit_code == 0, result.output
    assert "already finished (4 frames" in result.output and "nothing to resume" in result.output
    result = run("encode", SYNTHETIC, "-o", out, "--rank", "8", *FAST, "--resume")
    assert result.exit_code == 2 and "finished stream with other settings (rank is 4, asked for 8)" in result.output
    assert out.read_bytes() == before


@pytest.mark.slow
def test_console_script_errors_without_traceback(tmp_path):
    bad = tmp_path / "bad.nfv"
    bad.write_bytes(b"\x89NFV\r\n\x1a\n\x01\x00\x00\x00NFRC\xff\xff\xff\x7f\x00\x00\x00\x00")
    proc = subprocess.run([sys.executable, "-m", "nfcodec", "info", str(bad)], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 1
    assert proc.stderr.startswith("nfcodec: error: ") and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def wait_for_frames(path: Path, count: int, timeout: float = 60) -> None:
    """Wait until the stream file at ``path`` holds ``count`` finished frames."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with nfcodec.open(path) as stream:
                if len(stream) >= count:
                    return
        except nfcodec.NfcodecError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {count} frames")


@pytest.mark.slow
def test_interrupted_encode_keeps_finished_frames(tmp_path):
    import signal

    out = tmp_path / "cut.nfv"
    # default network at 128x96: a quick I-frame, then P-frames of about a second each
    args = [sys.executable, "-m", "nfcodec", "encode", str(SYNTHETIC), "-o", str(out), "--size", "128x96",
            "--iframe-steps", "20", "-q"]
    # a shell without job control starts background jobs with SIGINT ignored; give the child Python's default
    proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.default_int_handler))
    part = Path(f"{out}.part")
    try:
        wait_for_frames(part, 1)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    kept = re.search(r"interrupted; .*cut.nfv.part keeps (\d+) finished frame\(s\): add --resume", stderr)
    assert kept and "Traceback" not in stderr, stderr
    assert not out.exists()
    with nfcodec.open(part) as stream:
        assert len(stream) == int(kept.group(1)) >= 1 and not stream.complete
        assert stream[-1].shape == (96, 128, 3)
    assert run("info", part).exit_code == 0
    again = run("encode", SYNTHETIC, "-o", out)
    assert again.exit_code == 1 and "--resume continues it, --force starts over" in again.output


SLOW_ENCODE = ["--preset", "draft", "--size", "96x72", "--iframe-iterations", "100", "--pframe-iterations", "150",
               "--frames", "6", "--keyint", "4", "-q"]


def nfcodec_process(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "nfcodec", *map(str, args)],
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, **kwargs)


@pytest.mark.slow
def test_killed_encode_resumes_to_the_same_stream(tmp_path):
    import signal

    whole = tmp_path / "whole.nfv"
    assert run("encode", SYNTHETIC, "-o", whole, *SLOW_ENCODE).exit_code == 0
    out = tmp_path / "killed.nfv"
    part = Path(f"{out}.part")
    proc = nfcodec_process("encode", SYNTHETIC, "-o", out, *SLOW_ENCODE, stderr=subprocess.DEVNULL)
    try:
        wait_for_frames(part, 2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    with nfcodec.open(part) as stream:
        kept = len(stream)
        assert 2 <= kept < 6 and not stream.complete
        stream[-1]
    followed = run("play", "--follow", out, "-o", tmp_path / "kept.y4m")  # no writer left: plays what is there
    assert followed.exit_code == 0 and (tmp_path / "kept.y4m").read_bytes().count(b"FRAME\n") == kept
    resumed = run("encode", SYNTHETIC, "-o", out, *SLOW_ENCODE, "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert f"resumed at frame {kept}" in resumed.output
    assert out.read_bytes() == whole.read_bytes()


@pytest.mark.slow
def test_play_reads_a_stream_from_stdin(encoded, tmp_path):
    encoded, _ = encoded
    out = tmp_path / "piped.y4m"
    with open(encoded, "rb") as stdin:
        proc = subprocess.run([sys.executable, "-m", "nfcodec", "play", "-", "-o", str(out)], stdin=stdin,
                              capture_output=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    assert proc.returncode == 0, proc.stderr
    with nfcodec.open(encoded) as stream:
        expected = len(stream)
    assert out.read_bytes().count(b"FRAME\n") == expected


@pytest.mark.slow
def test_encode_to_stdout_pipes_into_play(tmp_path):
    out = tmp_path / "piped.y4m"
    encoder = nfcodec_process("encode", SYNTHETIC, "-o", "-", "--preset", "draft", "--size", "32x24",
                              "--iframe-steps", "30", "--pframe-steps", "5", "--frames", "4", "-q",
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    player = nfcodec_process("play", "-", "-o", out, stdin=encoder.stdout, stderr=subprocess.PIPE)
    encoder.stdout.close()
    assert player.wait(timeout=120) == 0 and encoder.wait(timeout=120) == 0, player.stderr.read()
    assert "4 frames" in encoder.stderr.read().decode()
    assert out.read_bytes().count(b"FRAME\n") == 4


@pytest.mark.slow
def test_follow_plays_a_stream_while_it_is_encoded(tmp_path):
    import time

    stream_path = tmp_path / "live.nfv"
    shown = tmp_path / "live.y4m"
    player = nfcodec_process("play", "--follow", stream_path, "-o", shown, stderr=subprocess.PIPE)
    encoder = nfcodec_process("encode", SYNTHETIC, "-o", stream_path, *SLOW_ENCODE, stderr=subprocess.PIPE)
    part = Path(f"{stream_path}.part")
    try:
        shown_before_the_end = False
        while encoder.poll() is None:
            played = shown.read_bytes().count(b"FRAME\n") if shown.exists() else 0
            try:
                with nfcodec.open(part) as partial:
                    unfinished = not partial.complete
            except nfcodec.NfcodecError:  # not there yet, or already renamed to live.nfv
                unfinished = False
            shown_before_the_end |= played >= 1 and unfinished
            time.sleep(0.05)
        assert encoder.returncode == 0, encoder.stderr.read()
        assert player.wait(timeout=60) == 0, player.stderr.read()
    finally:
        player.kill()
        encoder.kill()
    assert shown_before_the_end
    assert shown.read_bytes().count(b"FRAME\n") == 6


def test_play_conceals_a_damaged_frame_or_stops_with_strict(tmp_path, encoded):
    encoded, _ = encoded
    with nfcodec.open(encoded) as stream:
        entry = stream.index[1]
        frames = len(stream)
    damaged = tmp_path / "damaged.nfv"
    data = bytearray(encoded.read_bytes())
    data[entry.offset + entry.size - 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    played = run("play", damaged, "-o", tmp_path / "out.y4m")
    assert played.exit_code == 0
    assert "frame 1 at byte" in played.output and "checksum mismatch" in played.output
    assert f"{frames - 1} frame(s) could not be decoded (1-{frames - 1})" in played.output
    assert (tmp_path / "out.y4m").read_bytes().count(b"FRAME\n") == frames
    strict = run("play", damaged, "--strict", "-o", tmp_path / "strict.y4m")
    assert strict.exit_code == 1 and "checksum mismatch" in strict.output
    assert (tmp_path / "strict.y4m").read_bytes().count(b"FRAME\n") == 1
    checked = run("info", damaged, "--check")
    assert checked.exit_code == 0 and "damaged    frames 1 " in checked.output
