"""Initial superquadrics spread over the occupied voxels, class by class.

Primitives are shared out among the classes present in proportion to ``count^0.75`` (small
classes get relatively more, every present class at least one), then each class's occupied
voxels are split into that many clusters by k-means (k-means++ seeding). A cluster becomes a primitive of its
class with the cluster's mean, the principal axes of its covariance as rotation, and
semi-axes from the spread along them (a uniform box of half-width ``a`` has variance
``a^2 / 3``), scaled so that the primitive's own q = 0.5 level meets the cluster's extent.
"""

from __future__ import annotations

import math

import torch

from ..core.classes import NUM_SEMANTIC
from ..core.grid import GridSpec
from ..core.superquadrics import ParamRanges, Superquadrics, matrix_to_quat


def allocate(counts: torch.Tensor, total: int) -> torch.Tensor:
    """Integers ``n_c >= 1`` (for ``counts > 0``) summing to ``total``, ``n_c ∝ counts^0.75``."""
    present = counts > 0
    k = int(present.sum())
    out = torch.zeros_like(counts)
    if k == 0:
        return out
    if total < k:  # not enough for every class: the largest classes get one each
        order = torch.argsort(counts, descending=True)[:total]
        out[order] = 1
        return out
    w = counts.double().clamp_min(0) ** 0.75
    w[~present] = 0
    share = w / w.sum() * (total - k)
    out = share.floor().long() + present.long()
    rest = total - int(out.sum())
    if rest > 0:
        frac = share - share.floor()
        out[torch.argsort(frac, descending=True)[:rest]] += 1
    # never more primitives than voxels in a class: hand the excess to classes with room
    out = torch.minimum(out, counts.long())
    deficit = total - int(out.sum())
    while deficit > 0:
        room = counts.long() - out
        if int(room.sum()) == 0:
            break
        c = int(torch.argmax(room))
        give = min(deficit, int(room[c]))
        out[c] += give
        deficit -= give
    return out


def kmeans(points: torch.Tensor, k: int, gen: torch.Generator, iters: int = 10) -> torch.Tensor:
    """Cluster labels ``(M,)`` of ``(M, 3)`` points into ``k`` clusters (k-means++ seeding)."""
    M = points.shape[0]
    if k >= M:
        return torch.arange(M)
    # k-means++ seeding: each new centre drawn with probability ∝ squared distance to the
    # nearest chosen one, so separate objects of a class each get a centre
    centres = torch.empty(k, 3, dtype=points.dtype)
    centres[0] = points[torch.randint(M, (1,), generator=gen)]
    d2 = ((points - centres[0]) ** 2).sum(-1)
    for j in range(1, k):
        total = d2.sum()
        if total <= 0:
            centres[j:] = points[torch.randint(M, (k - j,), generator=gen)]
            break
        i = torch.multinomial(d2 / total, 1, generator=gen)
        centres[j] = points[i[0]]
        d2 = torch.minimum(d2, ((points - centres[j]) ** 2).sum(-1))
    assign = torch.zeros(M, dtype=torch.long)
    chunk = max(1, (1 << 24) // max(k, 1))
    for _ in range(iters):
        for s in range(0, M, chunk):
            assign[s : s + chunk] = torch.cdist(points[s : s + chunk], centres).argmin(1)
        counts = torch.bincount(assign, minlength=k)
        sums = torch.zeros(k, 3, dtype=points.dtype).index_add_(0, assign, points)
        empty = counts == 0
        centres = torch.where(empty[:, None], centres, sums / counts.clamp_min(1)[:, None])
        if empty.any():  # re-seed empty clusters at random points
            centres[empty] = points[torch.randint(M, (int(empty.sum()),), generator=gen)]
    return assign


def cluster_primitive(points: torch.Tensor, voxel: float, eps1: float, ranges: ParamRanges):
    """Mean, scales (3,), quaternion (4,) of a primitive covering ``points`` ``(M, 3)``."""
    mean = points.mean(0)
    if points.shape[0] >= 3:
        cov = torch.cov(points.T.double()) + 1e-9 * torch.eye(3, dtype=torch.float64)
        evals, evecs = torch.linalg.eigh(cov)
    else:
        evals, evecs = torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    if torch.det(evecs) < 0:
        evecs[:, 0] = -evecs[:, 0]
    half = torch.sqrt(3.0 * evals.clamp_min(0)) + 0.5 * voxel  # half-widths of the cluster's box
    level = (2.0 * math.log(2.0)) ** (eps1 / 2.0)  # q = 0.5 where |t/s| = level on an axis
    scales = (half / level).clamp(ranges.scale_min, ranges.scale_max)
    return mean, scales, matrix_to_quat(evecs.to(points.dtype))


def initialize(
    labels: torch.Tensor,
    grid: GridSpec,
    num_primitives: int,
    *,
    valid: torch.Tensor | None = None,
    eps: float = 0.5,
    ranges: ParamRanges = ParamRanges(),
    seed: int = 0,
    dtype=torch.float32,
) -> Superquadrics:
    """``(1, P)`` superquadrics covering the occupied voxels of ``labels`` ``(X, Y, Z)``.

    Args:
        labels: integer labels 0..17 (classes 1..16 count as occupied; noise and empty do not).
        valid: optional bool mask of voxels that count.
        eps: initial eps1 = eps2.
    """
    gen = torch.Generator().manual_seed(seed)
    lab = labels.long()
    occ = (lab >= 1) & (lab <= 16)
    if valid is not None:
        occ &= valid.bool()
    counts = torch.bincount(lab[occ].reshape(-1), minlength=NUM_SEMANTIC)
    counts[0] = 0
    alloc = allocate(counts, num_primitives)
    centres = grid.centers(dtype=torch.float64)
    voxel = min(grid.voxel_size)
    means, scales, quats, classes = [], [], [], []
    for c in torch.nonzero(alloc).reshape(-1).tolist():
        pts = centres[occ & (lab == c)]
        assign = kmeans(pts, int(alloc[c]), gen)
        for j in range(int(assign.max()) + 1):
            sel = pts[assign == j]
            if sel.numel() == 0:
                continue
            m, s, q = cluster_primitive(sel, voxel, eps, ranges)
            means.append(m)
            scales.append(s)
            quats.append(q)
            classes.append(c)
    n = len(means)
    if n < num_primitives:  # too few voxels: the rest start small and faint at random voxels
        extra = num_primitives - n
        pool = centres[occ] if occ.any() else centres.reshape(-1, 3)
        pick = pool[torch.randint(pool.shape[0], (extra,), generator=gen)]
        means += list(pick)
        scales += [torch.full((3,), max(ranges.scale_min, voxel), dtype=torch.float64)] * extra
        quats += [torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)] * extra
        classes += [int(torch.argmax(counts))] * extra
    cls = torch.tensor(classes)
    sem = torch.full((len(classes), NUM_SEMANTIC), 0.1 / (NUM_SEMANTIC - 1), dtype=torch.float64)
    sem[torch.arange(len(classes)), cls] = 0.9
    opacity = torch.full((len(classes),), 0.9, dtype=torch.float64)
    opacity[n:] = 0.2
    sq = Superquadrics(
        means=torch.stack(means)[None].double(),
        scales=torch.stack(scales)[None].double(),
        quats=torch.stack(quats)[None].double(),
        eps1=torch.full((1, len(classes)), eps, dtype=torch.float64),
        eps2=torch.full((1, len(classes)), eps, dtype=torch.float64),
        opacity=opacity[None],
        semantics=sem[None],
    )
    return sq.to(dtype)
