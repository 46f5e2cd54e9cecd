"""Occupancy losses on the mixture's 18-class probabilities (DESIGN.md §5).

- :func:`occupancy_nll`: class-weighted negative log-likelihood of ``log(clamp(P, 1e-6, 1 - 1e-6))``.
- :func:`lovasz_softmax`: the Lovász extension of the per-class Jaccard loss (Berman et al.,
  2018), averaged over the classes present in the ground truth.
- :func:`head_loss`: the reference network's loss, ``10 * NLL + Lovász`` with the Lovász term
  on non-empty ground-truth voxels only (it never sees false positives in empty space).
- :func:`fit_loss`: the default for fitting: ``NLL + Lovász`` over every non-noise voxel,
  empty included, so false positives around objects are penalised as much as misses.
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
    logp = torch.log(probs.clamp(PROB_EPS, 1 - PROB_EPS))
    keep = target != NOISE
    if valid is not None:
        keep = keep & valid
    logp, t = logp[keep], target[keep]
    if t.numel() == 0:
        return probs.sum() * 0
    w = torch.ones(probs.shape[1], dtype=probs.dtype, device=probs.device) if weights is None else weights
    picked = -logp.gather(1, t[:, None])[:, 0]
    wt = w[t]
    return (picked * wt).sum() / wt.sum()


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


def flatten(probs: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None):
    """``(B, C, X, Y, Z)`` probabilities and ``(B, X, Y, Z)`` labels → ``(N, C)``, ``(N,)``, valid."""
    C = probs.shape[1]
    p = probs.permute(0, 2, 3, 4, 1).reshape(-1, C)
    t = target.reshape(-1).long()
    valid = None if mask is None else mask.reshape(-1).bool()
    return p, t, valid


def head_loss(probs, target, mask=None, weights=None) -> torch.Tensor:
    """The reference head loss: ``10 * weighted NLL + Lovász on non-empty ground truth``."""
    p, t, valid = flatten(probs, target, mask)
    w = weights if weights is not None else torch.tensor(REFERENCE_CLASS_WEIGHTS, dtype=p.dtype, device=p.device)
    nll = occupancy_nll(p, t, w, valid)
    keep = (t != NOISE) & (t != EMPTY)
    if valid is not None:
        keep = keep & valid
    return 10.0 * nll + lovasz_softmax(p[keep], t[keep])


def fit_loss(probs, target, mask=None, weights=None, skip_below: float = 1e-3) -> torch.Tensor:
    """The fitting loss: ``weighted NLL + Lovász over every non-noise voxel, empty included``."""
    p, t, valid = flatten(probs, target, mask)
    w = weights if weights is not None else torch.tensor(REFERENCE_CLASS_WEIGHTS, dtype=p.dtype, device=p.device)
    nll = occupancy_nll(p, t, w, valid)
    keep = t != NOISE
    if valid is not None:
        keep = keep & valid
    return nll + lovasz_softmax(p[keep], t[keep], skip_below=skip_below)


LOSSES = {"fit": fit_loss, "head": head_loss}
assert NUM_CLASSES == 18
