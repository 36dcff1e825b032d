"""``nfcodec bench``: the benchmarks as commands; each prints a table and can write files."""

from __future__ import annotations

import datetime
import json
import math
import os

import click

from ..media import parse_size
from ..version import __version__
from . import rd as rd_bench
from . import table as rd_table


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers, got {text!r}") from None


def _span(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        low, high = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"expected LOW,HIGH in dB, got {text!r}", param_hint="--psnr-range") from None
    return low, high


@click.group()
def bench() -> None:
    """Measure nfcodec on this machine: rate-distortion, the paper's tables, speed."""


@bench.command()
@click.argument("clip")
@click.option("--settings", default="l1e-3,l4e-4,l2e-4,l1e-4", show_default=True,
              help="nfcodec settings, comma-separated, each lLAMBDA, rRANK, kKEYINT, pTARGET_PSNR, sSEED or bBFRAMES "
              "joined by ':'.")
@click.option("--crf", "crfs", default=",".join(map(str, rd_bench.CRFS)), show_default=True,
              help="CRF values for libx264 and libx265.")
@click.option("--size", help="Resize to WxH first (all codecs see the same frames) [default: native].")
@click.option("--start", type=int, default=0, show_default=True, help="First frame.")
@click.option("--frames", type=int, default=50, show_default=True, help="Frames to encode.")
@click.option("--preset", default="default", show_default=True, help="nfcodec preset.")
@click.option("--csv", "csv_path", help="Write every point as CSV here.")
@click.option("--png", "png_path", help="Draw the RD curves here (needs matplotlib: pip install 'nfcodec[plot]').")
@click.option("--json", "json_path", help="Write the points and BD-rates as JSON here.")
@click.option("--baseline", "baselines", multiple=True, metavar="CSV[=LABEL]",
              help="CSV of an earlier run (--csv) whose nfcodec points are compared too, called LABEL "
                   "(default: --baseline-label); repeat for several.")
@click.option("--baseline-label", default="nfcodec 0.3", show_default=True, help="What to call --baseline points.")
@click.option("--table", "table_path", metavar="CSV",
              help="Append every measured point to this tidy table (e.g. benchmarks/results/rd.csv), one row each.")
@click.option("--compare", "compare", multiple=True, metavar="VERSION",
              help="Compare with the nfcodec points that release VERSION measured on this clip, read from --table; "
                   "repeat for several.")
@click.option("--psnr-range", help="LOW,HIGH: BD-rates only over this PSNR range (dB) [default: all both cover].")
def rd(clip: str, settings: str, crfs: str, size: str | None, start: int, frames: int, preset: str,
       csv_path: str | None, png_path: str | None, json_path: str | None, baselines: tuple[str, ...],
       baseline_label: str, table_path: str | None, compare: tuple[str, ...], psnr_range: str | None) -> None:
    """Bytes per frame and PSNR of nfcodec against libx264 and libx265, and BD-rates."""
    span = _span(psnr_range)
    click.echo(f"{'codec':<12} {'setting':<14} {'bytes/frame':>11} {'I bytes':>8} {'P B/frame':>9} {'PSNR mean':>9} "
               f"{'min':>6} {'PSNR-YUV':>8} {'enc s/frame':>11} {'dec fps':>7}")

    def show(point: rd_bench.Point) -> None:
        per_p = "" if point.bytes_per_pframe is None else f"{point.bytes_per_pframe:.1f}"
        decode = "" if point.decode_fps is None else f"{point.decode_fps:.1f}"
        yuv = "" if point.psnr_yuv is None else f"{point.psnr_yuv:.2f}"
        click.echo(f"{point.codec:<12} {point.setting:<14} {point.bytes_per_frame:>11.1f} "
                   f"{'' if point.iframe_bytes is None else point.iframe_bytes:>8} {per_p:>9} {point.psnr_mean:>9.2f} "
                   f"{point.psnr_min:>6.2f} {yuv:>8} {point.seconds / point.frames:>11.3f} {decode:>7}")

    baseline = []
    for given in baselines:
        path, _, label = given.partition("=")
        baseline += rd_bench.read_csv(path, label or baseline_label)
    if compare:
        if table_path is None:
            raise click.UsageError("--compare reads the points of earlier releases from --table")
        baseline += [p for version in compare
                     for p in rd_table.read(table_path, clip, version=version, label=f"nfcodec {version}")]
    for point in baseline:
        show(point)
    wanted = parse_size(size) if size else (None, None)
    measured = rd_bench.run(clip, [s for s in settings.split(",") if s], _ints(crfs), wanted, start, frames, preset,
                            on_point=show)
    if table_path:
        rd_table.append(table_path, rd_table.rows(measured, clip, rd_bench.frame_size(clip, wanted), preset))
    points = baseline + measured
    ours = [p for p in points if p.codec == "nfcodec"]
    rates: dict[str, dict[str, float]] = {"rgb": {}, "yuv": {}}
    within = "" if span is None else f" over {span[0]:g}-{span[1]:g} dB"
    for codec in dict.fromkeys(p.codec for p in points if p.codec != "nfcodec"):
        theirs = [p for p in points if p.codec == codec]
        for metric, found in rates.items():
            found[codec] = rd_bench.bd_rate(theirs, ours, span, metric)
        shown = ", ".join(f"{'no PSNR overlap' if math.isnan(found[codec]) else f'{found[codec]:+.1f} %'} "
                          f"(PSNR-{metric.upper()})" for metric, found in rates.items())
        click.echo(f"BD-rate of nfcodec against {codec}{within}: {shown} (bytes at equal PSNR; negative is smaller)")
    if csv_path:
        rd_bench.write_csv(csv_path, points)
    if png_path and not rd_bench.plot(png_path, points, f"{os.path.basename(clip)}, {frames} frames"):
        click.echo("matplotlib is not installed: no PNG drawn (pip install 'nfcodec[plot]')", err=True)
    if json_path:
        with open(json_path, "w") as file:
            json.dump({"points": [p.row() for p in points], "bd_rate_percent": rates["rgb"],
                       "bd_rate_yuv_percent": rates["yuv"]}, file, indent=2)


@bench.command()
@click.argument("table_path", metavar="TABLE")
@click.option("--clip", required=True, help="The clip whose points to draw (its file name in the table).")
@click.option("--compare", "compare", multiple=True, metavar="VERSION",
              help="Earlier nfcodec releases to draw beside the current one (at most a few); repeat for several.")
@click.option("--current", help="The release drawn as the current one [default: the table's latest].")
@click.option("--png", "png_path", required=True, help="Where to draw the curves.")
def plot(table_path: str, clip: str, compare: tuple[str, ...], current: str | None, png_path: str) -> None:
    """Draw a clip's RD curves from the results table, one nfcodec release against libx264, libx265 and
    the --compare releases, and print its BD-rates against each."""
    known = rd_table.versions(table_path, clip)
    if not known:
        raise click.UsageError(f"{table_path} has no nfcodec points of {clip}")
    current = current or known[-1]
    points = [p for version in (current, *compare)
              for p in rd_table.read(table_path, clip, version=version, label=f"nfcodec {version}")]
    points += [p for codec in ("libx264", "libx265") for p in rd_table.read(table_path, clip, codec)]
    ours = [p for p in points if p.codec == f"nfcodec {current}"]
    for codec in dict.fromkeys(p.codec for p in points if p.codec != f"nfcodec {current}"):
        rate = rd_bench.bd_rate([p for p in points if p.codec == codec], ours)
        shown = "no PSNR overlap" if math.isnan(rate) else f"{rate:+.1f} %"
        click.echo(f"BD-rate of nfcodec {current} against {codec}: {shown}")
    frames = points[0].frames
    if not rd_bench.plot(png_path, points, f"{os.path.basename(clip)}, {frames} frames", current=f"nfcodec {current}"):
        raise click.ClickException("matplotlib is not installed: pip install 'nfcodec[plot]'")
    click.echo(f"{png_path}: nfcodec {', '.join((current, *compare))} against libx264 and libx265")


@bench.command()
@click.argument("clip")
@click.option("--pair", default="0,40", show_default=True, help="Frames A,B of the image pair.")
@click.option("--frames", type=int, default=100, show_default=True, help="Frames of the sequential run.")
@click.option("--video-ranks", default="16", show_default=True, help="Ranks of the sequential runs, comma-separated.")
@click.option("--network", default="mlp", show_default=True,
              help="Frequency-MLP preset whose network the image pair uses ('paper' is the paper's 340 k-parameter "
              "image network); its base is fitted with the mlp preset's I-frame schedule.")
@click.option("--steps", type=int, default=300, show_default=True, help="Step budget of each update of the image pair.")
@click.option("--preset", default="mlp", show_default=True, help="Preset of the sequential runs.")
@click.option("--skip-video", is_flag=True, help="Only the image-pair table.")
@click.option("--json", "json_path", help="Write every figure as JSON here.")
def paper(clip: str, pair: str, frames: int, video_ranks: str, network: str, steps: int, preset: str,
          skip_video: bool, json_path: str | None) -> None:
    """The paper's image-pair table (LoRA ranks, full fine-tuning, SVD of it) and its video drift figure."""
    from dataclasses import replace

    from ..encoder import PRESETS, EncodeSettings
    from ..format import Architecture
    from . import paper as paper_bench

    first, second = _ints(pair)
    pair_preset = replace(PRESETS[network], iframe=PRESETS["mlp"].iframe)
    arch = pair_preset.architecture
    if not isinstance(arch, Architecture):
        raise click.BadParameter(f"expected a frequency-MLP preset (draft, mlp, paper), got {network!r}",
                                 param_hint="--network")
    rows, base_psnr = paper_bench.image_pair(clip, first, second, pair_preset, steps)
    click.echo(f"image pair: frames {first} -> {second} of {os.path.basename(clip)}; network L={arch.frequencies}, "
               f"{arch.hidden_layers} x {arch.hidden_width}, {arch.parameter_count()} parameters; base on A: {base_psnr:.2f} dB")
    click.echo(f"{'method':<18} {'params':>8} {'% of FT':>8} {'PSNR':>7} {'steps':>6} {'s':>6}   paper (mean of 8 scenes)")
    for row in rows:
        rank = int(row.method.split("=")[1]) if row.method.startswith("LoRA") else None
        key = "FT" if row.method == "full fine-tuning" else rank
        ref = paper_bench.PAPER_TABLE.get(key)
        theirs = f"{ref[0]:>8} {ref[1]:>5.1f} % {ref[2]:.1f} dB" if ref else ""
        click.echo(f"{row.method:<18} {row.parameters:>8} {row.percent_of_full:>7.1f}% {row.psnr:>7.2f} {row.steps:>6} "
                   f"{row.seconds:>6.1f}   {theirs}")
    figures: dict = {"pair": [first, second], "base_psnr_on_A": base_psnr, "rows": [vars(r) for r in rows], "video": []}
    if not skip_video:
        click.echo(f"sequential video, {frames} frames of {os.path.basename(clip)} "
                   "(the paper: 39.2 ± 1 dB at r=16 on 1080p footage)")
        for rank in _ints(video_ranks):
            run = paper_bench.sequence(clip, frames, EncodeSettings(preset=preset, rank=rank, rd_lambda=0.0))
            figures["video"].append(run)
            click.echo(f"  r={rank:<3} {run['frames']} frames: PSNR {run['mean']:.2f} ± {run['std']:.2f} dB, first 10 "
                       f"{run['first10']:.2f} dB, last 10 {run['last10']:.2f} dB "
                       f"(drift {run['last10'] - run['first10']:+.2f} dB), "
                       f"{run['bytes']} bytes, {run['seconds']:.0f} s")
    if json_path:
        with open(json_path, "w") as file:
            json.dump(figures, file, indent=2)


@bench.command()
@click.option("--clip", default="samples/bbb_calm_128x72.mp4", show_default=True, help="Clip for decoding and encoding.")
@click.option("--long-clip", default="samples/bbb_long_128x72.mp4", show_default=True, help="100+ frames, for seeking.")
@click.option("--race-clip", default="samples/bbb_crop_512x512.mp4", show_default=True,
              help="Frames of 2^18+ pixels for the P-frame training race against the paper's loop.")
@click.option("--presets", default="draft,default,mlp,paper", show_default=True)
@click.option("--frames", type=int, default=6, show_default=True,
              help="Frames encoded per preset (1 I + P); decoding uses the whole clip.")
@click.option("--large-size", default="352x288", show_default=True,
              help="WxH: decoding is also timed on a stream of the clip resized to this size.")
@click.option("--capped-steps", type=int, default=30, show_default=True,
              help="Step cap for the paper preset's fits (its 30 000-step budget is for a GPU).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--skip-race", is_flag=True, help="Leave out the 512x512 training race (minutes on a CPU).")
@click.option("--native", "native_clips", multiple=True,
              default=("samples/bbb_calm_640x360.mp4@352x288", "samples/bbb_calm_640x360.mp4",
                       "samples/bbb_calm_1280x720.mp4"), show_default=True,
              help="Clips encoded with the default preset as 'nfcodec encode' does, at their own size, or "
                   "CLIP@WxH resized as with --size (repeatable).")
@click.option("--native-frames", type=click.IntRange(min=1), default=3, show_default=True,
              help="Frames of each --native clip.")
@click.option("--skip-native", is_flag=True, help="Leave out the native-size encodes (minutes on a CPU).")
@click.option("--json", "json_path", help="Write every figure as JSON here.")
def speed(clip: str, long_clip: str, race_clip: str, presets: str, frames: int, large_size: str, capped_steps: int,
          device: str, skip_race: bool, native_clips: tuple[str, ...], native_frames: int, skip_native: bool,
          json_path: str | None) -> None:
    """Decode and encode speed as fractions of this machine's matmul ceiling, seeking, and the training race."""
    import platform

    import torch

    from ..encoder import PRESETS
    from ..field import fit_threads, resolve_device
    from ..field.fused import kernel_available
    from ..media import read_frames
    from . import speed as speed_bench

    target = resolve_device(device)
    cpu = f"CPU ({platform.processor() or platform.machine()}, {fit_threads()} threads)"
    name = torch.cuda.get_device_name(target) if target.type == "cuda" else cpu
    ceiling = speed_bench.matmul_ceiling(target)
    fused = target.type == "cpu" and kernel_available()
    click.echo(f"device: {name}; float32 matmul ceiling {ceiling:.1f} GFLOP/s (2048^3, median of 9); "
               f"large frames' fits by {'the compiled kernels' if fused else 'torch operators'}")
    figures: dict = {"device": name, "ceiling_gflops": ceiling, "fused_kernel": fused, "nfcodec": __version__,
                     "commit": rd_table.current_commit(),
                     "date": datetime.datetime.now(datetime.timezone.utc).date().isoformat()}
    clip_images = list(read_frames(clip))
    large = rd_bench.frame_size(clip, parse_size(large_size))
    large_images = list(read_frames(clip, large))
    images = clip_images[:frames]
    h, w = images[0].shape[:2]
    click.echo(f"{os.path.basename(clip)} at {w}x{h} (decoding also at {large[0]}x{large[1]}):")
    click.echo(f"{'preset':<8} {'MAC/px':>7} {'decode fps':>10} {'at ' + large_size:>10} {'render GFLOP/s':>15} "
               f"{'of ceiling':>10}  "
               f"{'I-frame s (steps)':>18} {'I GFLOP/s':>9} {'P-frame s (steps)':>18} {'P GFLOP/s':>9} {'P PSNR':>7}")
    figures["presets"] = _preset_speeds(presets.split(","), clip_images, large_images, images, capped_steps,
                                        device, ceiling)
    if "paper" in presets.split(","):
        click.echo(f"  * paper preset fits capped at {capped_steps} steps: its per-step rate, not its quality")
    long_images = list(read_frames(long_clip, None, 0, 100))
    seek = speed_bench.seeking("default", long_images, device)
    figures["seek"] = seek
    click.echo(f"seek to frame {seek['frames'] - 1} of a {seek['frames']}-frame sequential stream (default preset), "
               f"fresh open: {seek['seek_last_s'] * 1000:.1f} ms; rendering one frame: {seek['render_one_s'] * 1000:.1f} ms "
               f"({seek['seek_last_s'] / seek['render_one_s']:.1f}x)")
    if not skip_native:
        figures["native"] = _native_speeds(native_clips, native_frames, device, ceiling)
    if not skip_race:
        race = speed_bench.training_race(race_clip, PRESETS["mlp"], 16, device)
        figures["race"] = race
        click.echo(
            f"P-frame training race at {race['pixels']} pixels, mlp preset, rank 16, to {race['goal_psnr']:.1f} dB: "
            f"nfcodec {race['ours_s']:.1f} s ({race['ours_steps']} steps, {race['ours_psnr']:.2f} dB); paper's loop "
            f"{race['paper_s']:.1f} s ({race['paper_steps']} steps, {race['paper_psnr']:.2f} dB"
            f"{'' if race['paper_reached'] else ', not reached: stopped at the time cap'}): {race['speedup']:.1f}x"
        )
    if json_path:
        with open(json_path, "w") as file:
            json.dump(figures, file, indent=2)


def _preset_speeds(presets: list[str], clip_images: list, large_images: list, images: list, capped_steps: int,
                   device: str, ceiling: float) -> dict:
    """``bench speed``'s table of each preset's decode and encode speed, printed; its figures by preset."""
    from ..encoder import EncodeSettings
    from . import speed as speed_bench

    figures = {}
    for preset_name in presets:
        capped = capped_steps if preset_name == "paper" else None
        settings = EncodeSettings(preset=preset_name, iframe_iterations=capped, pframe_iterations=capped)
        dec = speed_bench.decoding(preset_name, clip_images, device)
        dec_large = speed_bench.decoding(preset_name, large_images, device)
        enc = speed_bench.encoding(settings, images, device)
        figures[preset_name] = {"decode": dec, "decode_large": dec_large, "encode": enc,
                                "capped": preset_name == "paper"}
        cap = "*" if preset_name == "paper" else " "
        click.echo(f"{preset_name:<8} {dec['macs_per_pixel']:>7.0f} {dec['fps']:>10.1f} {dec_large['fps']:>10.1f} "
                   f"{dec['gflops']:>15.1f} {dec['gflops'] / ceiling:>9.0%}  "
                   f"{enc['iframe_s']:>9.2f} ({enc['iframe_steps']:>4}){cap} {enc['iframe_gflops'] / ceiling:>8.0%} "
                   f"{enc['pframe_s']:>9.2f} ({enc['pframe_steps']:>5.0f}){cap} {enc['pframe_gflops'] / ceiling:>8.0%} "
                   f"{enc['pframe_psnr']:>7.2f}")
    return figures


def _clip_at_size(spec: str) -> tuple[str, tuple[int, int] | None]:
    """A ``--native`` clip: ``CLIP`` at its own size, or ``CLIP@WxH`` resized to W x H."""
    path, at, size = spec.rpartition("@")
    return (path, rd_bench.frame_size(path, parse_size(size))) if at else (spec, None)


def _native_speeds(native_clips: tuple[str, ...], native_frames: int, device: str, ceiling: float) -> list:
    """``bench speed``'s encodes of each clip at its native size, as ``nfcodec encode`` runs them, printed."""
    from ..encoder import EncodeSettings
    from . import speed as speed_bench

    runs = []
    click.echo(f"native size, default preset, {native_frames} frames each, as 'nfcodec encode' runs them:")
    click.echo(f"{'clip':<24} {'size':>9} {'estimate s':>10} {'encode s':>8} {'of estimate':>11} "
               f"{'I-frame s':>9} {'I GFLOP/s':>9} {'of ceiling':>10} {'P-frame s':>9} {'P GFLOP/s':>9} {'of ceiling':>10} "
               f"{'PSNR':>6} {'bytes':>8}")
    for native_clip in native_clips:
        path, size = _clip_at_size(native_clip)
        run = speed_bench.native(EncodeSettings(), path, native_frames, device, size)
        runs.append(run)
        click.echo(f"{run['clip']:<24} {run['width']:>4}x{run['height']:<4} {run['estimate_s']:>10.1f} "
                   f"{run['seconds']:>8.1f} {run['seconds'] / run['estimate_s']:>10.2f}x {run['iframe_s']:>9.1f} "
                   f"{run['iframe_gflops']:>9.2f} {run['iframe_gflops'] / ceiling:>10.1%} {run['pframe_s']:>9.1f} "
                   f"{run['pframe_gflops']:>9.2f} {run['pframe_gflops'] / ceiling:>10.1%} {run['psnr']:>6.2f} {run['bytes']:>8}")
    return runs
