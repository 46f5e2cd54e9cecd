"""The Taichi backend: a ``torch.autograd.Function`` around the kernels of :mod:`.kernels`.

:func:`mixture` has the signature and the return value of the twin's
(:func:`quadtk.ops.reference.mixture`). The kernels finish the per-voxel sums themselves
(occupancy, and the class distribution where the evidence is above ``SEM_EPS``) and their
backward; class distributions are kept only for those *listed* voxels (:func:`listed_voxels`,
typically 10-20 % of a driving scene's grid), so nothing of size ``(B, C + 1, N)`` is written
or read unless a caller asks for the dense ``MixtureOutput.probs``.

Launch shapes, tiles and backward work items follow the architecture Taichi runs on
(:func:`quadtk.ops.runtime.initialized_arch`), which can differ from the tensors' device: Taichi
then copies the arrays for each launch (:mod:`.runtime`). On CUDA, Taichi runs on the first
visible GPU; tensors on another GPU are refused with a message.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from . import runtime
from .constants import Q_CAP, SEM_EPS, T_FLOOR
from .kernels import GRAD_WIDTH, ZC, build, launch_shape
from .reference import slot_map
from .support import SupportPlan, bin_tiles, covered_voxels, cutoff_level, segments

_DTYPES = {torch.float32: "f32", torch.float64: "f64"}
TILE_XY = {"cpu": (8, 8), "cuda": (8, 8)}  # columns per tile; a tile is TILE_XY x ZC voxels
ITEM_VOXELS = {"cpu": 2048, "cuda": 256}  # hull voxels per backward work item (about)


def work_items(ranges: torch.Tensor, target: int) -> torch.Tensor:
    """``(W, 6)`` int32 backward work items ``b, p, x0, x1, y0, y1`` covering every non-empty hull.

    A hull of ``nx x ny x nz`` voxels is cut into blocks of ``cx`` x rows by ``cy`` y columns
    (full z) with ``cy * nz <= target`` where possible and ``cx * cy * nz`` about ``target``.
    Items are ordered by (b, p): the per-item gradients are summed per primitive in that order.
    """
    B, P = ranges.shape[:2]
    r = ranges.reshape(B * P, 6).long()
    n = (r[:, 1::2] - r[:, 0::2] + 1).clamp_min(0)  # (BP, 3)
    keep = (n > 0).all(-1)
    idx = torch.nonzero(keep).reshape(-1)
    r, n = r[idx], n[idx]
    nx, ny, nz = n.unbind(-1)
    cy = torch.minimum(ny, (target // nz).clamp_min(1))
    cx = torch.minimum(nx, (target // (cy * nz)).clamp_min(1))
    kx, ky = (nx + cx - 1) // cx, (ny + cy - 1) // cy
    count = kx * ky
    owner, j = segments(count)
    jx, jy = j // ky[owner], j % ky[owner]
    x0 = r[owner, 0] + jx * cx[owner]
    y0 = r[owner, 2] + jy * cy[owner]
    x1 = torch.minimum(x0 + cx[owner] - 1, r[owner, 1])
    y1 = torch.minimum(y0 + cy[owner] - 1, r[owner, 3])
    flat = idx[owner]
    return torch.stack([flat // P, flat % P, x0, x1, y0, y1], dim=-1).to(torch.int32).contiguous()


def tile_for(arch: str, grid_z: int) -> tuple[int, int, int]:
    tx, ty = TILE_XY.get(arch, TILE_XY["cpu"])
    return (tx, ty, ZC)


def class_rows(plan: SupportPlan, device_type: str, arch: str) -> int:
    """Rows of the forward's class buffer: a row for every voxel when everything stays on the
    CPU (only the rows written take memory there: pages are allocated on first touch); else
    (CUDA memory is allocated whole, and a copy between host and device moves all of it) the
    voxels inside some hull, which bound the rows written (:func:`covered_voxels`)."""
    B, N = plan.ranges.shape[0], plan.grid.num_voxels
    return B * N if device_type == "cpu" and arch == "cpu" else covered_voxels(plan)


def _level(plan: SupportPlan) -> float:
    """The cut-off level F of f (``q <= tau`` where ``f >= F``), finite for the kernels."""
    return min(cutoff_level(plan.threshold), 1e30)


def _grid_args(plan: SupportPlan):
    g = plan.grid
    return [*g.origin, *g.voxel_size]


def _dummy(**kw):
    return torch.zeros(1, 1, 1, **kw)


def listed_voxels(flat: torch.Tensor, count: torch.Tensor, shape: tuple[int, int]):
    """The rows the forward wrote (``count`` of them into ``flat``, in the order the threads
    wrote them), put in voxel order: ``(M,)`` int64 flat indices ``b * N + n`` in increasing
    order, the ``(M,)`` permutation that sorts the rows so (gather the rows' values with it), and
    the ``(B, N)`` int32 map from each voxel to its row (-1: none). Dense outputs list the voxels
    with a class distribution of their own (``weight > SEM_EPS``; elsewhere it is uniform),
    compact ones every touched voxel."""
    M = int(count[0])
    B, N = shape
    # the indices are distinct, so any sort gives the same order; int32 keys sort faster
    keys = flat[:M].to(torch.int32) if B * N < 2**31 else flat[:M]
    order = torch.argsort(keys)
    index = flat[:M].index_select(0, order)
    return index, order, slot_map(index, B * N, torch.int32).reshape(B, N)


def assembly_backward(log_free, weight, sem_rows, index, g_log_free, g_weight, g_occ, g_sem_rows):
    """The backward of the per-voxel assembly (docs/design.md section 6.4), vectorised.

    From the upstream gradients of ``log_free``, ``weight``, ``occupancy = -expm1(log_free)``
    (``(B, N)`` each, or None) and of the listed voxels' class distributions ``sem = votes /
    weight`` (``g_sem_rows`` ``(M, C)`` or None; ``index`` ``(M,)`` their flat voxel indices):
    ``G`` ``(B, N, 2)`` = ``[dL/dlog_free, dL/dweight]`` and ``Gs`` ``(M, C)`` = ``dL/dvotes``
    (None without ``g_sem_rows``). Whole-grid arithmetic in PyTorch's vector loops: a Taichi
    loop over the grid's voxels pays a call per voxel on the CPU.
    """
    B, N = log_free.shape
    G = torch.zeros(B, N, 2, dtype=log_free.dtype, device=log_free.device)
    if g_log_free is not None:
        G[..., 0] = g_log_free
    if g_occ is not None:
        G[..., 0] -= g_occ * torch.exp(log_free)  # d occ / d log_free = -exp(log_free)
    if g_weight is not None:
        G[..., 1] = g_weight
    if g_sem_rows is None:
        return G, None
    flat = index.long()
    Gs = g_sem_rows / weight.reshape(-1).index_select(0, flat)[:, None]  # listed: weight > SEM_EPS
    G.view(B * N, 2)[:, 1].index_add_(0, flat, -(Gs * sem_rows).sum(1))
    return G, Gs.contiguous()


def compact_assembly_backward(log_free, weight, sem_rows, index, g_log_free, g_weight, g_occ, g_sem_rows):
    """:func:`assembly_backward` for compact outputs: every argument holds the rows of the
    touched voxels (``(M,)`` each, ``sem_rows`` / ``g_sem_rows`` ``(M, C)``; a row's class
    distribution is uniform, without gradient, where its weight is at most ``SEM_EPS``).
    Returns ``G`` ``(M, 2)`` and ``Gs`` ``(M, C)`` (None without ``g_sem_rows``), row for row."""
    M = index.shape[0]
    G = torch.zeros(M, 2, dtype=log_free.dtype, device=log_free.device)
    if g_log_free is not None:
        G[:, 0] = g_log_free
    if g_occ is not None:
        G[:, 0] -= g_occ * torch.exp(log_free)
    if g_weight is not None:
        G[:, 1] = g_weight
    if g_sem_rows is None:
        return G, None
    own = weight > SEM_EPS
    inv = torch.where(own, 1.0 / torch.where(own, weight, 1.0), 0.0)  # (M,): one pass over (M, C) each below
    Gs = g_sem_rows * inv[:, None]
    G[:, 1] -= torch.linalg.vecdot(Gs, sem_rows)
    return G, Gs


class _MixtureFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, rot, log_scales, eps1, eps2, opacity, semantics, plan, tile, arch, compact):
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
                plan.ellipsoid.to(means.dtype),
            ],
            dim=-1,
        ).detach().contiguous()
        sem = semantics.detach().contiguous() if C else _dummy(**kw)
        fwd, _ = build(_DTYPES[means.dtype], C, *launch_shape(arch))
        # rows, packed from the start (class_rows: room enough): dense, one per voxel with
        # weight > SEM_EPS (its class distribution); compact, one per touched voxel
        rows = max(class_rows(plan, means.device.type, arch), 1) if (C or compact) else 1
        if compact:
            log_free = weight = occ = _dummy(**kw)[0]
            vals = torch.empty(rows, 3, **kw)
        else:
            log_free, weight, occ = (torch.empty(B, N, **kw) for _ in range(3))
            vals = _dummy(**kw)[0]
        sem_buf = torch.empty(rows, C, **kw) if C else _dummy(**kw)[0]
        sem_flat = torch.empty(rows, dtype=torch.int64, device=means.device)
        count = torch.zeros(1, dtype=torch.int32, device=means.device)
        tiles, start, prims = bin_tiles(plan, tile)
        ranges = plan.ranges
        if not P:  # Taichi wants non-empty arrays; no tile lists anything, so these stay unread
            table_k = torch.zeros(B, 1, table.shape[-1], **kw)
            sem, ranges = (_dummy(**kw) if C else sem), torch.zeros(B, 1, 6, dtype=torch.int32, device=means.device)
        else:
            table_k = table
        fwd[compact](
            table_k, sem, ranges, start, prims, log_free, weight, occ, sem_buf, sem_flat, count, vals,
            *_grid_args(plan), X, Y, Z, tile[0], tile[1], *tiles,
            plan.threshold, T_FLOOR, Q_CAP, _level(plan),
        )
        if compact:
            index, order, slot = listed_voxels(sem_flat, count, (B, N))
            v = vals.index_select(0, order)
            log_free, weight, occ = (v[:, j].contiguous() for j in range(3))
            sem_rows = sem_buf.index_select(0, order) if C else None
        elif C:
            index, order, slot = listed_voxels(sem_flat, count, (B, N))
            sem_rows = sem_buf.index_select(0, order)
        else:
            index = torch.zeros(0, dtype=torch.long, device=means.device)
            slot, sem_rows = None, None
        ctx.save_for_backward(table, sem, log_free, weight, sem_rows, index, slot)
        ctx.plan, ctx.arch = plan, arch
        ctx.num_classes, ctx.compact = C, compact
        ctx.mark_non_differentiable(index)
        return log_free, weight, occ, sem_rows, index

    @staticmethod
    @once_differentiable
    def backward(ctx, g_log_free, g_weight, g_occ, g_sem_rows, _g_index):
        table, sem, log_free, weight, sem_rows, index, slot = ctx.saved_tensors
        plan, C = ctx.plan, ctx.num_classes
        B, P = table.shape[:2]
        N = plan.grid.num_voxels
        kw = dict(dtype=table.dtype, device=table.device)
        g_tab = torch.zeros(B * P, GRAD_WIDTH, **kw)
        M = index.shape[0]
        sem_grad = bool(C) and g_sem_rows is not None and M > 0
        g_sem = torch.zeros(B * P, C, **kw) if C else None
        # (compact without rows: no voxel is touched, so no pair has a gradient)
        if P and (M or not ctx.compact) and (g_log_free is not None or g_weight is not None or g_occ is not None
                                           or sem_grad):
            _, bwd = build(_DTYPES[table.dtype], C, *launch_shape(ctx.arch))
            args = (log_free.detach(), weight.detach(), sem_rows.detach() if sem_grad else None, index,
                    g_log_free, g_weight, g_occ, g_sem_rows if sem_grad else None)
            # ``live`` flags the listed rows with a gradient (bit 1: of G, compact only — the dense
            # kernel reads G's grid —; bit 2: of the class row), so the kernel skips the others
            if ctx.compact:  # the rows' gradients, read through the slot map: no (B, N, 2) grid
                G, Gs = compact_assembly_backward(*args)
                live = (G != 0).any(1).to(torch.int32)
            else:
                G, Gs = assembly_backward(*args)
                G = G.view(B * N, 2)
                live = torch.zeros(max(M, 1), dtype=torch.int32, device=table.device)
            if sem_grad:
                live[:M] |= (Gs != 0).any(1).to(torch.int32) << 1
            slot_k = slot if (ctx.compact or sem_grad) else torch.zeros(1, 1, dtype=torch.int32, device=table.device)
            Gs = Gs if sem_grad else _dummy(**kw)[0]
            X, Y, Z = plan.grid.shape
            items = work_items(plan.ranges, ITEM_VOXELS[ctx.arch])
            if items.shape[0]:
                W = items.shape[0]
                part = torch.empty(W, GRAD_WIDTH, **kw)
                part_sem = torch.empty(W, C, **kw) if sem_grad else _dummy(**kw)[0]
                bwd[sem_grad, ctx.compact](
                    table, sem, plan.ranges, items, G, slot_k, live, Gs, part, part_sem,
                    *_grid_args(plan), Y, Z, plan.threshold, T_FLOOR, Q_CAP, _level(plan),
                )
                owner = items[:, 0].long() * P + items[:, 1].long()
                g_tab.index_add_(0, owner, part)
                if sem_grad:
                    g_sem.index_add_(0, owner, part_sem)
        g_tab = g_tab.reshape(B, P, GRAD_WIDTH)
        g_sem = None if g_sem is None else g_sem.reshape(B, P, C)
        return (
            g_tab[..., 0:3],
            g_tab[..., 3:12].reshape(B, P, 3, 3),
            g_tab[..., 12:15],
            g_tab[..., 18],
            g_tab[..., 19],
            g_tab[..., 20],
            g_sem,
            None,
            None,
            None,
            None,
        )


def mixture(means, rot, log_scales, eps1, eps2, opacity, semantics, plan: SupportPlan, *, tile=None,
            compact: bool = False):
    """The mixture on the voxels of ``plan.grid``, by the Taichi kernels (CPU or CUDA).

    Arguments and return value as :func:`quadtk.ops.reference.mixture` (float32 or float64;
    ``compact`` too: the touched voxels' rows only, no dense array is made);
    differentiable with respect to every attribute. ``tile``: ``(tx, ty, 16)`` voxels per tile
    of the forward's binning (default :func:`tile_for` the architecture Taichi runs on).
    """
    if means.dtype not in _DTYPES:
        raise ValueError(f"the Taichi backend supports float32 and float64, not {means.dtype}")
    runtime.ensure(means.device.type)
    arch = runtime.initialized_arch()
    if arch == "cuda" and means.device.type == "cuda" and (means.device.index or 0) != 0:
        raise ValueError(f"Taichi runs on the first visible GPU (cuda:0) but the tensors are on {means.device}; "
                         "make that GPU the first visible one (CUDA_VISIBLE_DEVICES) or use backend='torch'")
    if tile is None:
        tile = tile_for(arch, plan.grid.shape[2])
    if tuple(tile)[2] != ZC:
        raise ValueError(f"the Taichi forward needs tiles {ZC} voxels tall, got {tile}")
    args = [t.contiguous() for t in (means, rot, log_scales, eps1, eps2, opacity)]
    sem = None if semantics is None else semantics.contiguous()
    log_free, weight, occ, sem_rows, index = _MixtureFunction.apply(*args, sem, plan, tuple(tile), arch, compact)
    return log_free, weight, occ, (None if sem is None and not compact else index), sem_rows
