"""The ``nfcodec`` command: ``encode``, ``play``, ``info``, ``serve`` and ``export-web``.

Every failure the package expects ends in one line on stderr,
``nfcodec: error: ...``, and a non-zero exit status: 1 for a bad file or
stream, 2 for a bad option, 130 when interrupted.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from typing import Any

import click

from .bench.commands import bench
from .decoder import Stream, count_frames
from .decoder import open as open_stream
from .encoder import PRESETS, EncodeEstimate, EncodeSettings, EncodeSummary, FitProgress, FrameReport, encode_file, partial_path
from .encoder.jobs import BACKENDS
from .errors import CorruptRecordError, NfcodecError, OutputExistsError, SettingsError, StreamError
from .field import DEVICES, kind_of
from .format.records import MAX_RANK, MODES
from .media import (
    PIPE_FORMATS,
    fit_size,
    parse_size,
    parse_start,
    show_in_window,
    window_unavailable,
    write_raw,
    write_video,
    write_y4m,
)
from .version import __version__


class _Cli(click.Group):
    """A click group that turns every expected failure into one line and an exit status."""

    def main(self, args: Any = None, prog_name: str | None = None, **extra: Any) -> Any:  # type: ignore[override]
        """click's main, always in non-standalone mode, so this group decides every exit status."""
        extra.pop("standalone_mode", None)
        try:
            status = super().main(args, prog_name or "nfcodec", standalone_mode=False, **extra)
        except click.UsageError as exc:
            hint = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
            _fail(f"{exc.format_message()}{hint}", 2)
        except _Failed as failed:
            _fail(_with_flags(str(failed.error)), 2 if isinstance(failed.error, SettingsError) else 1)
        except (KeyboardInterrupt, click.Abort):
            _fail("interrupted", 130)
        except click.ClickException as exc:
            _fail(exc.format_message(), exc.exit_code)
        sys.exit(status if isinstance(status, int) else 0)

    def invoke(self, ctx: click.Context) -> Any:
        """Run the command, carrying nfcodec's errors past click's main, which would take a
        :class:`TruncatedStreamError` (an ``EOFError``) for end of input and report an interrupt."""
        try:
            return super().invoke(ctx)
        except NfcodecError as exc:
            raise _Failed(exc) from exc


class _Failed(Exception):
    """An error of nfcodec's on its way from a command to :meth:`_Cli.main`."""

    def __init__(self, error: NfcodecError) -> None:
        super().__init__(str(error))
        self.error = error


#: The flag of each setting (an :class:`EncodeSettings` field or an argument of ``encode_file``) whose
#: flag is not --NAME-WITH-DASHES.
FLAGS = {"rd_lambda": "--lambda", "overwrite": "--force"}
#: How the library's messages name a setting: in backquotes, as Python spells it.
_NAMED_SETTING = re.compile(r"`([a-z][a-z0-9_]*)`")


def _flag(setting: str) -> str:
    """The command line's flag for ``setting``."""
    return FLAGS.get(setting, "--" + setting.replace("_", "-"))


def _with_flags(message: str) -> str:
    """``message`` of a library error with each setting it names (```keyint```) put as its flag (``--keyint``)."""
    return _NAMED_SETTING.sub(lambda match: _flag(match.group(1)), message)


def _fail(message: str, status: int) -> None:
    click.echo(f"nfcodec: error: {message}", err=True)
    sys.exit(status)


def _size_option(value: str | None) -> tuple[int | None, int | None]:
    return (None, None) if value is None else parse_size(value)


@click.group(cls=_Cli, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="nfcodec")
def cli() -> None:
    """Video as neural fields: an I-frame network, then a LoRA update per frame."""


# -- encode -------------------------------------------------------------------


#: On a terminal the status line is redrawn at most this often (seconds), inside a fit too.
REDRAW_S = 0.5
#: Elsewhere (a pipe, a log file) a fit prints a status line this often, besides one per frame.
LOG_S = 2.0
#: An encode expected to take longer than this (seconds) is announced with the ways to shorten it.
LONG_ENCODE_S = 600.0


class _Progress:
    """The encode's status: a line per frame, and within each fit its iteration, PSNR and
    the time left for the frame and the clip. On a terminal one line is redrawn in
    place; elsewhere lines are printed (within a fit every :data:`LOG_S`)."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self.began = time.perf_counter()
        self.total: int | None = None
        self.estimate: EncodeEstimate | None = None
        self.done = {"iframe": 0, "pframe": 0}
        self.iteration_s: dict[str, float] = {}  #: measured seconds an iteration of each kind of fit takes
        #: The fit under way: its frame, kind, and when it reported which iteration first.
        self.fit: tuple[int, str, float, int] | None = None
        self.shown = 0.0

    def started(self, estimate: EncodeEstimate) -> None:
        """Before the first frame: say how long the encode should take, and how to shorten a long one."""
        self.estimate = estimate
        self.total = None if estimate.frames is None else estimate.first + estimate.frames
        if self.quiet:
            return
        each = f"I-frames {_clock(estimate.frame_seconds('iframe'))} each, P-frames {_clock(estimate.frame_seconds('pframe'))}"
        if estimate.seconds is None:
            click.echo(f"nfcodec: estimate: {each} each on this machine", err=True)
            return
        frames = f"{estimate.frames} frame" + ("s" if estimate.frames != 1 else "")
        line = f"nfcodec: estimate: about {_clock(estimate.seconds)} for {frames} ({each} each)"
        if estimate.seconds > LONG_ENCODE_S:
            line += (f"; that is over {LONG_ENCODE_S / 60:.0f} minutes: --size (e.g. --size 640x), a faster preset "
                     "(--preset draft) or --device cuda shorten it")
        click.echo(line, err=True)

    def iteration(self, progress: FitProgress) -> None:
        """After an iteration of a fit: redraw (or print) the status when it is due."""
        now = time.perf_counter()
        if self.fit is None or self.fit[:2] != (progress.frame, progress.kind) or progress.iteration == 1:
            self.fit = (progress.frame, progress.kind, now, progress.iteration)
        frame, kind, first_at, first_iteration = self.fit
        if progress.iteration > first_iteration:  # the pace of the iterations since the fit's first report
            self.iteration_s[kind] = (now - first_at) / (progress.iteration - first_iteration)
        if now - self.shown < (REDRAW_S if self.tty else LOG_S):
            return
        self.shown = now
        pace = self._pace(kind)
        frame_left = None if pace is None else (progress.iterations - progress.iteration) * pace
        after = self._after(frame, kind)
        left = None if frame_left is None or after is None else frame_left + after
        line = (f"{self._bar(frame)}frame {frame + 1}{self._of()} {kind[0].upper()} "
                f"iteration {progress.iteration}/{progress.iterations} fit {progress.psnr:5.2f} dB  "
                f"frame left {_clock(frame_left)}  "
                f"elapsed {_clock(now - self.began)}  left {_clock(left)}")
        self._show(line, final=False)

    def __call__(self, report: FrameReport, total: int | None) -> None:
        """After a frame: its line, with the clip's time left."""
        self.total = total if total is not None else self.total
        self.done[report.kind] = self.done.get(report.kind, 0) + 1
        self.fit = None
        if self.quiet:
            return
        done = report.frame + 1
        elapsed = time.perf_counter() - self.began
        left = self._after(report.frame, None)
        rank = f" r{report.rank:<3}" if report.rank is not None else "     "
        line = (
            f"{self._bar(report.frame + 1)}frame {done}{self._of()} {report.kind[0].upper()}{rank} {report.psnr:5.2f} dB "
            f"{report.bytes:>7} B {report.iterations:>5} iterations  elapsed {_clock(elapsed)}  left {_clock(left)}"
        )
        self.shown = time.perf_counter()
        self._show(line, final=total is not None and done >= total)

    def _after(self, frame: int, kind: str | None) -> float | None:
        """Seconds the frames after ``frame`` should take (None when their count is unknown):
        the estimate's, with each kind's iterations at the pace measured so far."""
        estimate, total = self.estimate, self.total
        if estimate is None or total is None:
            return None
        later = max(total - frame - 1, 0)
        iframes = min(max(estimate.iframes - self.done["iframe"] - (kind == "iframe"), 0), later)
        return (iframes * estimate.frame_seconds("iframe", self.iteration_s.get("iframe"))
                + (later - iframes) * estimate.frame_seconds("pframe", self.iteration_s.get("pframe")))

    def _pace(self, kind: str) -> float | None:
        """Seconds an iteration of a ``kind`` fit takes: as measured so far, else as estimated."""
        if kind in self.iteration_s:
            return self.iteration_s[kind]
        return None if self.estimate is None else self.estimate.iteration_seconds(kind)

    def _of(self) -> str:
        return f"/{self.total}" if self.total else ""

    def _bar(self, done: int) -> str:
        if not self.total:
            return ""
        filled = round(24 * done / self.total)
        return "[" + "#" * filled + "-" * (24 - filled) + "] "

    def _show(self, line: str, final: bool) -> None:
        if self.tty:
            click.echo("\r\x1b[2K" + line, err=True, nl=final)
        else:
            click.echo(line, err=True)

    def finish(self) -> None:
        if self.tty and not self.quiet:
            click.echo("", err=True)


def _clock(seconds: float | None) -> str:
    """``seconds`` as m:ss; ``?`` when unknown."""
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


def _mean(values: list[int]) -> str:
    return f"{sum(values) / len(values):.0f}" if values else "-"


def _print_summary(output: str, summary: EncodeSummary) -> None:
    if summary.already_finished:
        click.echo(f"{output}: already finished ({summary.frames} frames, {summary.total_bytes} bytes); nothing to resume")
        return
    resumed = f" (resumed at frame {summary.resumed_at}; figures for the frames encoded now)" if summary.resumed_at else ""
    encoded = max(summary.frames - summary.resumed_at, 1)
    click.echo(
        f"{output}: {summary.frames} frames, {summary.total_bytes} bytes{resumed} "
        f"({len(summary.iframe_bytes)} I-frames, {_mean(summary.iframe_bytes)} B each; "
        f"{len(summary.pframe_bytes)} P-frames, {_mean(summary.pframe_bytes)} B each"
        + (f"; {len(summary.bframe_bytes)} B-frames, {_mean(summary.bframe_bytes)} B each" if summary.bframe_bytes else "")
        + "); "
        f"PSNR mean {summary.mean_psnr:.2f} dB, min {summary.min_psnr:.2f} dB; "
        f"encoded in {summary.seconds:.1f} s ({summary.seconds / encoded:.2f} s/frame)",
        err=output == "<stdout>",
    )


@cli.command()
@click.argument("source", metavar="CLIP")
@click.option("-o", "--output", help="Stream to write, or - for stdout [default: CLIP with the suffix .nfv; "
              "needed when CLIP is -].")
@click.option("--rank", type=int,
              help=f"Largest LoRA rank of a P-frame, 1 to {MAX_RANK}: a cap. From the preset's rank each P-frame "
                   "climbs x4 at a time to it while the cost (MSE + lambda x bits) falls  [default: "
                   + ", ".join(f"{name} {preset.cap}" for name, preset in PRESETS.items())
                   + "; --rank 1 fits once]")
@click.option("--mode", type=click.Choice(MODES), default=EncodeSettings.mode, show_default=True,
              help="sequential: each P-frame adapts the previous frame; independent: the first frame's network.")
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default=EncodeSettings.preset, show_default=True,
              help="Network size and training schedule: "
              + "; ".join(f"{p.name}: {p.description}" for p in PRESETS.values()) + ".")
@click.option("--size", help="Resize to WxH; W or xH alone keeps the aspect ratio.")
@click.option("--start", default="0", show_default=True, help="First frame: a frame number (12) or seconds (1.5s).")
@click.option("--frames", type=int, help="Encode at most this many frames.")
@click.option("--lambda", "rd_lambda", type=float, default=EncodeSettings.rd_lambda, show_default=True,
              help="Bytes against quality, 0 to 1: every fit minimises MSE + LAMBDA x bits per pixel "
              "(colours in [0, 1]). Larger: smaller streams, lower PSNR; 0: quality only.")
@click.option("--target-psnr", type=float, metavar="DB",
              help="Rate control (1 to 100 dB): per P-frame, the smallest rank (up to --rank) and fewest iterations "
              "reaching DB; a frame no P-frame can bring within 3 dB of it becomes an I-frame.")
@click.option("--jobs", type=int, default=1, show_default=True,
              help="Fit this many independent groups of pictures at once (needs --keyint, or --mode independent); "
              "the stream is the same as with one.")
@click.option("--backend", type=click.Choice(BACKENDS), default="process", show_default=True,
              help="Where --jobs run: local processes, or Ray (pip install 'nfcodec[ray]'; RAY_ADDRESS picks a cluster).")
@click.option("--threads", type=int, help="Run the fits on at most N threads [default: OMP_NUM_THREADS, else every "
              "CPU this process may use]; the stream is the same on any number.")
@click.option("--keyint", type=int, help="Start a new I-frame every N frames [default: only the first].")
@click.option("--bframes", type=int,
              help="B-frames between two P-frames, each on the blend of the two (0: low delay, every frame on the one "
              "before)  [default: " + ", ".join(f"{name} {preset.bframes}" for name, preset in PRESETS.items())
              + "; 0 with --mode independent or --target-psnr]")
@click.option("--b-adapt/--no-b-adapt", "adapt_bframes", default=True, show_default=True,
              help="Try each group's first frames with B-frames and without and keep the cheaper order; "
              "--no-b-adapt: every group has them.")
@click.option("--seed", type=int, default=EncodeSettings.seed, show_default=True,
              help="Random seed (0 to 2^32 - 1). The same seed and settings give the same stream on this machine, "
              "whatever --jobs, --threads or a busy CPU.")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
@click.option("--iframe-iterations", "--iframe-steps", "iframe_iterations", type=int,
              help="Override the preset's I-frame iteration budget (--iframe-steps: the same, its old name).")
@click.option("--pframe-iterations", "--pframe-steps", "pframe_iterations", type=int,
              help="Override the preset's P-frame iteration budget (--pframe-steps: the same, its old name).")
@click.option("--resume", is_flag=True, help="Continue the unfinished encode of OUTPUT (same settings) after its last frame.")
@click.option("-y", "--force", is_flag=True, help="Overwrite OUTPUT if it exists; start over an unfinished encode.")
@click.option("-q", "--quiet", is_flag=True, help="No progress, only the summary.")
def encode(source: str, output: str | None, rank: int | None, mode: str, preset: str, size: str | None, start: str,
           frames: int | None, rd_lambda: float, target_psnr: float | None, jobs: int, backend: str,
           threads: int | None, keyint: int | None, bframes: int | None, adapt_bframes: bool, seed: int, device: str,
           iframe_iterations: int | None, pframe_iterations: int | None, resume: bool, force: bool, quiet: bool) -> None:
    """Encode a video file (anything FFmpeg reads) into an .nfv stream.

    CLIP may be - to read YUV4MPEG2 from stdin, as in
    'ffmpeg -i in.mkv -f yuv4mpegpipe - | nfcodec encode - -o out.nfv'.

    The stream is written to OUTPUT.part, every frame on disk as soon as it is
    encoded, and renamed to OUTPUT when finished. If the encode stops, OUTPUT.part
    plays every finished frame and --resume continues it.
    """
    if source == "-":
        if output is None:
            raise SettingsError("reading the clip from stdin (-) needs -o FILE (or -o - for stdout)")
        if sys.stdin.isatty():
            raise SettingsError("CLIP is - but stdin is a terminal; pipe YUV4MPEG2 in, e.g. ffmpeg -i IN -f yuv4mpegpipe -")
    output = output or os.path.splitext(source)[0] + ".nfv"
    if output == "-":
        if resume:
            raise SettingsError("--resume needs an output file, not stdout")
        if sys.stdout.isatty():
            raise SettingsError("refusing to write a binary stream to a terminal; pipe it or pass -o FILE")
    try:
        settings = EncodeSettings(preset=preset, mode=mode, rank=rank, rd_lambda=rd_lambda, keyint=keyint,
                                  target_psnr=target_psnr, seed=seed, iframe_iterations=iframe_iterations,
                                  pframe_iterations=pframe_iterations, bframes=bframes,
                                  adapt_bframes=adapt_bframes)
    except SettingsError as exc:
        option = _flag(exc.setting) if exc.setting else "an option"
        raise SettingsError(f"invalid value for {option}: {exc}") from None
    progress = _Progress(quiet)
    try:
        try:
            summary = encode_file(
                sys.stdin.buffer if source == "-" else source,
                sys.stdout.buffer if output == "-" else output,
                settings,
                size=_size_option(size),
                start=parse_start(start),
                frames=frames,
                device=device,
                jobs=jobs,
                backend=backend,
                threads=threads,
                overwrite=force,
                resume=resume,
                on_frame=progress,
                on_iteration=None if quiet else progress.iteration,
                on_estimate=None if quiet else progress.started,
            )
        finally:
            progress.finish()
    except KeyboardInterrupt:
        if output == "-":
            _fail("interrupted", 130)
        part = partial_path(output)
        kept = count_frames(part)
        _fail(f"interrupted; {part} keeps {kept} finished frame(s): add --resume to continue" if kept
              else "interrupted; nothing was kept", 130)
    _print_summary("<stdout>" if output == "-" else output, summary)


# -- play ---------------------------------------------------------------------


#: How long ``play --follow`` waits for the stream file to appear.
FOLLOW_WAIT_S = 30.0


@cli.command()
@click.argument("stream_path", metavar="STREAM")
@click.option("-o", "--output", help="Write a video file instead (.mp4, .mkv, ... through PyAV; .y4m, .nut), or - for stdout.")
@click.option("--format", "pipe_format", type=click.Choice(PIPE_FORMATS),
              help="What to write to stdout or OUTPUT: YUV4MPEG2, NUT (lossless RGB with timestamps) or bare rgb24 "
              "[default: y4m on a pipe, else by OUTPUT's suffix].")
@click.option("--size", help="Render at WxH (the field is continuous); W or xH alone keeps the aspect ratio.")
@click.option("--follow", is_flag=True, help="Play a stream that is still being encoded, frame by frame as frames land.")
@click.option("--strict", is_flag=True, help="Stop at the first damaged frame instead of showing the last good one.")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
@click.option("-y", "--force", is_flag=True, help="Overwrite OUTPUT if it exists.")
def play(stream_path: str, output: str | None, pipe_format: str | None, size: str | None, follow: bool, strict: bool,
         device: str, force: bool) -> None:
    """Play a stream: a window, a pipe (| ffplay -, | ffmpeg -i -) or a video file (-o).

    STREAM may be - to read the stream from stdin. Damaged frames are reported
    and replaced by the last good frame, unless --strict. Video files mark the
    stream's I-frames as key frames.
    """
    to_stdout = output == "-" or (output is None and (pipe_format is not None or not sys.stdout.isatty()))
    if to_stdout and sys.stdout.isatty():
        raise SettingsError("refusing to write video to a terminal; pipe it (| ffplay -) or pass -o FILE")
    if output not in (None, "-") and os.path.exists(output) and not force:
        raise OutputExistsError(f"{output}: already exists (pass --force to overwrite it)")
    if stream_path == "-" and follow:
        raise SettingsError("--follow reads a file; a pipe on stdin is already read as it arrives")
    source: Any = sys.stdin.buffer if stream_path == "-" else stream_path
    with open_stream(source, device=device, follow=follow, wait=FOLLOW_WAIT_S if follow else 0.0) as stream:
        if not stream.has_frame(0):
            raise StreamError(f"{stream.name}: holds no complete frame to play")
        render = fit_size((stream.width, stream.height), _size_option(size))
        damaged: list[int] = []

        def report(k: int, error: CorruptRecordError) -> None:
            if k in stream.damaged:  # its own record is bad; frames built on it are only counted
                click.echo(f"nfcodec: warning: {error}", err=True)
            damaged.append(k)

        frames = stream.frames(render, conceal=not strict, on_damage=report)
        if to_stdout:
            _play_to_pipe(frames, stream, pipe_format or "y4m", render)
        elif output is not None:
            count = _write_file(output, frames, stream, pipe_format)
            click.echo(f"{output}: wrote {count} frames at {render[0]}x{render[1]}, {float(stream.fps):g} fps", err=True)
        else:
            _play_on_terminal(frames, stream, stream_path)
    if damaged:
        click.echo(
            f"nfcodec: warning: {len(damaged)} frame(s) could not be decoded ({_ranges(damaged)}); "
            "each was shown as the last good frame (--strict stops instead)",
            err=True,
        )


def _write_file(output: str, frames: Any, stream: Stream, pipe_format: str | None) -> int:
    """Write ``frames`` to the file ``output`` in ``pipe_format``, else as its suffix says."""
    suffix = os.path.splitext(output)[1].lower().lstrip(".")
    chosen = pipe_format or {"y4m": "y4m", "nut": "nut"}.get(suffix)
    if chosen in (None, "nut"):
        return write_video(output, frames, stream.fps, keyframe=stream.is_keyframe, container_format=chosen)
    with open(output, "wb") as out:
        return write_y4m(out, frames, stream.fps) if chosen == "y4m" else write_raw(out, frames)


def _ranges(frames: list[int]) -> str:
    """``[3, 4, 5, 9]`` as ``"3-5, 9"``."""
    spans: list[list[int]] = []
    for k in frames:
        if spans and spans[-1][1] == k - 1:
            spans[-1][1] = k
        else:
            spans.append([k, k])
    return ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in spans)


def _play_to_pipe(frames: Any, stream: Stream, pipe_format: str, size: tuple[int, int]) -> None:
    """Write ``frames`` to stdout as ``pipe_format``; a reader that quits ends playback quietly."""
    out = sys.stdout.buffer
    try:
        if pipe_format == "y4m":
            write_y4m(out, frames, stream.fps)
        elif pipe_format == "nut":
            write_video(out, frames, stream.fps, container_format="nut")
        else:
            fps = stream.fps
            click.echo(f"nfcodec: rawvideo rgb24 {size[0]}x{size[1]} at {fps.numerator}/{fps.denominator} fps "
                       f"(ffmpeg -f rawvideo -pix_fmt rgb24 -s {size[0]}x{size[1]} -r {fps.numerator}/{fps.denominator} -i -)",
                       err=True)
            write_raw(out, frames)
    except BrokenPipeError:  # the player quit: that is the end of playback, not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def _play_on_terminal(frames: Any, stream: Stream, stream_path: str) -> None:
    reason = window_unavailable()
    if reason is None:
        show_in_window(frames, stream.fps, os.path.basename(stream_path))
        return
    began = time.perf_counter()
    count = sum(1 for _ in frames)
    seconds = time.perf_counter() - began
    click.echo(
        f"nfcodec: no window to play in: {reason}. Decoded all {count} frames instead "
        f"({seconds:.2f} s, {count / max(seconds, 1e-9):.0f} fps) and showed nothing. To watch: "
        f"'nfcodec play {stream_path} | ffplay -', or write a file with '-o out.mp4'.",
        err=True,
    )


# -- info -----------------------------------------------------------------------


@cli.command()
@click.argument("stream_path", metavar="STREAM")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object, for scripts.")
@click.option("--check", is_flag=True, help="Also read and verify every frame record, to list damaged frames.")
def info(stream_path: str, as_json: bool, check: bool) -> None:
    """Describe a stream: header, frames, bytes per record kind, bitrate."""
    with open_stream(stream_path, device="cpu") as stream:
        if check:
            stream.check()
        facts = stream.describe()
        inputs = kind_of(stream.header.architecture).inputs()
    if as_json:
        click.echo(json.dumps(facts, indent=2))
        return
    arch = facts["architecture"]
    click.echo(f"{facts['file']}: nfcodec stream, format version {facts['format_version']} ({facts['encoder']})")
    click.echo(f"  video      {facts['width']}x{facts['height']}, {facts['fps']} fps, {facts['frames']} frames, "
               f"{facts['duration_s']:.2f} s")
    coding = facts["coding"]
    stored = coding if isinstance(coding, str) else \
        f"I-frames {coding['iframe']}, P-frames {coding['pframe']}, {coding['codec'] or 'uncompressed'}"
    click.echo(f"  coding     {facts['mode']}, rank {facts['rank']}, {stored}")
    click.echo(f"  field      {inputs}, {arch['hidden_layers']} x {arch['hidden_width']} ReLU, "
               f"{arch['parameters']} parameters")
    for kind, stats in facts["records"].items():
        each = stats["bytes"] / stats["count"]
        click.echo(f"  {kind:<10} {stats['count']} records, {stats['bytes']} bytes ({each:.0f} B each)")
        if "payload" in stats:
            split = ", ".join(f"{part} {stats[part]}" for part in ("framing", "metadata", "scales", "payload"))
            click.echo(f"  {'':<10} bytes of {split}")
    click.echo(f"  overhead   {facts['overhead_bytes']} bytes (preamble, header, index, footer)")
    click.echo(f"  total      {facts['bytes']} bytes, {facts['bitrate_bps'] / 1000:.1f} kbit/s, "
               f"{facts['bits_per_pixel']} bit/pixel")
    click.echo(f"  keyframes  {_ranges(facts['keyframes'])}")
    if facts["damaged_frames"]:
        click.echo(f"  damaged    frames {_ranges(facts['damaged_frames'])} (and the frames built on them)")
    elif check:
        click.echo("  checked    every frame record is intact")
    if facts["note"]:
        click.echo(f"  note       {facts['note']}")
    elif not facts["complete"]:
        click.echo("  note       no index: the stream is unfinished (still being written, or its encoder stopped)")


@cli.command()
@click.argument("streams", metavar="STREAM...", nargs=-1, required=True)
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", type=click.IntRange(0, 65535), default=8000, show_default=True,
              help="Port to listen on; 0 picks a free one.")
def serve(streams: tuple[str, ...], host: str, port: int) -> None:
    """Serve streams and the browser player over HTTP, with range requests, until interrupted.

    A stream still being encoded (only its NAME.part exists) plays as it grows."""
    from .web import make_server, player_url, stream_name

    try:
        server = make_server(streams, host, port)
    except OSError as exc:
        raise click.ClickException(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    url = player_url(server)
    click.echo(f"serving {len(streams)} stream{'s' if len(streams) > 1 else ''} at {url}", err=True)
    click.echo(url if len(streams) > 1 else f"{url}?src=streams/{stream_name(streams[0])}")
    sys.stdout.flush()
    with server:
        server.serve_forever()


@cli.command("export-web")
@click.argument("streams", metavar="STREAM...", nargs=-1, required=True)
@click.argument("directory", metavar="DIR")
@click.option("-y", "--force", is_flag=True, help="Write into DIR even if it is not empty.")
def export_web(streams: tuple[str, ...], directory: str, force: bool) -> None:
    """Write the browser player and the streams into DIR, for any static web server (nginx, S3, GitHub Pages)."""
    from .web import export_web as export

    written = export(streams, directory, overwrite=force)
    click.echo(f"wrote the player and {len(written)} stream{'s' if len(written) > 1 else ''} to {directory}; "
               f"serve it and open index.html")


cli.add_command(bench)


def main() -> None:
    """Console-script entry point."""
    cli()
