"""PSNR-YUV as the RD bench reports it: BT.601 limited range, 4:2:0, the planes weighted 6:1:1."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nfcodec.bench.rd import Point, bd_rate, psnr_yuv, yuv_planes


def test_the_planes_are_bt601_limited_range_in_420():
    red = np.zeros((6, 5, 3), np.uint8)
    red[..., 0] = 255
    y, u, v = yuv_planes(red)
    assert y.shape == (6, 6) and u.shape == v.shape == (3, 3)  # odd widths padded as x264 is given them
    assert (int(y[0, 0]), int(u[0, 0]), int(v[0, 0])) == (81, 90, 240)


def test_psnr_yuv_weights_the_planes_6_1_1():
    rng = np.random.default_rng(3)
    source = rng.integers(0, 256, (8, 8, 3)).astype(np.uint8)
    decoded = np.clip(source.astype(int) + rng.integers(-6, 7, source.shape), 0, 255).astype(np.uint8)
    scores = [10 * math.log10(255**2 / np.mean((a.astype(float) - b.astype(float)) ** 2))
              for a, b in zip(yuv_planes(decoded), yuv_planes(source))]
    assert psnr_yuv(decoded, source) == pytest.approx((6 * scores[0] + scores[1] + scores[2]) / 8)
    assert psnr_yuv(source, source) == 100.0


def test_bd_rate_reads_the_metric_it_is_asked_for():
    def point(rate: float, rgb: float, yuv: float | None) -> Point:
        return Point("x", str(rate), 1, int(rate), rgb, rgb, 0.0, psnr_yuv=yuv)

    reference = [point(r, p, p + 2) for r, p in [(1000, 30), (2000, 33), (4000, 36), (8000, 39)]]
    half = [point(r / 2, p, p) for r, p in [(1000, 30), (2000, 33), (4000, 36), (8000, 39)]]
    assert bd_rate(reference, half) == pytest.approx(-50.0, abs=1e-6)
    assert bd_rate(reference, half, metric="yuv") > -50.0  # 2 dB worse in YUV at each rate
    assert math.isnan(bd_rate(reference, [point(500, 30, None), point(1000, 33, None)], metric="yuv"))
