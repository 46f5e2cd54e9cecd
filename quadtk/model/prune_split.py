"""Pruning-and-splitting: move the primitives that contribute least to where the largest ones are.

The rule, per scene (so a batch never mixes scenes), with P kept constant:

1. **prune** the ``k`` primitives with the smallest score: ``volume`` (the superquadric's own
   volume ``V = 2 s_x s_y s_z eps1 eps2 B(eps1/2 + 1, eps1) B(eps2/2, eps2/2)``, the volume
   inside ``f <= 1``: :func:`quadtk.core.superquadric_volume`) or ``opacity_volume`` (``a V``: how much evidence it can add to the
   class vote);
2. **split** the ``k`` largest by volume among the others into two halves along their longest
   local axis ``j``: both keep every attribute except ``s_j``, which is halved, and the means,
   moved to ``m ± (s_j / 2) r_j`` (``r_j`` the axis in world coordinates), so the two halves
   cover the parent's extent along ``j`` (:func:`quadtk.core.split_longest_axis`). The first half
   stays in the parent's slot, the second takes a pruned slot; both take the parent's instance
   feature.

``k`` is capped at ``P // 2``. The step is a gather: gradients flow to every surviving and
split primitive's attributes and features; the choice itself is not differentiable.
"""

from __future__ import annotations

import torch

from ..core.superquadrics import Superquadrics, split_longest_axis, superquadric_volume
from .config import PRUNE_CRITERIA


def prune_scores(sq: Superquadrics, criterion: str) -> torch.Tensor:
    """``(B, P)`` scores; the smallest are pruned."""
    if criterion not in PRUNE_CRITERIA:
        raise ValueError(f"criterion must be one of {PRUNE_CRITERIA}, got {criterion!r}")
    v = superquadric_volume(sq.scales, sq.eps1, sq.eps2)
    return v if criterion == "volume" else sq.opacity * v


@torch.no_grad()
def plan_prune_split(sq: Superquadrics, k: int, criterion: str = "opacity_volume"):
    """Which slots take which parent: ``source (B, P)`` int64 parent index per slot and
    ``side (B, P)`` in ``{-1, 0, +1}`` (0: unchanged; -1 / +1: first / second half of a split)."""
    B, P = sq.means.shape[:2]
    k = min(int(k), P // 2)
    source = torch.arange(P, device=sq.device).expand(B, P).clone()
    side = torch.zeros(B, P, dtype=torch.int64, device=sq.device)
    if k <= 0:
        return source, side
    score = prune_scores(sq, criterion)
    pruned = torch.topk(score, k, dim=1, largest=False, sorted=True).indices  # (B, k)
    volume = superquadric_volume(sq.scales, sq.eps1, sq.eps2).clone()
    volume.scatter_(1, pruned, float("-inf"))
    parents = torch.topk(volume, k, dim=1, largest=True, sorted=True).indices  # (B, k)
    source.scatter_(1, pruned, parents)
    side.scatter_(1, parents, -1)
    side.scatter_(1, pruned, 1)
    return source, side


def apply_prune_split(sq: Superquadrics, feats: torch.Tensor, source: torch.Tensor, side: torch.Tensor):
    """Gather the primitives of a plan (:func:`plan_prune_split`) and halve the split ones.

    Returns ``(superquadrics, features)`` of the same shapes as the inputs.
    """
    gather = lambda t: torch.gather(t, 1, source.view(*source.shape, *([1] * (t.dim() - 2))).expand(*source.shape, *t.shape[2:]))  # noqa: E731
    return split_longest_axis(sq.map(gather), side), gather(feats)


def prune_and_split(sq: Superquadrics, feats: torch.Tensor, k: int, criterion: str = "opacity_volume"):
    """Prune the ``k`` least contributing primitives of each scene and split the ``k`` largest
    (module docstring). Returns ``(superquadrics, features, (source, side))``."""
    source, side = plan_prune_split(sq, k, criterion)
    new, f = apply_prune_split(sq, feats, source, side)
    return new, f, (source, side)
