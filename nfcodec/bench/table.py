"""The tidy results table of ``nfcodec bench rd``: one row per measured point, appended, never rewritten.

``benchmarks/results/rd.csv`` holds every point a release measured (its columns are
:data:`FIELDS`), so an earlier release's curve is a filter of the table, not a copy of
its rows in the next release's file. ``bench rd --table`` appends a run's points;
``--compare VERSION`` and ``bench plot`` read them back.
"""

from __future__ import annotations

import csv
import datetime
import functools
import os
import re
import subprocess
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from ..version import __version__
from .rd import Point, video_codec

#: The table's columns, in order. ``codec_version`` is nfcodec's release or the x26x library's build;
#: ``commit`` the checkout that measured the point; ``size`` the frames' WxH.
FIELDS = ("clip", "codec", "codec_version", "commit", "date", "preset", "setting", "size", "frames", "bytes",
          "psnr_mean", "psnr_min", "seconds", "iframe_bytes", "pframe_bytes", "iframes", "decode_fps", "psnr_yuv")

#: How each x26x build names itself in the SEI of its first packet.
_BUILD = {"libx264": rb"x264 - core (\d+)", "libx265": rb"x265 \(build \d+\) - ([0-9][\w.+-]*)"}


@functools.cache
def codec_version(name: str) -> str:
    """The version of ``name`` as it runs here: nfcodec's release, or the build that libx264
    or libx265 writes into its stream (found by encoding one small grey frame)."""
    if name == "nfcodec":
        return __version__
    encoder = video_codec(name, "w")
    encoder.width = encoder.height = 16
    encoder.pix_fmt, encoder.time_base = "yuv420p", Fraction(1, 25)
    if name == "libx265":
        encoder.options = {"x265-params": "log-level=error"}
    frame = av.VideoFrame.from_ndarray(np.full((16, 16, 3), 128, np.uint8), format="rgb24").reformat(format="yuv420p")
    frame.pts = 0
    data = b"".join(bytes(p) for p in [*encoder.encode(frame), *encoder.encode(None)]) + (encoder.extradata or b"")
    found = re.search(_BUILD[name], data)
    library = name.removeprefix("lib")
    return f"{library} {found.group(1).decode()}" if found else f"{library} (FFmpeg {av.ffmpeg_version_info})"


def current_commit() -> str:
    """The short commit of the checkout nfcodec runs from, or "" outside a git checkout."""
    try:
        result = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent,
                                capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ""
    return result.stdout.strip() if result.returncode == 0 else ""


def rows(points: Iterable[Point], clip: str, size: tuple[int, int], preset: str) -> list[dict]:
    """The table rows of a run's points on ``clip`` at ``size`` (WxH), nfcodec's under ``preset``."""
    commit, date = current_commit(), datetime.datetime.now(datetime.timezone.utc).date().isoformat()
    table = []
    for point in points:
        row = point.row()
        table.append({"clip": os.path.basename(clip), "codec": point.codec, "codec_version": codec_version(point.codec),
                      "commit": commit, "date": date, "preset": preset if point.codec == "nfcodec" else "medium",
                      "size": f"{size[0]}x{size[1]}", "bytes": point.bytes_total,
                      **{name: row[name] for name in FIELDS if name in row and name != "codec"}})
    return table


def append(path: str, table: list[dict]) -> None:
    """Append ``table`` to the CSV at ``path``, writing the header first when the file is new or empty."""
    new = not os.path.exists(path) or os.path.getsize(path) == 0
    with open(path, "a", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=FIELDS, lineterminator="\n")
        if new:
            writer.writeheader()
        writer.writerows(table)


def read(path: str, clip: str, codec: str = "nfcodec", version: str | None = None,
         label: str | None = None) -> list[Point]:
    """The points of ``codec`` (at ``version``, if given) on ``clip`` (its file name), called ``label``:
    those of the last commit that measured them (the table is in the order it was measured), a
    setting it measured more than once by its last row. A release measured again during its
    development is its last run: the settings an earlier run had and the last dropped are not
    its curve."""
    with open(path, newline="") as file:
        rows = [row for row in csv.DictReader(file) if row["clip"] == os.path.basename(clip)
                and row["codec"] == codec and (version is None or row["codec_version"] == version)]
    last = rows[-1]["commit"] if rows else None
    found = {row["setting"]: row for row in rows if row["commit"] == last}
    return [Point(label or codec, row["setting"], int(row["frames"]), int(row["bytes"]), float(row["psnr_mean"]),
                  float(row["psnr_min"]), float(row["seconds"]),
                  psnr_yuv=float(row["psnr_yuv"]) if row.get("psnr_yuv") else None) for row in found.values()]


def versions(path: str, clip: str) -> list[str]:
    """The nfcodec releases that measured ``clip``, oldest first (in the table's order)."""
    with open(path, newline="") as file:
        return list(dict.fromkeys(row["codec_version"] for row in csv.DictReader(file)
                                  if row["clip"] == os.path.basename(clip) and row["codec"] == "nfcodec"))
