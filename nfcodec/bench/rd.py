"""Rate-distortion: bytes per frame and PSNR of nfcodec settings against libx264 and libx265.

Every codec sees the same frames: the clip decoded by FFmpeg and resized with
area averaging to one size. Each is a :class:`Codec` (:class:`Nfcodec`,
:class:`X26x` for libx264 and libx265 through PyAV at several CRF values,
preset medium, 4:2:0, their usual use) and is measured by one function,
:func:`measure`: bytes are everything the codec wrote, and PSNR is RGB, of
each decoded frame against those source frames. BD-rate (Bjøntegaard) compares the curves over the PSNR range they share.
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from fractions import Fraction
from typing import Literal, Protocol, cast

import av
import numpy as np
from av.video.codeccontext import VideoCodecContext

from ..decoder import open as open_stream
from ..encoder import Encoder, EncodeSettings, psnr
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
    #: nfcodec only: bytes of I-frame and of P- and B-frame records (rd.csv's rows of ad0c0e8 count
    #: P-frames alone), frames decoded per second, and I-frames.
    iframe_bytes: int | None = None
    pframe_bytes: int | None = None
    decode_fps: float | None = None
    iframes: int | None = None
    #: PSNR-YUV (:func:`psnr_yuv`), the mean over frames; None for points of tables that predate it.
    psnr_yuv: float | None = None

    def quality(self, metric: str = "rgb") -> float:
        """The mean PSNR the point scores under ``metric``: "rgb" (:attr:`psnr_mean`) or "yuv" (:attr:`psnr_yuv`)."""
        if metric == "rgb":
            return self.psnr_mean
        return math.nan if self.psnr_yuv is None else self.psnr_yuv

    @property
    def bytes_per_frame(self) -> float:
        return self.bytes_total / self.frames

    @property
    def bytes_per_pframe(self) -> float | None:
        """The mean P-frame record (nfcodec only): P-frame bytes over the frames that are not I-frames."""
        if self.pframe_bytes is None or self.iframes is None:
            return None
        return self.pframe_bytes / max(self.frames - self.iframes, 1)

    def row(self) -> dict:
        return {**asdict(self), "bytes_per_frame": round(self.bytes_per_frame, 1),
                "psnr_mean": round(self.psnr_mean, 3), "psnr_min": round(self.psnr_min, 3),
                "psnr_yuv": None if self.psnr_yuv is None else round(self.psnr_yuv, 3),
                "seconds": round(self.seconds, 2),
                "decode_fps": None if self.decode_fps is None else round(self.decode_fps, 1)}


def frame_size(clip: str, size: tuple[int | None, int | None]) -> tuple[int, int]:
    """The (width, height) every codec sees: ``size`` with its missing sides from the clip's aspect ratio."""
    info = probe(clip)
    return fit_size((info.width, info.height), size)


def source_frames(clip: str, size: tuple[int | None, int | None], start: int, frames: int) -> tuple[list[np.ndarray], Fraction]:
    """The frames every codec encodes, and the clip's frame rate."""
    info = probe(clip)
    width, height = frame_size(clip, size)
    images = list(read_frames(clip, (width, height), start, frames))
    if not images:
        raise MediaError(f"{clip}: no frames from frame {start}")
    return images, info.fps


@dataclass(frozen=True)
class Encoded:
    """What a codec made of the frames: every byte it wrote, the frames it
    decodes back (RGB, at the source size) and the seconds the encode took."""

    size: int
    decoded: list[np.ndarray]
    seconds: float
    iframe_bytes: int | None = None
    pframe_bytes: int | None = None
    decode_seconds: float | None = None
    iframes: int | None = None


class Codec(Protocol):
    """A codec at one setting, as the benchmarks measure it."""

    name: str
    setting: str

    def encode(self, images: list[np.ndarray], fps: Fraction) -> Encoded:
        """Encode ``images`` at ``fps``, then decode what was written."""
        ...


class Nfcodec:
    """nfcodec under ``settings``; its bytes are the whole stream, header and index included."""

    name = "nfcodec"

    def __init__(self, settings: EncodeSettings, setting: str, device: str = "auto") -> None:
        self.settings, self.setting, self.device = settings, setting, device

    def encode(self, images: list[np.ndarray], fps: Fraction) -> Encoded:
        height, width = images[0].shape[:2]
        buffer = io.BytesIO()
        began = time.perf_counter()
        encoder = Encoder(buffer, self.settings, width=width, height=height, fps=(fps.numerator, fps.denominator),
                          device=self.device)
        for image in images:
            encoder.encode(image)
        encoder.close()
        seconds = time.perf_counter() - began
        buffer.seek(0)
        began = time.perf_counter()
        with open_stream(buffer, device=self.device) as stream:
            decoded = list(stream)
            decode_seconds = time.perf_counter() - began
            intra = sum(e.size for e in stream.index if e.kind == "iframe")
            inter = sum(e.size for e in stream.index if e.kind != "iframe")  # P- and B-frames
            iframes = sum(e.kind == "iframe" for e in stream.index)
        return Encoded(len(buffer.getvalue()), decoded, seconds, intra, inter, decode_seconds, iframes)


def video_codec(name: str, mode: Literal["r", "w"]) -> VideoCodecContext:
    """A PyAV video codec context of ``name`` for ``mode`` "w" (encode) or "r" (decode)."""
    return cast(VideoCodecContext, av.CodecContext.create(name, mode))


class X26x:
    """libx264 or libx265 through PyAV at one CRF (preset medium, 4:2:0); its bytes
    are the coded packets plus the codec's extradata."""

    def __init__(self, name: str, crf: int) -> None:
        if name not in av.codecs_available:
            raise MediaError(f"this FFmpeg build has no {name} encoder")
        self.name, self.crf, self.setting = name, crf, f"crf {crf}"

    def encode(self, images: list[np.ndarray], fps: Fraction) -> Encoded:
        height, width = images[0].shape[:2]
        encoder = video_codec(self.name, "w")
        encoder.width, encoder.height = width + width % 2, height + height % 2
        encoder.pix_fmt = "yuv420p"
        encoder.time_base = 1 / Fraction(fps)
        encoder.framerate = Fraction(fps)
        quiet = {"x265-params": "log-level=error:info=0"} if self.name == "libx265" else {}
        encoder.options = {"crf": str(self.crf), "preset": "medium", **quiet}
        began = time.perf_counter()
        packets = []
        for k, image in enumerate(images):
            padded = np.pad(image, ((0, height % 2), (0, width % 2), (0, 0)), mode="edge")
            frame = av.VideoFrame.from_ndarray(padded, format="rgb24").reformat(format="yuv420p")
            frame.pts = k
            packets.extend(encoder.encode(frame))
        packets.extend(encoder.encode(None))
        seconds = time.perf_counter() - began
        decoder = video_codec({"libx264": "h264", "libx265": "hevc"}[self.name], "r")
        decoder.extradata = encoder.extradata
        frames = [f for packet in [*packets, None] for f in decoder.decode(packet)]
        decoded = [f.to_ndarray(format="rgb24")[:height, :width] for f in frames]
        return Encoded(sum(p.size for p in packets) + len(encoder.extradata or b""), decoded, seconds)


def measure(codec: Codec, images: list[np.ndarray], fps: Fraction) -> Point:
    """Encode ``images`` with ``codec`` and score what it decodes, frame by frame, against them."""
    encoded = codec.encode(images, fps)
    if len(encoded.decoded) != len(images):
        raise MediaError(f"{codec.name} {codec.setting}: decoded {len(encoded.decoded)} of {len(images)} frames")
    scores = [psnr(decoded, image) for decoded, image in zip(encoded.decoded, images)]
    yuv = [psnr_yuv(decoded, image) for decoded, image in zip(encoded.decoded, images)]
    decode_fps = None if encoded.decode_seconds is None else len(images) / max(encoded.decode_seconds, 1e-9)
    return Point(codec.name, codec.setting, len(images), encoded.size, float(np.mean(scores)), float(np.min(scores)),
                 encoded.seconds, encoded.iframe_bytes, encoded.pframe_bytes, decode_fps, encoded.iframes,
                 float(np.mean(yuv)))


#: JVET's and Cool-chic's weights of the Y, U and V planes' PSNRs in PSNR-YUV.
YUV_WEIGHTS = (6, 1, 1)


def yuv_planes(image: np.ndarray) -> list[np.ndarray]:
    """The Y, U and V planes of an RGB uint8 image in 4:2:0, BT.601 limited range, as x264 is
    given the frames (odd sizes padded by their edge, as :class:`X26x` pads them)."""
    height, width = image.shape[:2]
    padded = np.pad(image, ((0, height % 2), (0, width % 2), (0, 0)), mode="edge")
    planar = av.VideoFrame.from_ndarray(padded, format="rgb24").reformat(format="yuv420p", dst_colorspace="ITU601")
    return [np.frombuffer(bytes(plane), np.uint8).reshape(plane.height, plane.line_size)[:, :plane.width]
            for plane in planar.planes]


def psnr_yuv(decoded: np.ndarray, source: np.ndarray) -> float:
    """PSNR-YUV in dB: the PSNRs of the Y, U and V planes (:func:`yuv_planes` of both RGB images),
    weighted 6:1:1 (:data:`YUV_WEIGHTS`). A plane that matches exactly counts at 100 dB."""
    scores = []
    for got, want in zip(yuv_planes(decoded), yuv_planes(source)):
        mse = float(np.mean((got.astype(np.float64) - want.astype(np.float64)) ** 2))
        scores.append(100.0 if mse == 0 else 10.0 * math.log10(255.0**2 / mse))
    return sum(w * s for w, s in zip(YUV_WEIGHTS, scores)) / sum(YUV_WEIGHTS)


def bd_rate(reference: list[Point], test: list[Point], span: tuple[float, float] | None = None,
            metric: str = "rgb") -> float:
    """Bjøntegaard delta rate of ``test`` against ``reference``, in percent: the
    average bitrate difference at equal PSNR over the PSNR range both cover
    (cubic fits of log-rate against PSNR; lower degree with fewer points),
    each curve taken as its Pareto front (a point that costs more and scores
    less than another is no setting anyone would pick). ``span`` (low, high dB)
    narrows the range further; ``metric`` is the PSNR (:meth:`Point.quality`). NaN
    when the ranges do not overlap or a curve has fewer than two points."""
    curves = []
    for points in (pareto(reference, metric), pareto(test, metric)):
        psnrs = np.array([p.quality(metric) for p in points])
        if np.isnan(psnrs).any():
            return math.nan
        rates = np.log10([p.bytes_per_frame for p in points])
        if len(points) < 2 or np.ptp(psnrs) == 0:
            return math.nan
        curves.append((psnrs, np.polyfit(psnrs, rates, min(3, len(points) - 1))))
    low = max(c[0].min() for c in curves)
    high = min(c[0].max() for c in curves)
    if span is not None:
        low, high = max(low, span[0]), min(high, span[1])
    if low >= high:
        return math.nan
    areas = []
    for _, fit in curves:
        integral = np.polyint(fit)
        areas.append((np.polyval(integral, high) - np.polyval(integral, low)) / (high - low))
    return float((10 ** (areas[1] - areas[0]) - 1) * 100)


def pareto(points: list[Point], metric: str = "rgb") -> list[Point]:
    """The points not beaten on both bytes and PSNR (``metric``) by another, cheapest first."""
    front: list[Point] = []
    for point in sorted(points, key=lambda p: (p.bytes_per_frame, -p.quality(metric))):
        if not front or point.quality(metric) > front[-1].quality(metric):
            front.append(point)
    return front


def parse_setting(text: str, preset: str = "default", device: str = "auto") -> Nfcodec:
    """``"l2e-4"``, ``"l1e-3:r8:k10"`` or ``"p30"``: nfcodec with lambda (l), rank (r),
    keyframe interval (k), target PSNR (p), seed (s) or B-frames (b), in any order; the rest as the defaults."""
    options: dict = {}
    names: dict[str, tuple[str, Callable[[str], float]]] = {
        "l": ("rd_lambda", float), "r": ("rank", int), "k": ("keyint", int), "p": ("target_psnr", float),
        "s": ("seed", int), "b": ("bframes", int)}
    for part in text.split(":"):
        try:
            if part[:1] not in names:
                raise ValueError
            name, kind = names[part[:1]]
            options[name] = kind(part[1:])
        except ValueError:
            raise SettingsError(f"setting {text!r}: expected lLAMBDA, rRANK, kKEYINT, pDB, sSEED or bBFRAMES joined by ':', "
                                "e.g. l2e-4:r16") from None
    return Nfcodec(EncodeSettings(preset=preset, **options), text, device)


def run(clip: str, settings: Iterable[str], crfs: Iterable[int], size: tuple[int | None, int | None],
        start: int, frames: int, preset: str, codecs: Iterable[str] = ("libx264", "libx265"),
        on_point: Callable[[Point], None] | None = None) -> list[Point]:
    """Measure every setting of nfcodec and every CRF of ``codecs`` on the same frames."""
    images, fps = source_frames(clip, size, start, frames)
    contenders: list[Codec] = [parse_setting(text, preset) for text in settings]
    contenders += [X26x(name, crf) for name in codecs for crf in crfs]
    points = []
    for codec in contenders:
        points.append(measure(codec, images, fps))
        if on_point:
            on_point(points[-1])
    return points


def read_csv(path: str, label: str) -> list[Point]:
    """The nfcodec points of an earlier run's CSV (see :func:`write_csv`), renamed ``label``."""
    with open(path, newline="") as file:
        rows = [row for row in csv.DictReader(file) if row["codec"] == "nfcodec"]
    return [Point(label, row["setting"], int(row["frames"]), int(row["bytes_total"]), float(row["psnr_mean"]),
                  float(row["psnr_min"]), float(row["seconds"]),
                  psnr_yuv=float(row["psnr_yuv"]) if row.get("psnr_yuv") else None) for row in rows]


def write_csv(path: str, points: list[Point]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(points[0].row()))
        writer.writeheader()
        for point in points:
            writer.writerow(point.row())


#: Fixed colours for the reference codecs and this release; earlier releases take the rest in turn,
#: so no two curves of a plot share a colour (matplotlib's cycle repeats after ten).
COLOURS = {"libx264": "tab:blue", "libx265": "tab:green"}
CURRENT_COLOUR = "tab:red"
OTHER_COLOURS = ("tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def colours(codecs: Iterable[str], current: str = "nfcodec") -> dict[str, str]:
    """A distinct colour for each of ``codecs``: the fixed ones, red for ``current``, then :data:`OTHER_COLOURS`."""
    fixed, spare = {**COLOURS, current: CURRENT_COLOUR}, iter(OTHER_COLOURS)
    return {codec: fixed.get(codec) or next(spare, "black") for codec in dict.fromkeys(codecs)}


def plot(path: str, points: list[Point], title: str, current: str = "nfcodec") -> bool:
    """Draw the RD curves to a PNG, each codec in its own colour and ``current`` (this release's
    label) in red and bolder; False when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    figure, axes = plt.subplots(figsize=(7, 4.5))
    for codec, colour in colours((p.codec for p in points), current).items():
        own = [p for p in points if p.codec == codec]
        front = pareto(own)  # the line joins the settings worth picking; every point is drawn
        axes.plot([p.bytes_per_frame for p in front], [p.psnr_mean for p in front], "-", color=colour, label=codec,
                  linewidth=2.2 if codec == current else 1.4)
        axes.plot([p.bytes_per_frame for p in own], [p.psnr_mean for p in own], "o", color=colour)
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
