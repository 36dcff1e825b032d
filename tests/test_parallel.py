"""Parallel encoding: --jobs N and the Ray backend write the serial encode's bytes."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from nfcodec.cli import cli
from nfcodec.encoder import encode_file
from nfcodec.errors import SettingsError

from .conftest import SYNTHETIC, TINY

SETTINGS = dict(preset=TINY, size=(32, 24), frames=7, seed=5, device="cpu")


def encode(path, **options) -> bytes:
    encode_file(str(SYNTHETIC), str(path), **SETTINGS, **options)
    return path.read_bytes()


@pytest.mark.parametrize("options", [dict(mode="sequential", keyint=3), dict(mode="independent"),
                                     dict(mode="sequential", keyint=2, target_psnr=30.0)])
def test_jobs_write_the_serial_bytes(tmp_path, options):
    serial = encode(tmp_path / "serial.nfv", **options)
    assert encode(tmp_path / "jobs.nfv", jobs=2, **options) == serial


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
    from nfcodec.encoder import Encoder

    serial = encode(tmp_path / "serial" / "clip.nfv" if (tmp_path / "serial").mkdir() is None else None,
                    mode="sequential", keyint=3)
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


def test_work_that_does_not_split_is_refused(tmp_path):
    with pytest.raises(SettingsError, match="--keyint"):
        encode(tmp_path / "x.nfv", mode="sequential", jobs=2)
    with pytest.raises(SettingsError, match="--keyint"):
        encode(tmp_path / "x.nfv", mode="independent", target_psnr=30.0, jobs=2)
    result = CliRunner().invoke(cli, ["encode", str(SYNTHETIC), "-o", str(tmp_path / "y.nfv"), "--jobs", "2"])
    assert result.exit_code == 2 and "--keyint" in result.output
