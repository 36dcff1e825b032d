"""Low-rank updates of a field's parameter matrices (paper, section 4), named as peft names them.

Every matrix i (a linear layer's (out, in + 1) weight whose last column is the
bias, or a latent grid) carries factors ``lora_A[i]`` (r_i x columns) and
``lora_B[i]`` (rows x r_i); its update is ``delta_weight(i) = lora_B[i] @ lora_A[i] / r_i``.
r_i is the stream's rank, or less for a matrix narrower than it (the latent field's
coarse grids). A ``residual``, where given, is a dense update of matrix 0 (the latent field's
finest grid, in a version 12 P-frame) added after its factors'. Nothing here depends on which
field the matrices belong to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import NonFiniteWeightsError


@dataclass
class LoRA:
    """The LoRA factors of one frame, one pair per matrix, of rank ``rank`` (or each
    matrix's smaller side, where that is less)."""

    lora_A: list[torch.Tensor]
    lora_B: list[torch.Tensor]
    rank: int
    #: A dense update of matrix 0, of its shape, added after its factors' (None: none).
    residual: torch.Tensor | None = None

    def delta_weight(self, layer: int) -> torch.Tensor:
        """ΔW of matrix ``layer``: (B @ A) / r, r its factors' rank, in the order SPEC.md
        fixes for exact decoding (zero for rank 0, a frame that repeats its reference), plus
        the residual for matrix 0."""
        return self._with_residual(layer, self.low_rank(layer), None)

    def low_rank(self, layer: int) -> torch.Tensor:
        """The factors' part of :meth:`delta_weight`: (B @ A) / r, without the residual."""
        return self._over_rank(self.lora_B[layer] @ self.lora_A[layer], layer)

    def delta_rows(self, layer: int, rows: torch.Tensor) -> torch.Tensor:
        """Rows ``rows`` of :meth:`delta_weight`: those rows of B times A, over r (and of the
        residual), for a fit that reads only some rows of a matrix (a batch's rows of a latent grid)."""
        product = self._over_rank(torch.index_select(self.lora_B[layer], 0, rows) @ self.lora_A[layer], layer)
        return self._with_residual(layer, product, rows)

    def _with_residual(self, layer: int, update: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        """``update`` of matrix ``layer`` (its ``rows``, when given) plus the residual, for matrix 0."""
        if layer != 0 or self.residual is None:
            return update
        return update + (self.residual if rows is None else torch.index_select(self.residual, 0, rows))

    def _over_rank(self, product: torch.Tensor, layer: int) -> torch.Tensor:
        """``product`` of matrix ``layer``'s factors divided by their rank r."""
        r = self.lora_A[layer].shape[0]
        if r <= 1:  # rank 0 or 1: dividing by r = 1 changes nothing
            return product
        # r as a tensor on the product's device: CUDA would multiply by 1/r for a Python number
        return product / product.new_tensor(float(r))

    def added_to(self, layer: int, weight: torch.Tensor) -> torch.Tensor:
        """``weight`` + ΔW of matrix ``layer``: at rank 1 in one step, ``addcmul``, as B @ A of a
        column by a row is their elementwise products. That step may round once where adding
        :meth:`delta_weight` rounds twice (SPEC.md, section 4); where each product is exact in
        binary32, as a stream's quantised factors make it, the two give the same bits. The residual
        of matrix 0 is added to the sum after."""
        a, b = self.lora_A[layer], self.lora_B[layer]
        updated = torch.addcmul(weight, b, a) if a.shape[0] == 1 else weight + self.low_rank(layer)
        return self._with_residual(layer, updated, None)

    def parameters(self) -> list[torch.Tensor]:
        """All factor tensors, for an optimizer."""
        return [*self.lora_A, *self.lora_B]


def init_lora(weights: list[torch.Tensor], rank: int, generator: torch.Generator,
              ranks: list[int] | None = None, scale: float = 1.0) -> LoRA:
    """Fresh factors for ``weights``, of rank ``ranks[i]`` for matrix i (default: ``rank``
    for all): A ~ N(0, scale^2/d_in), d_in the columns less one (a layer's inputs), B = 0,
    so ΔW starts at 0. (Under a rate term a smaller A costs fewer bits to start from.)

    Drawn on the CPU from ``generator`` so an encode is reproducible on any device.
    """
    lora_A, lora_B = [], []
    for i, w in enumerate(weights):
        out_features, in_features = w.shape
        r = rank if ranks is None else ranks[i]
        a = torch.randn(r, in_features, generator=generator) * (scale / math.sqrt(max(in_features - 1, 1)))
        lora_A.append(a.to(w.device).requires_grad_())
        lora_B.append(torch.zeros(out_features, r, device=w.device, requires_grad=True))
    return LoRA(lora_A, lora_B, rank)


def adapted_mlp(weights: list[torch.Tensor], lora: LoRA, features: torch.Tensor) -> torch.Tensor:
    """The MLP with ``lora`` applied, without forming W + ΔW (for training).

    Each layer computes W x^T + (B (A x^T)) / r (a channel per row, as :func:`mlp`), so the backward pass
    needs only rank-r products for the factors' gradients and none for the
    frozen W: about a third less work per step than through merged weights.
    """
    x = features.t()
    last = len(weights) - 1
    for i, w in enumerate(weights):
        a, b = lora.lora_A[i], lora.lora_B[i]
        low = torch.addmm(a[:, -1:], a[:, :-1], x)
        x = torch.addmm(torch.addmm(w[:, -1:], w[:, :-1], x), b / a.shape[0], low)
        if i < last:
            x = torch.relu_(x)
    return x.t()


def merge(weights: list[torch.Tensor], lora: LoRA, where: str = "update") -> list[torch.Tensor]:
    """Fold ``lora`` into ``weights`` for good; refuse a result that is not finite."""
    with torch.no_grad():
        merged = [lora.added_to(i, w) for i, w in enumerate(weights)]
        if bool(torch.isfinite(torch.cat([w.reshape(-1) for w in merged])).all()):  # one check for all: the usual case
            return merged
    bad = next(i for i, w in enumerate(merged) if not bool(torch.isfinite(w).all()))
    raise NonFiniteWeightsError(f"{where}: merging layer {bad} gives non-finite weights")


def factorize(delta: torch.Tensor, rank: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Factors (A, B) of the best rank-``rank`` approximation of ``delta`` (truncated
    SVD), with balanced scales A = √S·Vᵀ, B = U·√S·r, so that (B @ A) / r keeps the
    top ``rank`` singular directions; zero directions pad a matrix narrower than the rank."""
    with torch.no_grad():
        u, s, vh = torch.linalg.svd(delta, full_matrices=False)
        root = s[:rank].sqrt()
        a, b = root[:, None] * vh[:rank], u[:, :rank] * root * rank
        missing = rank - len(root)
        if missing:
            a = torch.cat([a, a.new_zeros(missing, a.shape[1])])
            b = torch.cat([b, b.new_zeros(b.shape[0], missing)], dim=1)
    return a, b


def truncate(lora: LoRA, rank: int, ranks: list[int] | None = None) -> LoRA:
    """``lora`` cut to rank ``rank`` (matrix i to ``ranks[i]``, when given), by :func:`factorize`."""
    factors = [factorize(lora.low_rank(i), rank if ranks is None else ranks[i]) for i in range(len(lora.lora_A))]
    return LoRA([a for a, _ in factors], [b for _, b in factors], rank, lora.residual)
