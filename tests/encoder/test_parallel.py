"""Parallel encoding and thread counts: --jobs N, the Ray backend and any thread count write the serial bytes."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from nfcodec.cli import cli
from nfcodec.encoder import PRESETS, Encoder, encode_file
from nfcodec.errors import SettingsError
from nfcodec.field import device, fit_threads, frame_extent, frame_pixels
from nfcodec.media import read_frames

from ..conftest import BBB_CALM, SYNTHETIC, TINY

#: Every test here encodes real frames end to end (see pyproject.toml).
pytestmark = pytest.mark.slow

OPTIONS = dict(size=(32, 24), frames=7, device="cpu")


def encode(path: Path, jobs: int = 1, backend: str = "process", resume: bool = False, **changes) -> bytes:
    encode_file(str(SYNTHETIC), str(path), replace(TINY, seed=5, **changes), jobs=jobs, backend=backend,
                resume=resume, **OPTIONS)
    return path.read_bytes()


@pytest.mark.parametrize("changes", [dict(mode="sequential", keyint=3), dict(mode="independent"),
                                     dict(mode="sequential", keyint=2, target_psnr=30.0)])
def test_jobs_write_the_serial_bytes(tmp_path, changes):
    serial = encode(tmp_path / "serial.nfv", **changes)
    assert encode(tmp_path / "jobs.nfv", jobs=2, **changes) == serial


def test_the_ray_backend_writes_the_serial_bytes(tmp_path):
    ray = pytest.importorskip("ray")
    serial = encode(tmp_path / "serial.nfv", mode="sequential", keyint=3)
    try:
        assert encode(tmp_path / "ray.nfv", mode="sequential", keyint=3, jobs=2, backend="ray") == serial
        assert encode(tmp_path / "ray_independent.nfv", mode="independent", jobs=2, backend="ray") == \
            encode(tmp_path / "serial_independent.nfv", mode="independent")
    finally:
        ray.shutdown()


def test_resumed_parallel_encode_finishes_the_group_then_splits(tmp_path, monkeypatch):
    (tmp_path / "serial").mkdir()
    serial = encode(tmp_path / "serial" / "clip.nfv", mode="sequential", keyint=3)
    original = Encoder.encode

    def stop_after_four(self, image):
        if self.frames == 4:
            raise KeyboardInterrupt
        return original(self, image)

    with monkeypatch.context() as patch:
        patch.setattr(Encoder, "encode", stop_after_four)
        with pytest.raises(KeyboardInterrupt):
            encode(tmp_path / "clip.nfv", mode="sequential", keyint=3)
    assert encode(tmp_path / "clip.nfv", mode="sequential", keyint=3, jobs=2, resume=True) == serial


@pytest.mark.skipif(platform.machine() != "x86_64" or device._openmp_runtime() is None or device._fesetround() is None,
                    reason="sets x86-64's FE_DOWNWARD on PyTorch's OpenMP threads")
def test_threads_left_rounding_downwards_write_the_same_bytes(tmp_path):
    """Every frame of one CI run came out as an encode on threads rounding downwards writes them."""
    serial = encode(tmp_path / "nearest.nfv", mode="sequential", keyint=3)
    fe_downward = 0x400
    device._openmp_runtime().GOMP_parallel(device._fesetround(), fe_downward, fit_threads(), 0)
    try:
        assert encode(tmp_path / "downward.nfv", mode="sequential", keyint=3) == serial
    finally:
        device.round_to_nearest(fit_threads())


def test_work_that_does_not_split_is_refused(tmp_path):
    with pytest.raises(SettingsError, match="`keyint` N .*, or `mode` independent"):
        encode(tmp_path / "x.nfv", mode="sequential", jobs=2)
    with pytest.raises(SettingsError, match=r"`keyint` N \(each group of pictures is a job\)$"):
        encode(tmp_path / "x.nfv", mode="independent", target_psnr=30.0, jobs=2)
    result = CliRunner().invoke(cli, ["encode", str(SYNTHETIC), "-o", str(tmp_path / "y.nfv"), "--jobs", "2"])
    assert result.exit_code == 2 and "--jobs > 1 needs independent work: --keyint N" in result.output
    assert "--mode independent" in result.output and "`" not in result.output


def test_fits_run_on_the_machines_thread_count_whatever_the_caller_set(tmp_path, monkeypatch):
    """The mechanism behind reproducible bytes: every fit sees fit_threads() threads."""
    import nfcodec.encoder.optimise as optimise

    seen = []
    original = optimise._mse

    def spy(prediction, target):
        seen.append(torch.get_num_threads())
        return original(prediction, target)

    monkeypatch.setattr(optimise, "_mse", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(1 if fit_threads() > 1 else 2)
    try:
        encode(tmp_path / "x.nfv", mode="independent")
        assert torch.get_num_threads() == (1 if fit_threads() > 1 else 2)  # the caller's count is restored
    finally:
        torch.set_num_threads(before)
    assert seen and set(seen) == {fit_threads()}


#: The default preset (no --preset) on frames of 128x96 pixels: a loss over 3 x 12 288 values, past PyTorch's
#: 32 768-element grain, is summed in per-thread parts, so one thread and two can round it differently.
BIG = ["--size", "128x96", "--frames", "4", "--mode", "independent", "--rank", "4", "--seed", "2",
       "--iframe-steps", "12", "--pframe-steps", "6"]


def _losses_with(threads: int) -> list[float]:
    """The default field's loss on a 128x96 frame from 16 random starts (grids and layers), on ``threads`` threads."""
    pixels = frame_pixels(PRESETS["default"].architecture, 128, 96, frame_extent(128, 96), torch.device("cpu"))
    image = next(read_frames(str(BBB_CALM), (128, 96), 0, 1))
    target = torch.from_numpy(image).reshape(-1, 3).float() / 255
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        generators = [torch.Generator().manual_seed(s) for s in range(16)]
        starts = ([torch.randn(m.shape, generator=g) for m in pixels.fresh(g)] for g in generators)
        return [torch.mean((pixels.colours(m) - target) ** 2).item() for m in starts]
    finally:
        torch.set_num_threads(before)


def _cli_encode(out: Path, threads: int | None, *extra: str) -> bytes:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if threads is not None:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    subprocess.run([sys.executable, "-m", "nfcodec", "encode", str(BBB_CALM), "-o", str(out), "-q", *BIG, *extra],
                   env=env, check=True, capture_output=True, timeout=600)
    return out.read_bytes()


def test_the_default_preset_writes_the_same_bytes_at_any_thread_count_and_jobs(tmp_path):
    assert _losses_with(1) != _losses_with(2), "the frames are too small for the threads to split the work"
    default = _cli_encode(tmp_path / "default.nfv", None)
    assert _cli_encode(tmp_path / "one.nfv", 1) == default
    assert _cli_encode(tmp_path / "jobs.nfv", None, "--jobs", "2") == default
