"""What a fit's primitives are worth, and how they are split and re-seeded.

Shared by prune-and-split (:func:`quadtk.fit.fitter.densify`) and the search for P
(:mod:`quadtk.fit.auto`): the mass and error mass of each primitive (:func:`coverage`), its
exact leave-one-out worth (:func:`leave_one_out_worth`), the voxels a fit gets wrong
(:func:`mispredicted`), halves along the longest axis (:func:`split_halves`) and new primitives
over the missed regions (:func:`reseed`).
"""

from __future__ import annotations

import torch

from ..core.classes import EMPTY
from ..core.grid import GridSpec
from ..core.superquadrics import Superquadrics, split_longest_axis
from ..ops import superquadric_mixture
from .config import FitConfig
from .init import initialize

RESEED_OPACITY = 0.5  # opacity of re-seeded primitives


def coverage(sq: Superquadrics, grid: GridSpec, threshold: float, wrong: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(P,)`` mass ``sum_v q_i(v)`` and error mass ``sum_v q_i(v) [v wrong]`` of each primitive.

    Both come from the gradient of ``sum_v w(v) * weight(v)`` with respect to the opacities
    (``weight = sum_i a_i q_i``), for ``w = 1`` and ``w = wrong``; call it with gradients enabled.
    The op runs with the class rows and a zero gradient on them: the kernels a fit has already
    compiled (a class-free variant would be compiled anew in every process, ~0.9 s on the CPU),
    and the backward skips the zero rows, so the sums are those of the class-free kernels.
    """
    opacity = sq.opacity.clone().requires_grad_(True)
    out = superquadric_mixture(sq.replace(opacity=opacity), grid, threshold=threshold, check=False, compact=True)
    rows = out.sem.sum() * 0.0 if out.sem is not None and out.sem.requires_grad else 0.0
    touched = out.touched()  # scene 0's voxels: the flat index is the voxel's
    weight = touched.weight
    (mass,) = torch.autograd.grad(weight.sum() + rows, opacity, retain_graph=True)
    on_wrong = wrong.reshape(-1).to(weight.device).index_select(0, touched.index).to(weight.dtype)
    (err,) = torch.autograd.grad((weight * on_wrong).sum() + rows, opacity)
    return mass[0].detach().cpu(), err[0].detach().cpu()


@torch.no_grad()
def leave_one_out_worth(sq: Superquadrics, grid: GridSpec, threshold: float, target: torch.Tensor,
                        valid: torch.Tensor | None) -> torch.Tensor:
    """``(P,)`` what each primitive of scene 0 is worth to the prediction: the voxels it alone
    keeps occupied that are occupied in ``target`` (classes 1..16), minus those it alone keeps
    occupied that are empty there (17); noise and voxels outside ``valid`` count 0.

    Removing primitive ``i`` changes a voxel's free probability exactly, ``1 - p' = (1 - p) /
    (1 - q_i)`` (opacity plays no part in ``p_occ``), and the voxel stays predicted occupied
    while ``p' * s > 1 - p'``, ``s`` its largest class probability (the argmax of ``probs``; ``s``
    taken as unchanged). The pairs are those the mixture op evaluates (the twin's
    :func:`~quadtk.ops.reference.contributing_pairs`). A primitive fully overlapped by others,
    or covering only voxels still predicted empty, is worth 0; one that only adds false
    positives is worth less.
    """
    from ..core.superquadrics import world_to_local
    from ..ops.reference import Q_CAP, contributing_pairs
    from ..ops.support import plan_support

    sq = sq.map(lambda t: t[:1])
    out = superquadric_mixture(sq, grid, threshold=threshold, check=False, compact=True)
    occ = out.occupancy[0].reshape(-1)
    smax = torch.full_like(occ, 1.0 / out.num_classes)  # largest class share: uniform, or listed
    smax[out.sem_index] = out.sem.amax(1)
    smax = smax.clamp(1e-6, 1.0)
    log_free = out.log_free[0].reshape(-1)
    limit = torch.log(smax / (1.0 + smax))  # occupied while log(1 - p) < log(s / (1 + s))
    occupied = log_free < limit
    t = target.to(occ.device).reshape(-1)
    sign = torch.where((t >= 1) & (t <= 16), 1.0, torch.where(t == EMPTY, -1.0, 0.0)).to(occ.dtype)
    if valid is not None:
        sign = sign * valid.to(occ.device).reshape(-1)
    rot = world_to_local(sq.quats)
    plan = plan_support(sq.means, rot, sq.scales, sq.eps1, grid, threshold, eps2=sq.eps2)
    worth = torch.zeros(sq.num_primitives, dtype=occ.dtype, device=occ.device)
    for pi, vi, q in contributing_pairs(sq.means, rot, torch.log(sq.scales), sq.eps1, sq.eps2, plan):
        without = log_free[vi] - torch.log1p(-q.clamp_max(Q_CAP))
        lost = occupied[vi] & (without >= limit[vi])
        worth.index_add_(0, pi, sign[vi] * lost)
    return worth.cpu()


def mispredicted(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(wrong, missed)`` ``(X, Y, Z)`` masks: the voxels (noise and those outside ``valid`` left
    out) predicted other than ``target``, and among them those occupied in ``target`` (1..16)."""
    wrong = (pred != target) & (target != 0)
    if valid is not None:
        wrong &= valid
    return wrong, wrong & (target >= 1) & (target <= 16)


def split_halves(sq: Superquadrics, parents: torch.Tensor, scale_min: float) -> tuple[Superquadrics, Superquadrics]:
    """The two halves of primitives ``parents`` of scene 0, split along their longest axis
    (:func:`quadtk.core.split_longest_axis`): half the extent on that axis (at least
    ``scale_min``), centres offset by half of it, the first towards ``+r_j``, the second ``-r_j``."""
    chosen = sq.select(parents)
    side = torch.ones(chosen.means.shape[:2], dtype=torch.int64, device=chosen.device)
    return split_longest_axis(chosen, side, scale_min), split_longest_axis(chosen, -side, scale_min)


def reseed(missed: torch.Tensor, target: torch.Tensor, grid: GridSpec, num: int, cfg: FitConfig, seed: int,
           dtype: torch.dtype) -> Superquadrics:
    """``(1, num)`` new primitives over the ``missed`` voxels of ``target``, placed by the
    initialisation itself (:func:`quadtk.fit.init.initialize` on a grid of only those voxels),
    with opacity :data:`RESEED_OPACITY`."""
    eps = 1.0 if cfg.shape == "gaussian" else cfg.init_eps
    new = initialize(torch.where(missed, target, torch.full_like(target, EMPTY)), grid, num, eps=eps,
                     ranges=cfg.ranges, seed=seed, dtype=dtype)
    return new.replace(opacity=torch.full_like(new.opacity, RESEED_OPACITY))
