"""The settings of an encode: one frozen, validated value that every stage takes whole.

:class:`EncodeSettings` holds everything that decides a stream's bytes besides
the frames themselves (the preset, mode, rank, rate-distortion weight, groups
of pictures, rate control, seed and iteration budgets). It is checked once, when it is made,
and it is written to the stream header and read back from it
(:meth:`EncodeSettings.to_header`, :meth:`EncodeSettings.from_header`), so a
resumed encode can compare what it is asked for with what the stream holds.
Runtime knobs that do not change the bytes (device, jobs, backend) are not
settings: they are passed beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, cast

from ..errors import SettingsError
from ..format import MAX_BFRAME_DISTANCE, Header, LatentArchitecture
from ..format.records import MAX_RANK, MODES
from ..version import __version__
from .presets import DEFAULT_RD_LAMBDA, PRESETS, Preset, with_iterations

#: Seeds are 32-bit: each frame's generator is seeded with ``seed * 1_000_003 + frame``.
MAX_SEED = (1 << 32) - 1
#: The header ``settings`` keys that describe the clip an encode read, not how it coded it.
CLIP_KEYS = ("source", "start", "frames")


@dataclass(frozen=True)
class EncodeSettings:
    """How frames are coded: the same settings and frames give the same stream.

    ``preset`` names a :data:`PRESETS` entry (network and schedules);
    ``iframe_iterations`` / ``pframe_iterations`` replace its iteration budgets (None: the
    preset's; a budget equal to the preset's is no change and is stored as
    None). ``mode`` picks each P-frame's reference, ``rank`` is the largest
    LoRA rank (None: the preset's largest), ``rd_lambda`` the weight of bits against distortion in every
    fit (larger: fewer bytes, lower quality), ``keyint`` N starts a
    group of pictures every N frames (None: only frame 0), ``target_psnr``
    turns on rate control, and ``seed`` makes the fits' random draws. ``bframes`` N codes N
    B-frames between two P-frames (None: the preset's, where it has any; 0: low delay, every frame
    on the one before); B-frames need a sequential encode without rate control. Each group tries
    its first frames with B-frames and without and keeps the cheaper order, unless ``adapt_bframes``
    is False: then every group has them.
    """

    preset: str = "default"
    mode: str = "sequential"
    rank: int | None = None
    rd_lambda: float = DEFAULT_RD_LAMBDA
    keyint: int | None = None
    target_psnr: float | None = None
    seed: int = 0
    iframe_iterations: int | None = None
    pframe_iterations: int | None = None
    bframes: int | None = None
    adapt_bframes: bool = True

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise SettingsError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}", "preset")
        if self.mode not in MODES:
            raise SettingsError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}", "mode")
        if self.rank is None:
            object.__setattr__(self, "rank", PRESETS[self.preset].cap)
        _check_int("rank", self.rank, 1, MAX_RANK)
        rd_lambda = self.rd_lambda
        if (isinstance(rd_lambda, bool) or not isinstance(rd_lambda, (int, float))
                or not (math.isfinite(rd_lambda) and 0 <= rd_lambda <= 1)):
            raise SettingsError(f"rd_lambda must be a number in [0, 1], got {rd_lambda!r}", "rd_lambda")
        object.__setattr__(self, "rd_lambda", float(rd_lambda))
        if self.keyint is not None:
            _check_int("keyint", self.keyint, 1, None)
        if self.target_psnr is not None:
            target = self.target_psnr
            if isinstance(target, bool) or not isinstance(target, (int, float)) or not 1 <= target <= 100:
                raise SettingsError(f"target_psnr must be a number of dB in [1, 100], got {target!r}", "target_psnr")
            object.__setattr__(self, "target_psnr", float(target))
        _check_int("seed", self.seed, 0, MAX_SEED)
        if not isinstance(self.adapt_bframes, bool):
            raise SettingsError(f"adapt_bframes must be True or False, got {self.adapt_bframes!r}", "adapt_bframes")
        preset = PRESETS[self.preset]
        for name, default in (("iframe_iterations", preset.iframe.max_iterations),
                              ("pframe_iterations", preset.pframe.max_iterations)):
            iterations = getattr(self, name)
            if iterations is not None:
                _check_int(name, iterations, 1, None)
                if iterations == default:
                    object.__setattr__(self, name, None)
        self._resolve_bframes(preset)

    def _resolve_bframes(self, preset: Preset) -> None:
        """Refuse a number of B-frames that the rest forbids: B-frames need a field with motion, the
        sequential mode and no rate control (:attr:`bframe_count` gives the number). The number these
        settings take without one is stored as None, as the iteration budgets are."""
        if self.bframes is None:
            return
        _check_int("bframes", self.bframes, 0, MAX_BFRAME_DISTANCE - 1)
        bframes = self.bframes
        object.__setattr__(self, "bframes", None)
        if bframes == self.bframe_count:
            return
        object.__setattr__(self, "bframes", bframes)
        if not self.bframes:
            return
        if not _moves(preset.architecture):
            raise SettingsError(f"`bframes` needs a field with motion (the default preset), not preset {self.preset!r}",
                                "bframes")
        if self.mode != "sequential" or self.target_psnr is not None:
            raise SettingsError("`bframes` needs the sequential mode without rate control (`target_psnr`); "
                                "set `bframes` 0", "bframes")

    @property
    def bframe_count(self) -> int:
        """The B-frames between two P-frames: ``bframes``, or where None the preset's where B-frames can be
        (a sequential encode without rate control), else none."""
        if self.bframes is not None:
            return self.bframes
        return PRESETS[self.preset].bframes if self.mode == "sequential" and self.target_psnr is None else 0

    @property
    def fits(self) -> Preset:
        """The preset with its iteration budgets as these settings ask."""
        return with_iterations(PRESETS[self.preset], self.iframe_iterations, self.pframe_iterations)

    def starts_group(self, frame: int) -> bool:
        """Whether ``frame`` is an I-frame by the group rule (:func:`starts_group`)."""
        return starts_group(frame, self.keyint)

    def to_header(self, width: int, height: int, fps: tuple[int, int], clip: dict[str, Any] | None = None) -> Header:
        """The header of a stream these settings encode at ``width`` x ``height``.

        Mode and rank have header fields of their own; the rest goes to
        ``settings`` (SPEC.md, "Header record"), together with ``clip``: what
        was read to make the stream (:data:`CLIP_KEYS`).
        """
        fits = self.fits
        return Header(
            width=width,
            height=height,
            fps=fps,
            mode=self.mode,
            rank=cast(int, self.rank),  # __post_init__ resolved None to the preset's
            architecture=fits.architecture_at(width, height),
            steps=fits.step_codes(width, height),
            encoder=f"nfcodec {__version__}",
            settings={
                "preset": self.preset,
                "lambda": self.rd_lambda,
                "iframe_steps": fits.iframe.max_iterations,
                "pframe_steps": fits.pframe.max_iterations,
                "seed": self.seed,
                "keyint": self.keyint or 0,
                "target_psnr": self.target_psnr,
                **({"bframes": self.bframe_count} if _moves(fits.architecture) else {}),  # version 13
                **({} if self.adapt_bframes else {"adapt_bframes": False}),
                **(clip or {}),
            },
        )

    @classmethod
    def from_header(cls, header: Header, where: str = "stream") -> EncodeSettings:
        """The settings a stream records in ``header``, as :meth:`to_header` wrote them."""
        recorded = header.settings
        missing = [key for key in ("preset", "lambda", "seed", "keyint", "iframe_steps", "pframe_steps")
                   if key not in recorded]
        preset = PRESETS.get(str(recorded.get("preset")))
        if (missing or header.version < 5 or preset is None or preset.architecture != header.architecture
                or header.steps != preset.step_codes(header.width, header.height)):
            lacks = (f"settings {', '.join(missing)}" if missing else "version 5 to 7 coding" if header.version < 5
                     else f"the field and steps of preset {recorded['preset']!r} as this version defines them")
            raise SettingsError(f"{where}: was not written by this nfcodec encoder (its header lacks {lacks})")
        return cls(
            preset=recorded["preset"],
            mode=header.mode,
            rank=header.rank,
            rd_lambda=recorded["lambda"],
            keyint=recorded["keyint"] or None,
            target_psnr=recorded.get("target_psnr"),
            seed=recorded["seed"],
            iframe_iterations=recorded["iframe_steps"],
            pframe_iterations=recorded["pframe_steps"],
            bframes=recorded.get("bframes", 0),
            adapt_bframes=recorded.get("adapt_bframes", True),
        )

    def differences(self, other: EncodeSettings) -> list[str]:
        """What ``other`` sets differently, in words (empty when they are equal)."""
        return [
            f"{f.name} is {getattr(self, f.name)!r}, asked for {getattr(other, f.name)!r}"
            for f in fields(self)
            if getattr(self, f.name) != getattr(other, f.name)
        ]


def starts_group(frame: int, keyint: int | None) -> bool:
    """Whether ``frame`` is an I-frame by the group rule: the first frame and, with a
    keyframe interval ``keyint`` N, every N-th frame (rate control may add more)."""
    return frame == 0 or keyint is not None and frame % keyint == 0


def _moves(architecture: Any) -> bool:
    """Whether a field of ``architecture`` has motion, and so streams that may hold B-frames (version 13)."""
    return isinstance(architecture, LatentArchitecture) and bool(architecture.motion_block)


def _check_int(name: str, value: Any, low: int, high: int | None) -> None:
    """Refuse ``value`` unless it is an integer in [low, high] (no upper bound when None)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        bounds = f"[{low}, {high}]" if high is not None else f"at least {low}"
        raise SettingsError(f"{name} must be an integer {'in ' if high is not None else ''}{bounds}, got {value!r}", name)
