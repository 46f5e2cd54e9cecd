"""The encoder block and its parts: quadric (anchor) embedding, FFN, refine layer.

One block, with residual connections and LayerNorm after each sub-layer::

    e = QuadricEmbedding(sq)                         # attributes -> D
    x = LN(x + DeformableCrossAttention(sq, x, e))   # images
    x = LN(x + FFN(x))
    x = LN(x + SparseConv3d(means, x))               # neighbouring primitives
    x = LN(x + FFN(x))
    sq = Refine(x + e)                               # new superquadrics

The refine layer moves each mean by a bounded residual (``tanh`` times ``position_bound``
metres per axis, the result clamped into the grid) and re-predicts the other attributes as
raw parameters through :func:`quadtk.core.activate` (the Gaussian variant pins eps1 = eps2 = 1);
with ``refine.residual`` it adds its outputs to the incoming superquadric's raw parameters
instead, from a zero-initialised output layer.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ..core.grid import GridSpec, grid_bounds
from ..core.superquadrics import ParamRanges, RawParams, Superquadrics, activate, deactivate
from ..core.views import Views
from .attention import DeformableCrossAttention
from .config import ModelConfig
from .sparse_conv import SparseConv3d

RAW_WIDTH = 3 + 3 + 4 + 2 + 1  # mean residual, scales, quaternion, eps, opacity (+ classes)
_QUAT_BIAS = (1.0, 0.0, 0.0, 0.0)  # the refine layer's quaternion output starts near identity


def attribute_vector(sq: Superquadrics, grid: GridSpec) -> torch.Tensor:
    """``(B, P, 3 + 3 + 4 + 3 + C)``: normalised means, log-scales, sign-fixed quaternions
    (``w >= 0``), eps1, eps2, opacity and class probabilities — what the embedding sees."""
    lo, hi = grid_bounds(grid, sq.means)
    q = torch.where(sq.quats[..., :1] < 0, -sq.quats, sq.quats)
    return torch.cat([(sq.means - lo) / (hi - lo), torch.log(sq.scales), q, sq.eps1[..., None], sq.eps2[..., None],
                      sq.opacity[..., None], sq.semantics], dim=-1)


class QuadricEmbedding(nn.Module):
    """Embed a primitive's attributes (:func:`attribute_vector`) into D channels (2-layer MLP)."""

    def __init__(self, num_classes: int, dim: int, grid: GridSpec):
        super().__init__()
        self.grid = grid
        self.mlp = nn.Sequential(nn.Linear(13 + num_classes, dim), nn.ReLU(inplace=True), nn.LayerNorm(dim),
                                 nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.LayerNorm(dim))

    def forward(self, sq: Superquadrics) -> torch.Tensor:
        return self.mlp(attribute_vector(sq, self.grid))


class FFN(nn.Module):
    """``D -> hidden -> D`` with ReLU (the residual and LayerNorm are the block's)."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Refine(nn.Module):
    """New superquadrics from features: bounded mean residual, other attributes re-predicted.

    Args:
        dim: feature width; num_classes: semantic channels; grid, ranges: where means and
        attributes live; position_bound: metres per axis per block; gaussian: pin eps to 1.
    """

    def __init__(self, dim: int, num_classes: int, grid: GridSpec, ranges: ParamRanges,
                 position_bound: tuple[float, float, float], gaussian: bool, residual: bool = False):
        super().__init__()
        self.grid, self.ranges, self.gaussian, self.residual = grid, ranges, gaussian, residual
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.LayerNorm(dim),
                                 nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.LayerNorm(dim),
                                 nn.Linear(dim, RAW_WIDTH + num_classes))
        if residual:  # a new network passes its anchors through unchanged
            nn.init.zeros_(self.mlp[-1].weight)
            nn.init.zeros_(self.mlp[-1].bias)
        self.register_buffer("bound", torch.tensor(position_bound), persistent=False)
        self.register_buffer("quat_bias", torch.tensor(_QUAT_BIAS), persistent=False)

    def forward(self, x: torch.Tensor, sq: Superquadrics) -> Superquadrics:
        out = self.mlp(x)
        lo, hi = grid_bounds(self.grid, sq.means)
        means = sq.means + torch.tanh(out[..., 0:3]) * self.bound.to(out.dtype)
        means = torch.maximum(torch.minimum(means, hi), lo)
        if self.residual:
            old = deactivate(sq, self.grid, self.ranges)
            raw = RawParams(means=torch.zeros_like(means), scales=old.scales + out[..., 3:6], quats=old.quats + out[..., 6:10],
                            eps=old.eps + out[..., 10:12], opacity=old.opacity + out[..., 12],
                            semantics=old.semantics + out[..., 13:])
        else:
            raw = RawParams(means=torch.zeros_like(means), scales=out[..., 3:6], quats=out[..., 6:10] + self.quat_bias.to(out.dtype),
                            eps=out[..., 10:12], opacity=out[..., 12], semantics=out[..., 13:])
        new = activate(raw, self.grid, self.ranges).replace(means=means)
        if self.gaussian:
            new = new.replace(eps1=torch.ones_like(new.eps1), eps2=torch.ones_like(new.eps2))
        return new


class EncoderBlock(nn.Module):
    """One block (module docstring): ``(sq, x) -> (sq', x')``."""

    def __init__(self, cfg: ModelConfig, num_classes: int, cams: int):
        super().__init__()
        d = cfg.dim
        self.embed = QuadricEmbedding(num_classes, d, cfg.grid)
        self.attn = DeformableCrossAttention(d, cfg.neck.levels, cams, cfg.attention)
        self.ffn1, self.ffn2 = FFN(d, cfg.ffn_dim), FFN(d, cfg.ffn_dim)
        self.sparse = SparseConv3d(d, cfg.sparse_conv.kernel, cfg.sparse_conv.cell, cfg.grid, cfg.sparse_conv.impl)
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(4))
        self.refine = Refine(d, num_classes, cfg.grid, cfg.ranges, cfg.refine.position_bound,
                             cfg.shape == "gaussian", cfg.refine.residual)

    def forward(self, sq: Superquadrics, x: torch.Tensor, features: list[torch.Tensor],
                views: Views) -> tuple[Superquadrics, torch.Tensor]:
        e = self.embed(sq)
        x = self.norms[0](x + self.attn(sq, x, e, features, views))
        x = self.norms[1](x + self.ffn1(x))
        x = self.norms[2](x + self.sparse(sq.means, x))
        x = self.norms[3](x + self.ffn2(x))
        return self.refine(x + e, sq), x
