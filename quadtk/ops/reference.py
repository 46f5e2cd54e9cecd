"""The pure-PyTorch twin of the mixture op: the specification, and the fallback backend.

:func:`mixture` has the signature and the return value of the Taichi backend
(:func:`quadtk.ops.taichi_backend.mixture`), computed with ordinary differentiable torch ops
over the primitive-voxel pairs of each primitive's support (or over every pair with
``dense=True``, used by tests to check the support bound), in two halves: :func:`accumulate`
(the per-voxel sums) and :func:`assemble` (occupancy and class probabilities from them, the
part the kernels fuse into their forward).
"""

from __future__ import annotations

import torch

from .constants import EXP_MAX, Q_CAP, SEM_EPS, T_FLOOR
from .support import SupportPlan, segments

_CHUNK_PAIRS = 1 << 22


def pair_occupancy(d, rot, log_scales, eps1, eps2, threshold: float) -> torch.Tensor:
    """Cut occupancy ``q_cut`` of primitive-voxel pairs (docs/design.md §3.2; log domain: §4.1).

    Args:
        d: ``(K, 3)`` voxel centre minus primitive mean; rot: ``(K, 3, 3)`` world-to-local;
        log_scales: ``(K, 3)``; eps1, eps2: ``(K,)``; threshold: ``tau``.
    Returns:
        ``(K,)`` ``max(q - tau, 0) / (1 - tau)`` with ``q = exp(-f/2)``.
    """
    t = torch.einsum("kij,kj->ki", rot, d)
    u = torch.log(t.abs().clamp_min(T_FLOOR)) - log_scales
    k2 = 2.0 / eps2
    lse = torch.logaddexp(k2 * u[:, 0], k2 * u[:, 1])
    g = torch.exp((eps2 / eps1 * lse).clamp_max(EXP_MAX))
    h = torch.exp((2.0 / eps1 * u[:, 2]).clamp_max(EXP_MAX))
    q = torch.exp(-0.5 * (g + h))
    return ((q - threshold) / (1.0 - threshold)).clamp_min(0.0)


def _candidates(plan: SupportPlan, dense: bool):
    """Yield ``(flat primitive index, flat voxel index)`` int64 candidate pairs in chunks."""
    X, Y, Z = plan.grid.shape
    B, P = plan.ranges.shape[:2]
    dev = plan.ranges.device
    if dense:
        r = torch.tensor([0, X - 1, 0, Y - 1, 0, Z - 1], device=dev).expand(B, P, 6).reshape(-1, 6)
    else:
        r = plan.ranges.reshape(-1, 6).long()
    n = (r[:, 1::2] - r[:, 0::2] + 1).clamp_min(0)
    counts = n.prod(-1)
    sizes = counts.tolist()  # one host sync for the chunking, not one per primitive
    start = 0
    while start < B * P:
        stop, acc = start, 0
        while stop < B * P and (acc == 0 or acc + sizes[stop] <= _CHUNK_PAIRS):
            acc += sizes[stop]
            stop += 1
        c = counts[start:stop]
        if acc:
            owner, local = segments(c, start)
            nn, lo = n[owner], r[owner][:, 0::2]
            iz = lo[:, 2] + local % nn[:, 2]
            iy = lo[:, 1] + (local // nn[:, 2]) % nn[:, 1]
            ix = lo[:, 0] + local // (nn[:, 2] * nn[:, 1])
            b = owner // P
            yield owner, b * (X * Y * Z) + (ix * Y + iy) * Z + iz
        start = stop


@torch.no_grad()
def contributing_pairs(means, rot, log_scales, eps1, eps2, plan: SupportPlan, dense: bool = False):
    """Yield ``(flat primitive index, flat voxel index, q_cut)`` of the pairs with ``q_cut > 0``,
    in chunks of at most ``_CHUNK_PAIRS`` candidates (no autograd; arguments as :func:`accumulate`).

    Flat indices: primitive ``b * P + i``, voxel ``b * N + (x * Y + y) * Z + z``.
    """
    B, P = means.shape[:2]
    N = plan.grid.num_voxels
    centres = plan.grid.centers(dtype=means.dtype, device=means.device).reshape(-1, 3)
    flat = lambda t: t.reshape(B * P, *t.shape[2:])  # noqa: E731
    m, R, ls, e1, e2 = flat(means), flat(rot), flat(log_scales), flat(eps1), flat(eps2)
    for pi, vi in _candidates(plan, dense):
        q = pair_occupancy(centres[vi % N] - m[pi], R[pi], ls[pi], e1[pi], e2[pi], plan.threshold)
        mask = q > 0
        yield pi[mask], vi[mask], q[mask]


def accumulate(means, rot, log_scales, eps1, eps2, opacity, semantics, plan: SupportPlan, dense: bool = False,
               touched: bool = False):
    """Per-voxel sums of the mixture, differentiable with torch autograd.

    Args:
        means ``(B, P, 3)``, rot ``(B, P, 3, 3)`` (world to local), log_scales ``(B, P, 3)``,
        eps1, eps2, opacity ``(B, P)``, semantics ``(B, P, C)`` or ``None``; plan: the support.
        dense: evaluate every primitive-voxel pair instead of the support (for tests).
    Returns:
        ``log_free`` ``(B, N)`` = sum_i log(1 - min(q_i, Q_CAP)), ``weight`` ``(B, N)`` =
        sum_i a_i q_i and ``votes`` ``(B, N, C)`` = sum_i a_i q_i c_i (``None`` without
        semantics), N = X*Y*Z in ``[x, y, z]`` order; with ``touched``, a fourth: the ``(T,)``
        int64 flat indices (increasing) of the voxels some pair has ``q_cut > 0`` at.
    """
    grid = plan.grid
    B, P = means.shape[:2]
    N = grid.num_voxels
    kw = dict(dtype=means.dtype, device=means.device)
    centres = grid.centers(**kw).reshape(-1, 3)
    flat = lambda t: t.reshape(B * P, *t.shape[2:])  # noqa: E731
    m, R, ls, e1, e2 = flat(means), flat(rot), flat(log_scales), flat(eps1), flat(eps2)

    keep_p, keep_v = [], []
    for pi, vi, _ in contributing_pairs(means, rot, log_scales, eps1, eps2, plan, dense):
        keep_p.append(pi)
        keep_v.append(vi)
    pi = torch.cat(keep_p) if keep_p else torch.zeros(0, dtype=torch.long, device=means.device)
    vi = torch.cat(keep_v) if keep_v else torch.zeros(0, dtype=torch.long, device=means.device)

    q = pair_occupancy(centres[vi % N] - m[pi], R[pi], ls[pi], e1[pi], e2[pi], plan.threshold)
    aq = flat(opacity)[pi] * q
    log_free = torch.zeros(B * N, **kw).index_add(0, vi, torch.log1p(-q.clamp_max(Q_CAP)))
    weight = torch.zeros(B * N, **kw).index_add(0, vi, aq)
    votes = None
    if semantics is not None:
        C = semantics.shape[-1]
        votes = torch.zeros(B * N, C, **kw).index_add(0, vi, aq[:, None] * flat(semantics)[pi])
        votes = votes.reshape(B, N, C)
    if touched:
        return log_free.reshape(B, N), weight.reshape(B, N), votes, torch.unique(vi)
    return log_free.reshape(B, N), weight.reshape(B, N), votes


def listed(weight: torch.Tensor) -> torch.Tensor:
    """``(M,)`` int64 flat indices ``b * N + n`` (increasing) of the voxels whose evidence
    ``weight`` exceeds ``SEM_EPS``: those with a class distribution of their own."""
    return torch.nonzero(weight.detach().reshape(-1) > SEM_EPS).reshape(-1)


def slot_map(index: torch.Tensor, numel: int, dtype=torch.long) -> torch.Tensor:
    """``(numel,)`` row of each flat voxel in the listed ``index`` (-1: not listed)."""
    slot = torch.full((numel,), -1, dtype=dtype, device=index.device)
    slot[index] = torch.arange(index.numel(), dtype=dtype, device=index.device)
    return slot


def assemble(log_free, weight, votes):
    """Occupancy and class distributions from the per-voxel sums of :func:`accumulate`.

    Args:
        log_free, weight: ``(B, N)``; votes: ``(B, N, C)`` or ``None``.
    Returns:
        ``occupancy`` ``(B, N)`` = -expm1(log_free), and the *listed* voxels ``index`` ``(M,)``
        (int64 flat ``b * N + n``, increasing: those with ``weight > SEM_EPS``) with their class
        distributions ``sem`` ``(M, C)`` = votes / weight (the distribution is uniform at every
        other voxel); ``index`` and ``sem`` are ``None`` without votes. The class
        probabilities are ``[occupancy * sem_0..C-1, 1 - occupancy]``
        (:class:`quadtk.ops.MixtureOutput` lays them out).
    """
    occ = -torch.expm1(log_free)
    if votes is None:
        return occ, None, None
    C = votes.shape[-1]
    index = listed(weight)
    sem = votes.reshape(-1, C).index_select(0, index) / weight.reshape(-1).index_select(0, index)[:, None]
    return occ, index, sem


def mixture(means, rot, log_scales, eps1, eps2, opacity, semantics, plan: SupportPlan, *, dense: bool = False,
            compact: bool = False):
    """The mixture on the voxels of ``plan.grid``, differentiable with torch autograd.

    Args:
        means ``(B, P, 3)``, rot ``(B, P, 3, 3)`` (world to local), log_scales ``(B, P, 3)``,
        eps1, eps2, opacity ``(B, P)``, semantics ``(B, P, C)`` or ``None``; plan: the support.
        dense: evaluate every primitive-voxel pair instead of the support (for tests).
        compact: return the rows of the *touched* voxels only (below).
    Returns:
        ``(log_free, weight, occupancy, index, sem)``: ``(B, N)`` each, N = X*Y*Z in
        ``[x, y, z]`` order, and the listed voxels with their class distributions
        (:func:`assemble`; ``None`` without semantics). With ``compact``: ``index`` ``(T,)``
        the touched voxels (some primitive has ``q_cut > 0`` there; int64 flat ``b * N + n``,
        increasing), the first three ``(T,)`` their values and ``sem`` ``(T, C)`` their class
        distributions, uniform where ``weight <= SEM_EPS`` (every other voxel has
        ``log_free = weight = occupancy = 0`` and the uniform distribution).
    """
    sums = accumulate(means, rot, log_scales, eps1, eps2, opacity, semantics, plan, dense=dense, touched=compact)
    if not compact:
        log_free, weight, votes = sums
        occ, index, sem = assemble(log_free, weight, votes)
        return log_free, weight, occ, index, sem
    log_free, weight, votes, index = sums
    lf, w = log_free.reshape(-1).index_select(0, index), weight.reshape(-1).index_select(0, index)
    sem = None
    if votes is not None:
        C = votes.shape[-1]
        own = (w.detach() > SEM_EPS)[:, None]
        v = votes.reshape(-1, C).index_select(0, index)
        sem = torch.where(own, v / torch.where(own, w[:, None], 1.0), torch.full_like(v, 1.0 / C))
    return lf, w, -torch.expm1(lf), index, sem
