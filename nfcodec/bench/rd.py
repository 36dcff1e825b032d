"""Rate-distortion: bytes per frame and PSNR of nfcodec settings against libx264 and libx265.

Every codec sees the same frames: the clip decoded by FFmpeg and resized with
area averaging to one size. PSNR is RGB, of each decoded frame against those
source frames. x264 and x265 run through PyAV at several CRF values (preset
medium, 4:2:0, their usual use); their bytes are the coded packets plus the
codec's extradata. nfcodec's bytes are the whole stream, header and index
included. BD-rate (Bjøntegaard) compares the curves over the PSNR range they share.
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import asdict, dataclass
from fractions import Fraction
from typing import Callable, Iterable

import av
import numpy as np

from ..decoder import open as open_stream
from ..encoder import PRESETS, Encoder, psnr
from ..errors import MediaError, SettingsError
from ..media import fit_size, probe, read_frames

#: Default CRF ladders: they span the PSNR range nfcodec reaches on small clips and beyond.
CRFS = (18, 24, 30, 36, 42, 48)


@dataclass(frozen=True)
class Point:
    """One encode of the clip: a codec at one setting, its size and its quality."""

    codec: str
    setting: str
    frames: int
    bytes_total: int
    psnr_mean: float
    psnr_min: float
    seconds: float

    @property
    def bytes_per_frame(self) -> float:
        return self.bytes_total / self.frames

    def row(self) -> dict:
        return {**asdict(self), "bytes_per_frame": round(self.bytes_per_frame, 1),
                "psnr_mean": round(self.psnr_mean, 3), "psnr_min": round(self.psnr_min, 3),
                "seconds": round(self.seconds, 2)}


def source_frames(clip: str, size: tuple[int | None, int | None], start: int, frames: int) -> tuple[list[np.ndarray], Fraction]:
    """The frames every codec encodes, and the clip's frame rate."""
    info = probe(clip)
    width, height = fit_size((info.width, info.height), size)
    images = list(read_frames(clip, (width, height), start, frames))
    if not images:
        raise MediaError(f"{clip}: no frames from frame {start}")
    return images, info.fps


def nfcodec_point(images: list[np.ndarray], fps: Fraction, setting: str, preset: str = "default",
                  seed: int = 0, **options) -> Point:
    """Encode ``images`` with nfcodec (``options`` as for :class:`Encoder`) and measure the decoded stream."""
    height, width = images[0].shape[:2]
    buffer = io.BytesIO()
    began = time.perf_counter()
    encoder = Encoder(buffer, width=width, height=height, fps=(fps.numerator, fps.denominator),
                      preset=PRESETS[preset], seed=seed, **options)
    for image in images:
        encoder.encode(image)
    encoder.close()
    seconds = time.perf_counter() - began
    buffer.seek(0)
    with open_stream(buffer) as stream:
        scores = [psnr(decoded, image) for decoded, image in zip(stream, images)]
    return Point("nfcodec", setting, len(images), len(buffer.getvalue()), float(np.mean(scores)), float(np.min(scores)),
                 seconds)


def video_codec_point(images: list[np.ndarray], fps: Fraction, codec: str, crf: int) -> Point:
    """Encode ``images`` with ``codec`` (libx264 / libx265) at ``crf`` and measure its decoded frames."""
    if codec not in av.codecs_available:
        raise MediaError(f"this FFmpeg build has no {codec} encoder")
    height, width = images[0].shape[:2]
    encoder = av.CodecContext.create(codec, "w")
    encoder.width, encoder.height = width + width % 2, height + height % 2
    encoder.pix_fmt = "yuv420p"
    encoder.time_base = 1 / Fraction(fps)
    encoder.framerate = Fraction(fps)
    encoder.options = {"crf": str(crf), "preset": "medium", **({"x265-params": "log-level=error:info=0"} if codec == "libx265" else {})}
    began = time.perf_counter()
    packets = []
    for k, image in enumerate(images):
        padded = np.pad(image, ((0, height % 2), (0, width % 2), (0, 0)), mode="edge")
        frame = av.VideoFrame.from_ndarray(padded, format="rgb24").reformat(format="yuv420p")
        frame.pts = k
        packets.extend(encoder.encode(frame))
    packets.extend(encoder.encode(None))
    seconds = time.perf_counter() - began
    size = sum(p.size for p in packets) + len(encoder.extradata or b"")
    decoder = av.CodecContext.create(codec.removeprefix("lib").replace("x264", "h264").replace("x265", "hevc"), "r")
    decoder.extradata = encoder.extradata
    decoded = []
    for packet in packets:
        decoded.extend(decoder.decode(packet))
    decoded.extend(decoder.decode(None))
    scores = [psnr(f.to_ndarray(format="rgb24")[:height, :width], image) for f, image in zip(decoded, images)]
    if len(scores) != len(images):
        raise MediaError(f"{codec}: decoded {len(scores)} of {len(images)} frames")
    return Point(codec, f"crf {crf}", len(images), size, float(np.mean(scores)), float(np.min(scores)), seconds)


def bd_rate(reference: list[Point], test: list[Point]) -> float:
    """Bjøntegaard delta rate of ``test`` against ``reference``, in percent: the
    average bitrate difference at equal PSNR over the PSNR range both cover
    (cubic fits of log-rate against PSNR; lower degree with fewer points),
    each curve taken as its Pareto front (a point that costs more and scores
    less than another is no setting anyone would pick). NaN when the ranges do
    not overlap or a curve has fewer than two points."""
    curves = []
    for points in (pareto(reference), pareto(test)):
        psnrs = np.array([p.psnr_mean for p in points])
        rates = np.log10([p.bytes_per_frame for p in points])
        if len(points) < 2 or np.ptp(psnrs) == 0:
            return math.nan
        curves.append((psnrs, np.polyfit(psnrs, rates, min(3, len(points) - 1))))
    low = max(c[0].min() for c in curves)
    high = min(c[0].max() for c in curves)
    if low >= high:
        return math.nan
    areas = []
    for _, fit in curves:
        integral = np.polyint(fit)
        areas.append((np.polyval(integral, high) - np.polyval(integral, low)) / (high - low))
    return float((10 ** (areas[1] - areas[0]) - 1) * 100)


def pareto(points: list[Point]) -> list[Point]:
    """The points not beaten on both bytes and PSNR by another, cheapest first."""
    front: list[Point] = []
    for point in sorted(points, key=lambda p: (p.bytes_per_frame, -p.psnr_mean)):
        if not front or point.psnr_mean > front[-1].psnr_mean:
            front.append(point)
    return front


def parse_setting(text: str) -> tuple[str, dict]:
    """``"int8:r16"``, ``"float16:r4:k10"`` or ``"int6:p30"``: quant mode, then rank (r),
    keyframe interval (k) or target PSNR (p) in any order."""
    parts = text.split(":")
    options: dict = {"quant": parts[0]}
    for part in parts[1:]:
        key, value = part[:1], part[1:]
        try:
            if key == "r":
                options["rank"] = int(value)
            elif key == "k":
                options["keyint"] = int(value)
            elif key == "p":
                options["target_psnr"] = float(value)
            else:
                raise ValueError
        except ValueError:
            raise SettingsError(f"setting {text!r}: expected QUANT[:rN][:kN][:pDB], e.g. int8:r16") from None
    return text, options


def run(clip: str, settings: Iterable[str], crfs: Iterable[int], size: tuple[int | None, int | None],
        start: int, frames: int, preset: str, codecs: Iterable[str] = ("libx264", "libx265"),
        on_point: Callable[[Point], None] | None = None) -> list[Point]:
    """Measure every setting of nfcodec and every CRF of ``codecs`` on the same frames."""
    images, fps = source_frames(clip, size, start, frames)
    points = []
    for text in settings:
        name, options = parse_setting(text)
        points.append(nfcodec_point(images, fps, name, preset, **options))
        if on_point:
            on_point(points[-1])
    for codec in codecs:
        for crf in crfs:
            points.append(video_codec_point(images, fps, codec, crf))
            if on_point:
                on_point(points[-1])
    return points


def write_csv(path: str, points: list[Point]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(points[0].row()))
        writer.writeheader()
        for point in points:
            writer.writerow(point.row())


def plot(path: str, points: list[Point], title: str) -> bool:
    """Draw the RD curves to a PNG; False when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    figure, axes = plt.subplots(figsize=(7, 4.5))
    for codec in dict.fromkeys(p.codec for p in points):
        curve = sorted((p for p in points if p.codec == codec), key=lambda p: p.bytes_per_frame)
        axes.plot([p.bytes_per_frame for p in curve], [p.psnr_mean for p in curve], "o-", label=codec)
    axes.set_xscale("log")
    axes.set_xlabel("bytes per frame")
    axes.set_ylabel("PSNR (RGB, dB)")
    axes.set_title(title)
    axes.grid(True, which="both", alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return True
