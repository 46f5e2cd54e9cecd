"""Occupancy losses on the mixture's 18-class probabilities (docs/design.md §8).

- :func:`occupancy_nll`: class-weighted negative log-likelihood of ``log(clamp(P, 1e-6, 1 - 1e-6))``.
- :func:`lovasz_softmax`: the Lovász extension of the per-class Jaccard loss (Berman et al.,
  2018), averaged over the classes present in the ground truth.
- :func:`head_loss`: the reference network's loss, ``10 * NLL + Lovász`` with the Lovász term
  on non-empty ground-truth voxels only (it never sees false positives in empty space).
- :func:`fit_loss`: the default for fitting: unweighted ``NLL + Lovász`` over every non-noise
  voxel, empty included, so false positives around objects are penalised as much as misses.
"""

from __future__ import annotations

import torch

from .core.classes import EMPTY, NOISE, NUM_CLASSES, REFERENCE_CLASS_WEIGHTS

PROB_EPS = 1e-6


def occupancy_nll(probs: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None,
                  valid: torch.Tensor | None = None) -> torch.Tensor:
    """Class-weighted NLL.

    Args:
        probs: ``(N, C)`` probabilities; target: ``(N,)`` labels in 0..C-1; weights: ``(C,)``;
        valid: ``(N,)`` bool, voxels that count (noise is always left out).
    """
    keep = target != NOISE
    if valid is not None:
        keep = keep & valid
    idx = torch.nonzero(keep).reshape(-1)
    if idx.numel() == 0:
        return probs.sum() * 0
    t = target[idx]
    # only the target class's probability enters: gather it first (no (N, C) temporaries)
    w = torch.ones(probs.shape[1], dtype=probs.dtype, device=probs.device) if weights is None else weights
    return picked_nll(probs[idx, t], t, w)


def picked_nll(picked: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Class-weighted mean of ``-log(clamp(picked))``: ``picked`` ``(K,)`` the probabilities of the
    target classes ``target`` ``(K,)``, ``weights`` ``(C,)`` per class."""
    wt = weights[target]
    return (-torch.log(picked.clamp(PROB_EPS, 1 - PROB_EPS)) * wt).sum() / wt.sum()


def _lovasz_grad(fg_sorted: torch.Tensor, total_fg: torch.Tensor) -> torch.Tensor:
    inter = total_fg - fg_sorted.cumsum(0)
    union = total_fg + (1 - fg_sorted).cumsum(0)
    jac = 1.0 - inter / union.clamp_min(1e-12)
    if jac.numel() > 1:
        jac = torch.cat([jac[:1], jac[1:] - jac[:-1]])
    return jac


def lovasz_softmax(probs: torch.Tensor, target: torch.Tensor, classes: list[int] | None = None,
                   skip_below: float = 0.0) -> torch.Tensor:
    """Lovász-softmax over ``(N, C)`` probabilities and ``(N,)`` labels (all rows count).

    Args:
        classes: classes to average over; default those present in ``target``.
        skip_below: rows whose error for a class is below this are left out of that class's
            sort (their contribution is at most ``skip_below`` each; the foreground count still
            includes them). ``0`` is the exact loss.
    """
    if target.numel() == 0:
        return probs.sum() * 0
    if classes is None:
        classes = torch.unique(target).tolist()
    losses = []
    for c in classes:
        fg = (target == c).to(probs.dtype)
        err = (fg - probs[:, c]).abs()
        total = fg.sum()
        if skip_below > 0:
            sel = err >= skip_below
            err, fg = err[sel], fg[sel]
        if err.numel() == 0:
            continue
        err_sorted, order = torch.sort(err, descending=True)
        losses.append(torch.dot(err_sorted, _lovasz_grad(fg[order], total)))
    if not losses:
        return probs.sum() * 0
    return torch.stack(losses).mean()


def _per_voxel(out, target: torch.Tensor, mask: torch.Tensor | None):
    """Flat ``(N,)`` labels, log_free, occupancy and valid (not noise, inside ``mask``) voxels;
    class probabilities come from ``out.probs_at`` / ``out.prob_of`` for the voxels needed."""
    t = target.reshape(-1).long()
    valid = t != NOISE
    if mask is not None:
        valid = valid & mask.reshape(-1).bool()
    return t, out.log_free.reshape(-1), out.occupancy.reshape(-1), valid


def _weights(weights, like):
    if weights is None:
        return torch.tensor(REFERENCE_CLASS_WEIGHTS, dtype=like.dtype, device=like.device)
    return weights


def _nll(pa, t, rest_nll, valid, idx, w):
    """Weighted NLL over every valid voxel. ``pa`` ``(C, M)`` are the probabilities of the active
    voxels ``idx`` (a subset of ``valid``); the other valid voxels are empty with (almost) no
    occupancy, and ``rest_nll`` is the sum of their ``-log P_empty`` (a tensor or 0)."""
    ta = t[idx]
    pick = pa.gather(0, ta[None])[0]
    num = (w[ta] * -torch.log(pick.clamp(PROB_EPS, 1 - PROB_EPS))).sum()
    n_rest = int(valid.sum()) - idx.numel()
    num = num + w[EMPTY] * rest_nll
    den = w[ta].sum() + w[EMPTY] * n_rest
    return num / den.clamp_min(1e-12), n_rest


def lovasz_softmax_batched(probs: torch.Tensor, target: torch.Tensor, classes: list[int],
                           extra_fg: dict[int, float] | None = None, skip_below: float = 0.0) -> torch.Tensor:
    """Lovász-softmax over ``(C, N)`` probabilities for several classes with one sort.

    For each class, items with an error below ``skip_below`` are left out of its sort (they
    would add at most that much each); ``extra_fg[c]`` foreground voxels of class c not in
    ``probs`` at all (error ~0) still count in its Jaccard index. All classes' items are
    sorted together by (class, descending error) and the Jaccard increments are computed
    with segmented cumulative sums.
    """
    K, N = len(classes), probs.shape[1]
    cls = torch.tensor(classes, device=probs.device)
    fg = (target[None, :] == cls[:, None]).reshape(-1)  # (K * N,) flat: 1-D gathers are cheap
    err = (fg.to(probs.dtype).reshape(K, N) - probs.index_select(0, cls)).abs().reshape(-1)
    lin = torch.nonzero(err.detach() >= skip_below).reshape(-1)
    if lin.numel() == 0:
        return probs.sum() * 0
    key = (lin // N).double() * 2.0 + (1.0 - err.detach().index_select(0, lin).double())
    lin = lin.index_select(0, torch.argsort(key))  # by class, then by descending error
    kk = lin // N
    e, f = err.index_select(0, lin), fg.index_select(0, lin).to(probs.dtype)
    counts = torch.bincount(kk, minlength=K)
    start = torch.cumsum(counts, 0) - counts
    cf = torch.cumsum(f, 0)
    cf = cf - (cf[start.clamp_max(cf.numel() - 1)] - f[start.clamp_max(cf.numel() - 1)])[kk]  # within-class
    pos = torch.arange(kk.numel(), device=probs.device) - start[kk] + 1
    total = fg.reshape(K, N).sum(1).to(probs.dtype)
    if extra_fg:
        total = total + torch.tensor([extra_fg.get(c, 0.0) for c in classes], dtype=probs.dtype, device=probs.device)
    tk = total[kk]
    jac = 1.0 - (tk - cf) / (tk + (pos - cf)).clamp_min(1e-12)
    prev = torch.cat([jac.new_zeros(1), jac[:-1]])
    prev = torch.where(pos == 1, torch.zeros_like(prev), prev)
    per_class = torch.zeros(K, dtype=probs.dtype, device=probs.device).index_add(0, kk, e * (jac - prev))
    present = counts > 0
    return per_class[present].mean()


def head_loss(out, target, mask=None, weights=None) -> torch.Tensor:
    """The reference head loss: ``10 * weighted NLL + Lovász on non-empty ground truth``.

    Args:
        out: a :class:`quadtk.ops.MixtureOutput` with ``probs`` (B, 18, X, Y, Z).
        target: ``(B, X, Y, Z)`` labels; mask: optional ``(B, X, Y, Z)`` bool.
    """
    t, _, occ, valid = _per_voxel(out, target, mask)
    w = _weights(weights, occ)
    vidx = torch.nonzero(valid).reshape(-1)
    if vidx.numel() == 0:
        return out.occupancy.sum() * 0
    tv = t[vidx]
    # only the target class's probability enters: no (C + 1, N) tensor is made
    nll = picked_nll(out.prob_of(vidx, tv), tv, w)
    idx = torch.nonzero(valid & (t != EMPTY)).reshape(-1)
    if idx.numel() == 0:
        return 10.0 * nll
    tk = t[idx]
    classes = torch.nonzero(torch.bincount(tk, minlength=NUM_CLASSES)).reshape(-1).tolist()
    return 10.0 * nll + lovasz_softmax_batched(out.probs_at(idx), tk, classes)


def sharpen(probs_a: torch.Tensor, occ_a: torch.Tensor, log_free_a: torch.Tensor, k: float) -> torch.Tensor:
    """Sharpen the occupancy of ``(C+1, M)`` probabilities: ``p' = sigmoid(k * logit(p_occ))``.

    The class split of the occupied part is kept (``P'_c = P_c p'/p_occ``) and ``P'_empty = 1 -
    p'``. The decision ``p_occ > 0.5`` is unchanged, but the losses see a profile ``k`` times
    steeper in log-odds, so their optimum moves towards the argmax optimum.
    """
    if k == 1.0:
        return probs_a
    log_p = torch.log(occ_a.clamp_min(1e-12))
    z = log_p - log_free_a  # logit(p_occ)
    log_p2 = -torch.nn.functional.softplus(-k * z)
    p2 = torch.exp(log_p2)
    ratio = torch.exp(log_p2 - log_p)
    return torch.cat([probs_a[:-1] * ratio[None], (1.0 - p2)[None]], dim=0)


def fit_loss(out, target, mask=None, weights=None, active_above: float = 1e-3, skip_below: float = 1e-2,
             sharpness: float = 1.0) -> torch.Tensor:
    """The fitting loss: ``NLL + Lovász over every non-noise voxel, empty included``.

    The NLL is unweighted unless ``weights`` are given (the fitter passes frequency-balanced
    ones by default); the reference weights give empty 0.5, which makes a false positive half
    as costly as a miss and grows halos around every object. With
    ``sharpness > 1`` both terms see :func:`sharpen`-ed probabilities.

    Only *active* voxels — occupied in the ground truth, or with predicted occupancy of at
    least ``active_above`` — are gathered; every other valid voxel is empty with (almost) no
    predicted occupancy: it enters the NLL through ``log_free`` and the Lovász term as
    foreground of ``empty`` with an error below ``active_above``. In the Lovász sort, items
    with an error below ``skip_below`` are left out (each would add less than that).
    """
    t, log_free, occ, valid = _per_voxel(out, target, mask)
    w = torch.ones(NUM_CLASSES, dtype=occ.dtype, device=occ.device) if weights is None else weights
    active = valid & ((t != EMPTY) | (occ >= active_above))
    idx = torch.nonzero(active).reshape(-1)
    # inactive (empty, p_occ < active_above) voxels: -log(1 - p') with p' = sigmoid(k logit p).
    # Unsharpened that is -log_free; from k >= 2 on it is below (active_above / (1 -
    # active_above))^k ~ 1e-6 per voxel, and left out.
    if sharpness < 2.0:
        z = torch.log(occ.clamp_min(1e-12)) - log_free
        rest = torch.nn.functional.softplus(sharpness * z) if sharpness != 1.0 else -log_free
        rest_nll = rest[valid & ~active].sum()
    else:
        rest_nll = 0.0
    pa = sharpen(out.probs_at(idx), occ[idx], log_free[idx], sharpness)
    nll, n_rest = _nll(pa, t, rest_nll, valid, idx, w)
    if idx.numel() == 0:
        return nll
    ta = t[idx]
    classes = torch.nonzero(torch.bincount(ta, minlength=NUM_CLASSES)).reshape(-1).tolist()
    if EMPTY not in classes and n_rest:
        classes.append(EMPTY)
    lov = lovasz_softmax_batched(pa, ta, classes, {EMPTY: float(n_rest)}, skip_below)
    return nll + lov


LOSSES = {"fit": fit_loss, "head": head_loss}
