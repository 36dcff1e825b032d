"""Parallel encoding and thread counts: --jobs N, the Ray backend and any thread count write the serial bytes."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from nfcodec.cli import cli
from nfcodec.encoder import PRESETS, Encoder, FrameFitter, encode_file
from nfcodec.errors import SettingsError
from nfcodec.field import available_cpus, device, fit_threads, frame_extent, frame_pixels
from nfcodec.media import read_frames

from ..conftest import BBB_CALM, SYNTHETIC, TINY

#: Every test here encodes real frames end to end (see pyproject.toml).
pytestmark = pytest.mark.slow

OPTIONS = dict(size=(32, 24), frames=7, device="cpu")


def encode(path: Path, jobs: int = 1, backend: str = "process", resume: bool = False, threads: int | None = None,
           **changes) -> bytes:
    encode_file(str(SYNTHETIC), str(path), replace(TINY, seed=5, **changes), jobs=jobs, backend=backend,
                resume=resume, threads=threads, **OPTIONS)
    return path.read_bytes()


@pytest.mark.parametrize("changes", [dict(mode="sequential", keyint=3), dict(mode="independent"),
                                     dict(mode="sequential", keyint=2, target_psnr=30.0),
                                     dict(preset="default", keyint=4), dict(preset="default", keyint=3, adapt_bframes=False)])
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


def test_fits_run_on_the_callers_threads_capped_by_their_work(tmp_path, monkeypatch):
    """A fit runs on the caller's count at most, one thread per PIXELS_PER_THREAD of an
    iteration's pixels, and the caller's count is restored after it."""
    seen: list[int] = []
    original = FrameFitter._fit_iframe

    def spy(self, frame, target):
        seen.append(torch.get_num_threads())
        return original(self, frame, target)

    monkeypatch.setattr(FrameFitter, "_fit_iframe", spy)
    before = torch.get_num_threads()
    try:
        for caller, per_thread, expected in ((1, 1, 1), (2, 1, min(2, available_cpus())), (2, 1 << 20, 1)):
            monkeypatch.setattr(device, "PIXELS_PER_THREAD", per_thread)
            torch.set_num_threads(caller)
            encode(tmp_path / f"t{caller}_{per_thread}.nfv")
            assert set(seen) == {expected} and torch.get_num_threads() == caller, (caller, per_thread)
            seen.clear()
    finally:
        torch.set_num_threads(before)


def test_threads_must_be_a_positive_count(tmp_path):
    with pytest.raises(SettingsError, match="threads must be an integer of at least 1"):
        encode(tmp_path / "x.nfv", threads=0)


def test_a_cgroup_cpu_quota_caps_the_threads(tmp_path, monkeypatch):
    """A container given 1.5 CPUs (cgroup v2) or 1 CPU (v1) runs on 2 threads or 1 at most."""
    (tmp_path / "v2" / "box").mkdir(parents=True)
    (tmp_path / "v2" / "box" / "cpu.max").write_text("150000 100000\n")
    (tmp_path / "v1" / "cpu,cpuacct" / "box").mkdir(parents=True)
    (tmp_path / "v1" / "cpu,cpuacct" / "box" / "cpu.cfs_quota_us").write_text("100000\n")
    (tmp_path / "v1" / "cpu,cpuacct" / "box" / "cpu.cfs_period_us").write_text("100000\n")
    for root, lines, quota in (("v2", "0::/box\n", 2), ("v1", "4:memory:/x\n2:cpu,cpuacct:/box\n", 1),
                               ("v2", "0::/elsewhere\n", None)):
        (tmp_path / "cgroup").write_text(lines)
        monkeypatch.setattr(device, "PROC_CGROUP", str(tmp_path / "cgroup"))
        monkeypatch.setattr(device, "CGROUP_ROOT", str(tmp_path / root))
        assert device._cgroup_quota() == quota
        assert device.available_cpus() == min(quota or 1 << 30, len(os.sched_getaffinity(0)))


#: The default preset (no --preset) at 320x240: its fits' iterations see 2^16 pixels, two threads' worth
#: (PIXELS_PER_THREAD), and a loss over its frame, past PyTorch's grain, is summed in per-thread parts.
BIG = ["--size", "320x240", "--frames", "3", "--mode", "independent", "--rank", "4", "--seed", "2",
       "--iframe-iterations", "8", "--pframe-iterations", "3"]


def _losses_with(threads: int) -> list[float]:
    """The default field's loss (PyTorch's own mean) on a 320x240 frame from 8 random starts, on ``threads`` threads."""
    pixels = frame_pixels(PRESETS["default"].architecture, 320, 240, frame_extent(320, 240), torch.device("cpu"))
    image = next(read_frames(str(BBB_CALM), (320, 240), 0, 1))
    target = torch.from_numpy(image).reshape(-1, 3).float() / 255
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        generators = [torch.Generator().manual_seed(s) for s in range(8)]
        starts = ([torch.randn(m.shape, generator=g) for m in pixels.fresh(g)] for g in generators)
        return [torch.mean((pixels.colours(m) - target) ** 2).item() for m in starts]
    finally:
        torch.set_num_threads(before)


def _cli_encode(out: Path, *extra: str, environment: dict[str, str] | None = None, prefix: tuple[str, ...] = ()) -> bytes:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    subprocess.run([*prefix, sys.executable, "-m", "nfcodec", "encode", str(BBB_CALM), "-o", str(out), "-q", *BIG,
                    *extra], env=env | (environment or {}), check=True, capture_output=True, timeout=600)
    return out.read_bytes()


@pytest.mark.skipif(available_cpus() < 2, reason="needs two CPUs for two threads")
def test_the_default_preset_writes_the_same_bytes_on_any_threads_beside_any_load(tmp_path):
    """One thread, two, OMP_NUM_THREADS, a busy neighbour, --jobs 2 and taskset to one CPU: the same bytes."""
    assert _losses_with(1) != _losses_with(2), "the frames are too small for the threads to split the work"
    default = _cli_encode(tmp_path / "default.nfv")
    assert _cli_encode(tmp_path / "one.nfv", "--threads", "1") == default
    assert _cli_encode(tmp_path / "omp.nfv", environment={"OMP_NUM_THREADS": "1"}) == default
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        assert _cli_encode(tmp_path / "busy.nfv", "--threads", "2") == default
    finally:
        busy.kill()
        busy.wait()
    assert _cli_encode(tmp_path / "jobs.nfv", "--jobs", "2") == default
    if shutil.which("taskset"):
        assert _cli_encode(tmp_path / "taskset.nfv", prefix=("taskset", "-c", "0")) == default
