"""Local support of superquadrics: which voxels a primitive can touch.

With a contribution threshold ``tau`` the mixture uses the *cut* occupancy

    q_cut = max(q - tau, 0) / (1 - tau),        q = exp(-f / 2),

which is continuous in the parameters (no jump in the loss where a voxel leaves the
support) and exactly zero wherever ``q <= tau``, i.e. ``f >= F = 2 ln(1 / tau)``.

**The oriented bound.** Both terms of ``f = g + h`` are non-negative, so ``f < F`` needs
``h = |t_z/s_z|^(2/eps1) < F`` and ``g < F``; the latter needs each x-y term
``|t_x/s_x|^(2/eps2) < F^(eps1/eps2)``. Both give ``|t_j| < s_j F^(eps1/2)`` on every local
axis j: the support lies inside the oriented box with half-extents ``s * F^(eps1 / 2)``,
which depends on the scales, the rotation and ``eps1`` (it is tight along the axes). The
kernels visit the voxels of that box's axis-aligned hull, test the box first (cheap), and
evaluate ``f`` only inside it (and inside the ellipsoid below). Since ``q_cut = 0`` outside the box, the truncated result is
*exactly* the cut function evaluated everywhere; no approximation beyond the cut itself.

**The ellipsoid bound** (cheaper rejection before any logarithm). With ``X = t_x/s_x`` etc.,
``a = ||(X, Y)||_p`` (``p = 2/eps2``) and ``k = 2/eps1``, ``f = a^k + |Z|^k``. Norm inequalities
give ``a >= c rho`` with ``rho^2 = X^2 + Y^2`` and ``c = 2^min(0, (eps2 - 1)/2)``, and power means
give ``a^k + b^k >= c' (a^2 + b^2)^(k/2)`` with ``c' = 2^min(0, 1 - 1/eps1)``. So ``f < F`` needs

    c^2 (X^2 + Y^2) + Z^2 < L = (F / c')^eps1,

an ellipsoid in local coordinates (exact for eps1 = eps2 = 1). ``plan_support`` stores its
coefficients ``w = (c^2 / (s_x^2 L), c^2 / (s_y^2 L), 1 / (s_z^2 L))`` (``L`` padded by a relative
``1e-3`` against rounding; ``w = 0`` for ``tau = 0``); the kernels intersect each voxel column
with it analytically and skip voxels where ``sum_j w_j t_j^2 >= 1``.

**Error against the uncut mixture** (``tau = 0``). Per primitive ``|q_cut - q| <=
min(q, tau)``, and ``p_occ = 1 - prod(1 - q_i)`` is 1-Lipschitz in each ``q_i``, so at every
voxel ``|p_occ(tau) - p_occ(0)| <= sum_i min(q_i, tau)``: at most ``tau`` per primitive whose
tail reaches the voxel. ``tests/test_support.py`` checks this bound against an evaluation
with no cutoff.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..core.grid import GridSpec

DEFAULT_THRESHOLD = 0.01
_BOX_MARGIN = 1e-4  # relative padding of the oriented box against rounding
_ELLIPSOID_MARGIN = 1e-3  # relative padding of the ellipsoid bound's level L
DEFAULT_TILE = (8, 8, 4)


def cutoff_level(threshold: float) -> float:
    """``F = 2 ln(1/tau)``: ``q > tau`` exactly where ``f < F`` (``inf`` for ``tau = 0``)."""
    if threshold <= 0:
        return math.inf
    return 2.0 * math.log(1.0 / threshold)


def check_threshold(threshold: float) -> float:
    threshold = float(threshold)
    if not (0.0 <= threshold < 0.5) or not math.isfinite(threshold):
        raise ValueError(f"threshold must be in [0, 0.5), got {threshold}")
    return threshold


@dataclass
class SupportPlan:
    """Where each primitive can contribute (all tensors without gradient).

    Attributes:
        grid: the voxel grid.
        threshold: the contribution threshold ``tau``.
        half_extent: ``(B, P, 3)`` half-extents of the oriented support box, local axes.
        ranges: ``(B, P, 6)`` int32 inclusive voxel index ranges ``x0, x1, y0, y1, z0, z1`` of the
            box's axis-aligned hull, clamped to the grid (``x0 > x1`` when it misses the grid).
        means, rot: ``(B, P, 3)``, ``(B, P, 3, 3)`` detached copies the boxes were built from.
        ellipsoid: ``(B, P, 3)`` coefficients ``w`` of the ellipsoid bound ``sum_j w_j t_j^2 < 1``
            (local axes; zeros when ``threshold = 0``).
    """

    grid: GridSpec
    threshold: float
    half_extent: torch.Tensor
    ranges: torch.Tensor
    means: torch.Tensor
    rot: torch.Tensor
    ellipsoid: torch.Tensor | None = None

    @property
    def candidate_voxels(self) -> torch.Tensor:
        """``(B, P)`` number of voxels in each primitive's hull (int64)."""
        r = self.ranges.long()
        n = (r[..., 1::2] - r[..., 0::2] + 1).clamp_min(0)
        return n.prod(-1)


@torch.no_grad()
def segments(counts: torch.Tensor, start: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Items laid out as consecutive segments of ``counts[j]`` items: each item's segment
    (``start + j``) and its rank within the segment, both ``(counts.sum(),)`` int64."""
    owner = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts)
    local = torch.arange(owner.numel(), device=counts.device) - (torch.cumsum(counts, 0) - counts)[owner]
    return owner + start, local


def plan_support(means, rot, scales, eps1, grid: GridSpec, threshold: float, eps2=None) -> SupportPlan:
    """Oriented support boxes, ellipsoid bounds and voxel ranges.

    Args:
        means: ``(B, P, 3)``; rot: ``(B, P, 3, 3)`` world-to-local; scales: ``(B, P, 3)``;
        eps1: ``(B, P)``; grid: the voxel grid; threshold: ``tau`` in ``[0, 0.5)``;
        eps2: ``(B, P)`` or ``None``, for the ellipsoid bound (``None``: a bound valid for every ``eps2``).
    """
    means, rot, scales, eps1 = (t.detach() for t in (means, rot, scales, eps1))
    level = cutoff_level(threshold)
    if math.isinf(level):
        half = torch.full_like(scales, math.inf)
        hull = torch.full_like(scales, math.inf)
        ell = torch.zeros_like(scales)
    else:
        radius = torch.exp(0.5 * eps1 * math.log(level))  # F^(eps1/2)
        half = scales * radius[..., None] * (1 + _BOX_MARGIN) + 1e-6
        # world half-widths of the box: sum_j |R_jk| e_j (R maps world to local)
        hull = (rot.abs() * half[..., :, None]).sum(-2)
        # ellipsoid bound (module docstring), in float64 for the powers
        e1 = eps1.double()
        log2 = math.log(2.0)
        log_c1 = log2 * torch.clamp(1.0 - 1.0 / e1, max=0.0)  # log c'
        log_l = e1 * (math.log(level) - log_c1) + math.log1p(_ELLIPSOID_MARGIN)  # log L
        if eps2 is None:  # c >= 2^(-1/2) for every eps2 > 0
            log_c = torch.full_like(e1, -0.5 * log2)
        else:
            log_c = 0.5 * log2 * torch.clamp(eps2.detach().double() - 1.0, max=0.0)
        log_cc = torch.stack([2 * log_c, 2 * log_c, torch.zeros_like(log_c)], -1)
        ell = torch.exp(log_cc - 2.0 * scales.double().log() - log_l[..., None]).to(scales.dtype)
    origin = torch.tensor(grid.origin, dtype=means.dtype, device=means.device)
    voxel = torch.tensor(grid.voxel_size, dtype=means.dtype, device=means.device)
    shape = torch.tensor(grid.shape, dtype=torch.int64, device=means.device)
    # voxel i has its centre at origin + (i + 0.5) * voxel
    lo = torch.ceil((means - hull - origin) / voxel - 0.5)
    hi = torch.floor((means + hull - origin) / voxel - 0.5)
    big = float(max(grid.shape) + 1)
    lo = lo.nan_to_num(-big).clamp(-big, big).long().clamp_min(0)
    hi = torch.minimum(hi.nan_to_num(big).clamp(-big, big).long(), shape - 1)
    empty = (lo > hi).any(-1, keepdim=True)
    lo = torch.where(empty, shape, lo)  # canonical empty range: lo = n > hi
    hi = torch.where(empty, shape - 1, hi)
    ranges = torch.stack([lo, hi], dim=-1).reshape(*lo.shape[:-1], 6).to(torch.int32).contiguous()
    return SupportPlan(grid=grid, threshold=threshold, half_extent=half.contiguous(), ranges=ranges, means=means,
                       rot=rot, ellipsoid=ell.contiguous())


@torch.no_grad()
def covered_voxels(plan: SupportPlan) -> int:
    """Voxels inside at least one primitive's hull (``plan.ranges``), summed over the scenes.

    Every voxel a primitive contributes to lies in its hull, so this bounds the voxels that get
    any evidence. Computed with a difference array: +-1 at the 8 corners of each hull box, then
    a running sum along each axis counts the hulls covering every voxel (one host sync).
    """
    X, Y, Z = plan.grid.shape
    r = plan.ranges.long()
    B, P = r.shape[:2]
    dev = r.device
    keep = (r[..., 0::2] <= r[..., 1::2]).all(-1).reshape(-1)
    b = torch.arange(B, device=dev).repeat_interleave(P)[keep]
    r = r.reshape(-1, 6)[keep]
    diff = torch.zeros(B, X + 1, Y + 1, Z + 1, dtype=torch.int32, device=dev)
    one = torch.ones(b.shape[0], dtype=torch.int32, device=dev)
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                at = (b, r[:, cx] + cx, r[:, 2 + cy] + cy, r[:, 4 + cz] + cz)
                diff.index_put_(at, one if (cx + cy + cz) % 2 == 0 else -one, accumulate=True)
    cover = diff.cumsum(1, dtype=torch.int32).cumsum(2, dtype=torch.int32).cumsum(3, dtype=torch.int32)
    return int((cover[:, :X, :Y, :Z] > 0).sum())


@torch.no_grad()
def bin_tiles(plan: SupportPlan, tile: tuple[int, int, int] = DEFAULT_TILE):
    """Sort primitives into tiles of the grid, so that each voxel visits only its tile's list.

    Returns:
        tiles: ``(TX, TY, TZ)`` tiles per axis;
        start: ``(B * TX * TY * TZ + 1,)`` int32 offsets into ``prims``;
        prims: int32 primitive indices (within their scene), grouped by tile.
    """
    X, Y, Z = plan.grid.shape
    tx, ty, tz = tile
    tiles = (-(-X // tx), -(-Y // ty), -(-Z // tz))
    T = tiles[0] * tiles[1] * tiles[2]
    r = plan.ranges.long()
    B, P = r.shape[:2]
    dev = r.device
    size = torch.tensor(tile, device=dev)
    t_lo = r[..., 0::2] // size
    t_hi = r[..., 1::2] // size
    n = (t_hi - t_lo + 1).clamp_min(0)
    n = torch.where((r[..., 0::2] > r[..., 1::2]).any(-1, keepdim=True), 0, n)
    counts = n.prod(-1).reshape(-1)
    total = int(counts.sum())
    if total == 0:
        return tiles, torch.zeros(B * T + 1, dtype=torch.int32, device=dev), torch.zeros(1, dtype=torch.int32, device=dev)
    owner, local = segments(counts)
    n_f = n.reshape(-1, 3)[owner]
    lo_f = t_lo.reshape(-1, 3)[owner]
    dz = local % n_f[:, 2]
    dy = (local // n_f[:, 2]) % n_f[:, 1]
    dx = local // (n_f[:, 2] * n_f[:, 1])
    b = owner // P
    tix, tiy, tiz = lo_f[:, 0] + dx, lo_f[:, 1] + dy, lo_f[:, 2] + dz
    # Cull tiles outside the oriented box: separating axes along the box's own axes.
    g = plan.grid
    dt_ = plan.half_extent.dtype
    voxel = torch.tensor(g.voxel_size, dtype=dt_, device=dev)
    origin = torch.tensor(g.origin, dtype=dt_, device=dev)
    half_tile = 0.5 * size.to(dt_) * voxel
    centre = origin + (torch.stack([tix, tiy, tiz], -1).to(dt_) + 0.5) * size.to(dt_) * voxel
    rot = plan.rot.reshape(-1, 3, 3)[owner]
    t = torch.einsum("kij,kj->ki", rot, centre - plan.means.reshape(-1, 3)[owner])
    reach = plan.half_extent.reshape(-1, 3)[owner] + (rot.abs() * half_tile).sum(-1)
    keep = (t.abs() <= reach).all(-1)
    owner, b, tix, tiy, tiz = owner[keep], b[keep], tix[keep], tiy[keep], tiz[keep]
    tile_id = b * T + (tix * tiles[1] + tiy) * tiles[2] + tiz
    tile_id, order = torch.sort(tile_id, stable=True)
    prims = (owner[order] % P).to(torch.int32).contiguous()
    start = torch.zeros(B * T + 1, dtype=torch.int64, device=dev)
    start[1:] = torch.cumsum(torch.bincount(tile_id, minlength=B * T), 0)
    return tiles, start.to(torch.int32).contiguous(), prims
