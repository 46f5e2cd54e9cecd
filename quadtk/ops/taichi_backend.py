"""The Taichi backend: a ``torch.autograd.Function`` around the kernels of :mod:`.kernels`."""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from . import runtime
from .kernels import CONSTANTS, TABLE_WIDTH, build
from .support import DEFAULT_TILE, SupportPlan, bin_tiles, cutoff_level

_DTYPES = {torch.float32: "f32", torch.float64: "f64"}


def _level(plan: SupportPlan) -> float:
    """The cut-off level F of f (``q <= tau`` where ``f >= F``), finite for the kernels."""
    return min(cutoff_level(plan.threshold), 1e30)


def _grid_args(plan: SupportPlan, dtype):
    g = plan.grid
    return [*g.origin, *g.voxel_size]


class _MixtureFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, rot, log_scales, eps1, eps2, opacity, semantics, plan, tile):
        B, P = means.shape[:2]
        C = 0 if semantics is None else semantics.shape[-1]
        N = plan.grid.num_voxels
        X, Y, Z = plan.grid.shape
        kw = dict(dtype=means.dtype, device=means.device)
        table = torch.cat(
            [
                means,
                rot.reshape(B, P, 9),
                log_scales,
                plan.half_extent.to(means.dtype),
                eps1[..., None],
                eps2[..., None],
                opacity[..., None],
            ],
            dim=-1,
        ).detach().contiguous()
        sem = semantics.detach().contiguous() if C else torch.zeros(1, 1, 1, **kw)
        log_free = torch.zeros(B, N, **kw)
        weight = torch.zeros(B, N, **kw)
        votes = torch.zeros(B, N, C, **kw) if C else torch.zeros(1, 1, 1, **kw)
        if P:
            runtime.ensure(means.device.type)
            fwd, _ = build(_DTYPES[means.dtype], C)
            tiles, start, prims = bin_tiles(plan, tile)
            fwd(
                table, sem, plan.ranges, start, prims, log_free, weight, votes,
                *_grid_args(plan, means.dtype), X, Y, Z, *tile, *tiles,
                plan.threshold, CONSTANTS["floor"], CONSTANTS["cap"], _level(plan),
            )
        ctx.save_for_backward(table, sem)
        ctx.plan = plan
        ctx.num_classes = C
        return log_free, weight, (votes if C else None)

    @staticmethod
    @once_differentiable
    def backward(ctx, g_log_free, g_weight, g_votes):
        table, sem = ctx.saved_tensors
        plan, C = ctx.plan, ctx.num_classes
        B, P = table.shape[:2]
        N = plan.grid.num_voxels
        kw = dict(dtype=table.dtype, device=table.device)
        g_tab = torch.zeros(B, P, TABLE_WIDTH, **kw)
        g_sem = torch.zeros(B, P, C, **kw) if C else torch.zeros(1, 1, 1, **kw)
        if P:
            zero = lambda g, *shape: torch.zeros(*shape, **kw) if g is None else g.contiguous()  # noqa: E731
            g_log_free = zero(g_log_free, B, N)
            g_weight = zero(g_weight, B, N)
            g_votes = zero(g_votes, B, N, C) if C else torch.zeros(1, 1, 1, **kw)
            _, bwd = build(_DTYPES[table.dtype], C)
            X, Y, Z = plan.grid.shape
            bwd(
                table, sem, plan.ranges, g_log_free, g_weight, g_votes, g_tab, g_sem,
                *_grid_args(plan, table.dtype), Y, Z, plan.threshold, CONSTANTS["floor"], CONSTANTS["cap"], _level(plan),
            )
        return (
            g_tab[..., 0:3],
            g_tab[..., 3:12].reshape(B, P, 3, 3),
            g_tab[..., 12:15],
            g_tab[..., 18],
            g_tab[..., 19],
            g_tab[..., 20],
            g_sem if C else None,
            None,
            None,
        )


def accumulate(means, rot, log_scales, eps1, eps2, opacity, semantics, plan: SupportPlan, tile=DEFAULT_TILE):
    """Taichi counterpart of :func:`quadtk.ops.reference.accumulate` (same arguments and results)."""
    if means.dtype not in _DTYPES:
        raise ValueError(f"the Taichi backend supports float32 and float64, not {means.dtype}")
    args = [t.contiguous() for t in (means, rot, log_scales, eps1, eps2, opacity)]
    sem = None if semantics is None else semantics.contiguous()
    return _MixtureFunction.apply(*args, sem, plan, tuple(tile))
