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

from dataclasses import dataclass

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


def balanced_class_weights(target: torch.Tensor, valid: torch.Tensor | None = None, empty: float = 1.0,
                           clip: tuple[float, float] = (1.0, 8.0)) -> torch.Tensor:
    """``(18,)`` frequency-balanced NLL weights of one ground truth (design §8.4).

    Each semantic class 1..16 present in ``target[valid]`` weighs ``sqrt(median count / count)``
    clipped to ``clip`` (the median over the present classes), so a rare, small class (a cone, a
    pedestrian) weighs up to ``clip[1]`` times a road; absent classes and noise weigh 1, empty
    ``empty``.

    Example:
        >>> t = torch.tensor([1] * 1 + [4] * 25 + [11] * 100 + [17] * 1000)
        >>> w = balanced_class_weights(t, empty=0.5)
        >>> [round(float(w[c]), 2) for c in (1, 4, 11, 17)]
        [5.0, 1.0, 1.0, 0.5]
    """
    t = target if valid is None else target[valid]
    counts = torch.bincount(t.reshape(-1).long(), minlength=NUM_CLASSES).double()
    w = torch.ones(NUM_CLASSES, dtype=torch.float64, device=counts.device)
    sem = counts[1:EMPTY]
    present = sem > 0
    if present.any():
        med = sem[present].median()
        w[1:EMPTY] = torch.where(present, (med / sem.clamp_min(1)).sqrt().clamp(*clip), torch.ones_like(sem))
    w[EMPTY] = empty
    return w.float()


def picked_nll(picked: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Class-weighted mean of ``-log(clamp(picked))``: ``picked`` ``(K,)`` the probabilities of the
    target classes ``target`` ``(K,)``, ``weights`` ``(C,)`` per class."""
    num, den = _weighted_nll_sums(picked, weights[target])
    return num / den


def _weighted_nll_sums(picked: torch.Tensor, wt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``sum(wt * -log(clamp(picked)))`` and ``sum(wt)``."""
    return (-torch.log(picked.clamp(PROB_EPS, 1 - PROB_EPS)) * wt).sum(), wt.sum()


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


@dataclass(frozen=True)
class LossTarget:
    """A ground truth prepared once for many loss calls (a fit calls the loss every iteration).

    Attributes:
        labels: ``(N,)`` int64 flat labels; valid: ``(N,)`` bool, the voxels that count (not
        noise, inside the mask); occupied: ``(N,)`` bool, valid and not empty; empty: ``(N,)``
        bool, valid and empty; n_valid: how many voxels count; occupied_index: the flat
        indices of the occupied voxels (increasing).
    """

    labels: torch.Tensor
    valid: torch.Tensor
    occupied: torch.Tensor
    empty: torch.Tensor
    n_valid: int
    occupied_index: torch.Tensor

    @classmethod
    def of(cls, target, mask: torch.Tensor | None = None) -> "LossTarget":
        """From ``(B, X, Y, Z)`` labels and an optional bool mask of the same shape; a
        ``LossTarget`` is returned as it is (``mask`` must then be None)."""
        if isinstance(target, LossTarget):
            if mask is not None:
                raise ValueError("a LossTarget already holds its mask")
            return target
        t = target.reshape(-1).long()
        valid = t != NOISE
        if mask is not None:
            valid = valid & mask.reshape(-1).bool()
        not_empty = t != EMPTY
        occupied = valid & not_empty
        return cls(t, valid, occupied, valid & ~not_empty, int(valid.sum()), torch.nonzero(occupied).reshape(-1))


def _per_voxel(out, target, mask: torch.Tensor | None):
    """The :class:`LossTarget` and flat ``(N,)`` log_free and occupancy; class probabilities
    come from ``out.probs_at`` / ``out.prob_of`` for the voxels needed."""
    return LossTarget.of(target, mask), out.log_free.reshape(-1), out.occupancy.reshape(-1)


def _weights(weights, like):
    if weights is None:
        return torch.tensor(REFERENCE_CLASS_WEIGHTS, dtype=like.dtype, device=like.device)
    return weights


def _nll(pick, ta, rest_nll, n_valid, w):
    """Weighted NLL over every valid voxel. ``pick`` ``(M,)`` are the probabilities of the target
    classes ``ta`` at the active voxels; the other ``n_valid - M`` valid voxels are empty with
    (almost) no occupancy, and ``rest_nll`` is the sum of their ``-log P_empty`` (a tensor or 0)."""
    num, den = _weighted_nll_sums(pick, w[ta])
    n_rest = n_valid - ta.numel()
    num = num + w[EMPTY] * rest_nll
    den = den + w[EMPTY] * n_rest
    return num / den.clamp_min(1e-12), n_rest


def lovasz_softmax_batched(probs: torch.Tensor, target: torch.Tensor, classes: list[int],
                           extra_fg: dict[int, float] | None = None, skip_below: float = 0.0) -> torch.Tensor:
    """Lovász-softmax over ``(C, N)`` probabilities for several classes with one sort.

    For each class, items with an error below ``skip_below`` are left out of its sort (they
    would add at most that much each); ``extra_fg[c]`` foreground voxels of class c not in
    ``probs`` at all (error ~0) still count in its Jaccard index. All classes' items are
    sorted together by (class, descending error) and the Jaccard increments are computed
    with segmented cumulative sums (:func:`_lovasz_items`).
    """
    K, N = len(classes), probs.shape[1]
    cls = torch.tensor(classes, device=probs.device)
    fg = (target[None, :] == cls[:, None]).reshape(-1)  # (K * N,) flat: 1-D gathers are cheap
    err = (fg.to(probs.dtype).reshape(K, N) - probs.index_select(0, cls)).abs().reshape(-1)
    lin = torch.nonzero(err.detach() >= skip_below).reshape(-1)
    if lin.numel() == 0:
        return probs.sum() * 0
    total = fg.reshape(K, N).sum(1).to(probs.dtype)
    if extra_fg:
        total = total + torch.tensor([extra_fg.get(c, 0.0) for c in classes], dtype=probs.dtype, device=probs.device)
    return _lovasz_items(err.index_select(0, lin), fg.index_select(0, lin).to(probs.dtype), lin // N, total)


def _lovasz_items(e: torch.Tensor, f: torch.Tensor, kk: torch.Tensor, total: torch.Tensor) -> torch.Tensor:
    """The Lovász-softmax of items given as errors ``e`` ``(L,)``, foreground flags ``f``
    ``(L,)`` and class positions ``kk`` ``(L,)`` in ``0..K-1``, with ``total`` ``(K,)`` foreground
    voxels per class (items or not); the mean over the classes that have items."""
    K = total.numel()
    order = _class_then_error_order(e.detach(), kk)
    e, f, kk = e.index_select(0, order), f.index_select(0, order), kk.index_select(0, order)
    counts = torch.bincount(kk, minlength=K)
    start = torch.cumsum(counts, 0) - counts
    cf = torch.cumsum(f, 0)
    first = start.clamp_max(cf.numel() - 1)
    cf = cf - (cf[first] - f[first])[kk]  # within-class
    pos = torch.arange(kk.numel(), device=e.device) - start[kk] + 1
    tk = total[kk]
    jac = 1.0 - (tk - cf) / (tk + (pos - cf)).clamp_min(1e-12)
    prev = torch.cat([jac.new_zeros(1), jac[:-1]])
    prev = torch.where(pos == 1, torch.zeros_like(prev), prev)
    per_class = torch.zeros(K, dtype=e.dtype, device=e.device).index_add(0, kk, e * (jac - prev))
    return per_class[counts > 0].mean()


def _class_then_error_order(e: torch.Tensor, kk: torch.Tensor) -> torch.Tensor:
    """Permutation sorting items by class ``kk``, then by descending error ``e >= 0``; equal
    errors stay in item order. In float32 one integer sort does it (the bits of a
    non-negative float are ordered like the float), several times faster than a float sort."""
    if e.dtype == torch.float32:
        bits = e.view(torch.int32).to(torch.int64)
        return torch.argsort((kk.to(torch.int64) << 32) | (0x7FFFFFFF - bits), stable=True)
    order = torch.argsort(e, descending=True, stable=True)
    return order.index_select(0, torch.argsort(kk.index_select(0, order), stable=True))


def head_loss(out, target, mask=None, weights=None) -> torch.Tensor:
    """The reference head loss: ``10 * weighted NLL + Lovász on non-empty ground truth``.

    Args:
        out: a :class:`quadtk.ops.MixtureOutput` with ``probs`` (B, 18, X, Y, Z).
        target: ``(B, X, Y, Z)`` labels (or a :class:`LossTarget`); mask: optional ``(B, X, Y, Z)`` bool.
    """
    tg, _, occ = _per_voxel(out, target, mask)
    t, valid = tg.labels, tg.valid
    w = _weights(weights, occ)
    vidx = torch.nonzero(valid).reshape(-1)
    if vidx.numel() == 0:
        return out.occupancy.sum() * 0
    tv = t[vidx]
    # only the target class's probability enters: no (C + 1, N) tensor is made
    nll = picked_nll(out.prob_of(vidx, tv), tv, w)
    idx = torch.nonzero(tg.occupied).reshape(-1)
    if idx.numel() == 0:
        return 10.0 * nll
    tk = t[idx]
    classes = torch.nonzero(torch.bincount(tk, minlength=NUM_CLASSES)).reshape(-1).tolist()
    return 10.0 * nll + lovasz_softmax_batched(out.probs_at(idx), tk, classes)


def _sharpening(occ_a: torch.Tensor, log_free_a: torch.Tensor, k: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ratio, free)`` of :func:`sharpen`: the factor ``p'/p_occ`` of the class probabilities
    and the sharpened ``P'_empty = 1 - p'``, both ``(M,)``."""
    if k == 1.0:
        return torch.ones_like(occ_a), 1.0 - occ_a
    log_p = torch.log(occ_a.clamp_min(1e-12))
    z = log_p - log_free_a  # logit(p_occ)
    log_p2 = -torch.nn.functional.softplus(-k * z)
    return torch.exp(log_p2 - log_p), 1.0 - torch.exp(log_p2)


def sharpen(probs_a: torch.Tensor, occ_a: torch.Tensor, log_free_a: torch.Tensor, k: float) -> torch.Tensor:
    """Sharpen the occupancy of ``(C+1, M)`` probabilities: ``p' = sigmoid(k * logit(p_occ))``.

    The class split of the occupied part is kept (``P'_c = P_c p'/p_occ``) and ``P'_empty = 1 -
    p'``. The decision ``p_occ > 0.5`` is unchanged, but the losses see a profile ``k`` times
    steeper in log-odds, so their optimum moves towards the argmax optimum.
    """
    if k == 1.0:
        return probs_a
    ratio, free = _sharpening(occ_a, log_free_a, k)
    return torch.cat([probs_a[:-1] * ratio[None], free[None]], dim=0)


def fit_loss(out, target, mask=None, weights=None, active_above: float = 1e-3, skip_below: float = 1e-2,
             sharpness: float = 1.0) -> torch.Tensor:
    """The fitting loss: ``NLL + Lovász over every non-noise voxel, empty included``.

    The NLL is unweighted unless ``weights`` are given (the fitter passes frequency-balanced
    ones by default); the reference weights give empty 0.5, which makes a false positive half
    as costly as a miss and grows halos around every object. With
    ``sharpness > 1`` both terms see :func:`sharpen`-ed probabilities.

    Only *active* voxels — occupied in the ground truth, or with predicted occupancy of at
    least ``active_above`` (from sharpness 2 on: whose sharpened occupancy is at least that of
    ``active_above`` at sharpness 2, ~1e-6) — are gathered; every other valid voxel is empty
    with (almost) no predicted occupancy: it enters the NLL through ``log_free`` (below
    sharpness 2; from 2 on its term is below ~1e-6 and left out) and the Lovász term as
    foreground of ``empty`` with an error below ``active_above``. In the Lovász sort, items
    with an error below ``skip_below`` are left out (each would add less than that).

    The graph holds only what the value depends on: one probability per active voxel for the
    NLL and one per Lovász item (gathered with ``out.prob_of``); the items are picked without
    gradient from the active voxels' class rows (``out.class_rows``).
    """
    tg = LossTarget.of(target, mask)
    t = tg.labels
    # the voxels some primitive reaches; every other one has occupancy 0 and log_free 0
    touched, lf_t, _, occ_t, slot = out.touched()
    dtype, device = occ_t.dtype, occ_t.device
    w = torch.ones(NUM_CLASSES, dtype=dtype, device=device) if weights is None else weights
    with torch.no_grad():
        faint_t = tg.empty.index_select(0, touched) & (occ_t < _active_occupancy(active_above, sharpness))
        act = torch.nonzero(tg.valid.index_select(0, touched) & ~faint_t).reshape(-1)  # rows of touched
        occ_i = tg.occupied_index
        untouched = occ_i.index_select(0, torch.nonzero(slot.index_select(0, occ_i) < 0).reshape(-1))
    # the active voxels: the touched ones that are occupied in the ground truth or have some
    # occupancy, then the occupied ones no primitive reaches (occupancy 0: constant terms)
    idx = torch.cat([touched.index_select(0, act), untouched])
    zeros = torch.zeros(untouched.numel(), dtype=dtype, device=device)
    # inactive (empty, little occupancy) voxels: -log(1 - p') with p' = sigmoid(k logit p).
    # Unsharpened that is -log_free, summed exactly (0 where no primitive reaches); from k >= 2 on
    # p' is below (active_above / (1 - active_above))^2 ~ 1e-6 per voxel, and they are left out.
    # In between, the voxels no primitive reaches add softplus(k log 1e-12) < 1e-14 each: left out.
    if sharpness < 2.0:
        fi = torch.nonzero(faint_t).reshape(-1)
        lf_f = lf_t.index_select(0, fi)
        if sharpness == 1.0:
            rest = -lf_f
        else:
            rest = torch.nn.functional.softplus(sharpness * (torch.log(occ_t.index_select(0, fi).clamp_min(1e-12)) - lf_f))
        rest_nll = rest.sum()
    else:
        rest_nll = 0.0
    ta = t.index_select(0, idx)
    occ_a = torch.cat([occ_t.index_select(0, act), zeros])
    ratio, free = _sharpening(occ_a, torch.cat([lf_t.index_select(0, act), zeros]), sharpness)

    def sharpened(m: torch.Tensor, c: torch.Tensor) -> torch.Tensor:  # P'_c at active voxels m
        return torch.where(c == EMPTY, free.index_select(0, m), out.prob_of(idx.index_select(0, m), c) * ratio.index_select(0, m))

    n_active = idx.numel()
    n_rest = tg.n_valid - n_active
    if n_active == 0:
        return _nll(occ_a, ta, rest_nll, tg.n_valid, w)[0]
    classes = torch.nonzero(torch.bincount(ta, minlength=NUM_CLASSES)).reshape(-1).tolist()
    if EMPTY not in classes and n_rest:
        classes.append(EMPTY)
    cls = torch.tensor(classes, device=idx.device)
    with torch.no_grad():  # the Lovász items: (voxel, class) pairs with an error >= skip_below
        mm, kk = _lovasz_candidates(out.class_rows(idx), occ_a * ratio, free, ta, cls, skip_below)
    c = cls.index_select(0, kk)
    # one gather for the NLL's probabilities (every active voxel's own class) and the Lovász items'
    everyone = torch.arange(n_active, device=idx.device)
    picked = sharpened(torch.cat([everyone, mm]), torch.cat([ta, c]))
    nll, _ = _nll(picked[:n_active], ta, rest_nll, tg.n_valid, w)
    if mm.numel() == 0:
        return nll + occ_t.sum() * 0
    f = (ta.index_select(0, mm) == c).to(dtype)
    e = (f - picked[n_active:]).abs()
    total = torch.bincount(ta, minlength=NUM_CLASSES).index_select(0, cls).to(dtype)
    total = total + (cls == EMPTY).to(dtype) * float(n_rest)
    return nll + _lovasz_items(e, f, kk, total)


def _active_occupancy(active_above: float, k: float) -> float:
    """The occupancy from which a ground-truth-empty voxel is active in :func:`fit_loss`:
    ``active_above`` below sharpness 2; from 2 on, the occupancy whose sharpened value equals
    that of ``active_above`` at sharpness 2 (odds ``(a / (1 - a))^(2 / k)``), so the voxels
    left out stay below the same ~1e-6 as k grows while fewer are gathered."""
    if k < 2.0:
        return active_above
    odds = (active_above / (1.0 - active_above)) ** (2.0 / k)
    return odds / (1.0 + odds)


def _lovasz_candidates(rows, scale, free, ta, cls, skip_below):
    """``(mm, kk)``: the active voxels and class positions (in ``cls``) whose sharpened
    probability is off the target by at least ``skip_below`` (within each class in voxel order,
    which :func:`_lovasz_items` keeps for equal errors). ``rows``
    ``(M, C)`` are the class distributions, ``scale`` ``(M,)`` the sharpened occupancy
    (``P'_c = rows[:, c] * scale``), ``free`` ``(M,)`` ``P'_empty``, ``ta`` ``(M,)`` the targets."""
    M, C = rows.shape
    pos = torch.full((NUM_CLASSES,), -1, dtype=torch.long, device=cls.device)
    pos[cls] = torch.arange(cls.numel(), device=cls.device)
    present = pos[:C] >= 0
    P = (rows * scale[:, None]).reshape(-1)  # (M * C,)
    picked = (P >= skip_below).reshape(M, C) & present
    picked = picked.reshape(-1)
    own = torch.nonzero(ta < C).reshape(-1)  # a voxel's own class: the error is 1 - P there
    flat = own * C + ta.index_select(0, own)
    picked.index_copy_(0, flat, (1.0 - P.index_select(0, flat)) >= skip_below)
    lin = torch.nonzero(picked).reshape(-1)
    mm, kk = lin // C, pos.index_select(0, lin % C)
    if bool((cls == EMPTY).any()):
        errs = torch.where(ta == EMPTY, 1.0 - free, free)
        me = torch.nonzero(errs >= skip_below).reshape(-1)
        mm = torch.cat([mm, me])
        kk = torch.cat([kk, pos[EMPTY].expand(me.numel())])
    return mm, kk


LOSSES = {"fit": fit_loss, "head": head_loss}
"""The loss kinds by name: what ``fit.loss.kind`` and ``model.head.loss_kind`` choose."""
LOSS_KINDS = tuple(LOSSES)
