"""The neural field's shape, as the header's ``architecture`` map gives it (SPEC.md, section 3):
the frequency-encoded MLP or the latent-grid field, the shapes of their matrices and factors."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from .checks import defined, expect, integer
from .versions import Features

MAX_DIMENSION = 1 << 15
MAX_LAYERS = 64
MAX_WIDTH = 1 << 14
MAX_FREQUENCIES = 32
MAX_LEVELS = 16
#: The only field SPEC.md defines maps (x, y) to (R, G, B).
IN_FEATURES = 2
OUT_FEATURES = 3


@dataclass(frozen=True)
class Architecture:
    """The neural field's shape: frequency encoding with ``frequencies`` octaves
    per input coordinate, then ``hidden_layers`` ReLU layers of ``hidden_width``
    units and a linear output layer."""

    #: The header map's ``encoding`` name of this field.
    encoding: ClassVar[str] = "frequency"
    frequencies: int
    hidden_width: int
    hidden_layers: int
    in_features: int = 2
    out_features: int = 3

    @property
    def encoded_features(self) -> int:
        """Width of the frequency encoding: a sine and a cosine per octave and coordinate."""
        return 2 * self.in_features * self.frequencies

    def layer_shapes(self) -> list[tuple[int, int]]:
        """Shape (out, in + 1) of each linear layer's weight, bias as the last column."""
        dims = [self.encoded_features] + [self.hidden_width] * self.hidden_layers + [self.out_features]
        return [(dims[i + 1], dims[i] + 1) for i in range(len(dims) - 1)]

    def parameter_count(self) -> int:
        """Number of weights and biases in the network."""
        return sum(o * i for o, i in self.layer_shapes())

    def to_body(self) -> dict[str, Any]:
        return {
            "encoding": self.encoding,
            "activation": "relu",
            "frequencies": self.frequencies,
            "hidden_width": self.hidden_width,
            "hidden_layers": self.hidden_layers,
            "in_features": self.in_features,
            "out_features": self.out_features,
        }

    @classmethod
    def from_body(cls, obj: Any, where: str) -> Architecture:
        """Validate an architecture map. Only the field SPEC.md defines, (x, y) to
        RGB, is accepted: another ``in_features`` or ``out_features`` would open
        and then fail deep inside rendering, so it is refused here, at open."""
        expect(isinstance(obj, dict), where, "an architecture map")
        expect(obj.get("encoding") == "frequency", where, "encoding 'frequency'")
        expect(obj.get("activation") == "relu", where, "activation 'relu'")
        return cls(
            frequencies=integer(obj, "frequencies", where, 1, MAX_FREQUENCIES),
            hidden_width=integer(obj, "hidden_width", where, 1, MAX_WIDTH),
            hidden_layers=integer(obj, "hidden_layers", where, 0, MAX_LAYERS),
            in_features=defined(obj, "in_features", IN_FEATURES, "(x, y) coordinates", where),
            out_features=defined(obj, "out_features", OUT_FEATURES, "RGB values", where),
        )

    def grid_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The field's latent grids: none (its input is the frequency encoding)."""
        return []

    def motion_shape(self, width: int, height: int) -> None:
        """The field's motion grid: none (only the latent field's P-frames move)."""
        return None

    def matrix_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The field's parameter matrices, as an I-frame stores them: its layers (any frame size)."""
        return self.layer_shapes()

    def factor_shapes(self, rank: int, width: int, height: int) -> list[tuple[int, int]]:
        """A P-frame's factor shapes at ``rank``: A (rank, in + 1) of every layer, then B (out, rank)."""
        shapes = self.layer_shapes()
        return [(rank, i) for _, i in shapes] + [(o, rank) for o, _ in shapes]


@dataclass(frozen=True)
class LatentArchitecture:
    """The latent-grid field (format version 4): ``levels`` grids of one latent each,
    level l of ceil(H / 2^l) x ceil(W / 2^l) values for an H x W stream, upsampled
    bicubically to the query point, then a ReLU MLP of ``hidden_layers`` layers of
    ``hidden_width`` units from the ``levels`` latents to RGB (SPEC.md, section 3).

    From version 6, ``motion_block`` B > 0 gives every P-frame a motion grid: one
    displacement (dy, dx) per B x B pixels, by which it warps its reference's
    grids before their update (SPEC.md, section 4.1); 0 is no motion."""

    #: The header map's ``encoding`` name of this field.
    encoding: ClassVar[str] = "latent"
    levels: int
    hidden_width: int
    hidden_layers: int
    motion_block: int = 0

    def motion_shape(self, width: int, height: int) -> tuple[int, int] | None:
        """(rows, columns) of a P-frame's motion grid, its dy rows above its dx rows:
        (2 ceil(H / B), ceil(W / B)); None without motion."""
        if not self.motion_block:
            return None
        return 2 * -(-height // self.motion_block), -(-width // self.motion_block)

    def grid_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """(rows, columns) of each level's grid for a ``width`` x ``height`` stream, finest first."""
        return [(-(-height // (1 << level)), -(-width // (1 << level))) for level in range(self.levels)]

    def layer_shapes(self) -> list[tuple[int, int]]:
        """Shape (out, in + 1) of each linear layer's weight, bias as the last column."""
        dims = [self.levels] + [self.hidden_width] * self.hidden_layers + [OUT_FEATURES]
        return [(dims[i + 1], dims[i] + 1) for i in range(len(dims) - 1)]

    def matrix_shapes(self, width: int, height: int) -> list[tuple[int, int]]:
        """The field's parameter matrices, as an I-frame stores them: every grid, then every layer."""
        return self.grid_shapes(width, height) + self.layer_shapes()

    def factor_shapes(self, rank: int, width: int, height: int) -> list[tuple[int, int]]:
        """A P-frame's factor shapes at ``rank``: A (r, columns) of every matrix, then B (rows, r),
        where a matrix's own rank r is ``rank`` capped at its smaller side."""
        shapes = self.matrix_shapes(width, height)
        ranks = [min(rank, rows, columns) for rows, columns in shapes]
        return [(r, c) for r, (_, c) in zip(ranks, shapes)] + [(rows, r) for r, (rows, _) in zip(ranks, shapes)]

    def to_body(self) -> dict[str, Any]:
        return {
            "encoding": self.encoding,
            "activation": "relu",
            "levels": self.levels,
            "hidden_width": self.hidden_width,
            "hidden_layers": self.hidden_layers,
            "in_features": IN_FEATURES,
            "out_features": OUT_FEATURES,
            **({"motion_block": self.motion_block} if self.motion_block else {}),
        }

    @classmethod
    def from_body(cls, obj: dict, where: str, row: Features) -> LatentArchitecture:
        """Validate a latent architecture map of a version whose ``row`` has the latent field;
        ``motion_block`` only where the row has motion."""
        expect(obj.get("activation") == "relu", where, "activation 'relu'")
        defined(obj, "in_features", IN_FEATURES, "(x, y) coordinates", where)
        defined(obj, "out_features", OUT_FEATURES, "RGB values", where)
        motion_block = 0
        if "motion_block" in obj:
            expect(row.motion, where, f"no 'motion_block' in a version {row.version} header (motion came in version 6)")
            motion_block = integer(obj, "motion_block", where, 1, MAX_DIMENSION)
        return cls(
            levels=integer(obj, "levels", where, 1, MAX_LEVELS),
            hidden_width=integer(obj, "hidden_width", where, 1, MAX_WIDTH),
            hidden_layers=integer(obj, "hidden_layers", where, 0, MAX_LAYERS),
            motion_block=motion_block,
        )


#: The fields a stream may hold: the frequency-encoded MLP, or (version 4) latent grids.
FieldArchitecture = Architecture | LatentArchitecture


def architecture_from_body(obj: Any, where: str, row: Features) -> FieldArchitecture:
    """The header's architecture map: ``encoding`` 'frequency', or 'latent' where the version's ``row`` has it."""
    expect(isinstance(obj, dict), where, "an architecture map")
    if obj.get("encoding") == "latent" and row.latent:
        return LatentArchitecture.from_body(obj, where, row)
    expect(obj.get("encoding") == "frequency", where,
           "encoding 'frequency'" + (" or 'latent'" if row.latent else f" (version {row.version} has no other)"))
    return Architecture.from_body(obj, where)


def parameter_count(architecture: FieldArchitecture, width: int, height: int) -> int:
    """Values of a ``width`` x ``height`` stream's field: what its I-frames store."""
    return sum(rows * columns for rows, columns in architecture.matrix_shapes(width, height))
