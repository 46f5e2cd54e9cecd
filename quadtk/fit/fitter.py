"""Fit a semantic superquadric mixture to a voxel grid by gradient descent through the mixture op.

The loop: activate the raw parameters, evaluate :func:`quadtk.superquadric_mixture`, take
the loss against the grid's labels, step Adam. Every ``prune_split.every`` iterations (until
``prune_split.until`` of the run) the primitives are *pruned and split*, keeping P constant:

1. each primitive's mass ``sum_v q_i(v)`` and error mass ``sum_v q_i(v) [v mispredicted]``
   are read off the kernels' backward (gradients with respect to the opacities), and its
   *worth* is counted by leaving it out (:func:`~quadtk.fit.edits.leave_one_out_worth`): the
   voxels occupied in the ground truth that only it keeps predicted occupied, minus the empty
   ones that only it keeps occupied — exact, from ``1 - p' = (1 - p) / (1 - q_i)`` over its
   support pairs;
2. up to ``k = prune_split.fraction * P`` (at least 2 from P = 8 on, at most the number of
   primitives with an error mass over 2 voxels) primitives are removed: first the faded ones
   (opacity below ``PRUNE_OPACITY``), then those worth less than ``PRUNE_MASS`` = half a voxel
   (worth 0: fully overlapped by others, or covering only voxels still predicted empty; below
   0: only false positives), smaller mass first. A primitive that alone predicts one voxel
   right (a traffic cone) is worth 1 and stays; so does one on a thin part. (Why this rule and
   not the mass-based ones before it: docs/design.md §9.5.)
3. half of the freed slots split the worst-fitting primitives (largest error mass) in two
   along their longest axis (two halves of half the extent, offset by half of it:
   :func:`quadtk.core.split_longest_axis`);
4. the other half are re-seeded over the *missed regions* — ground-truth voxels of classes
   1..16 that the fit currently gets wrong — by the initialisation itself
   (:func:`~quadtk.fit.edits.reseed`: :func:`quadtk.fit.init.initialize` on a grid of only
   those voxels): each missed connected region of a class gets at least one primitive where the
   slots allow (largest regions first), sized and oriented to the region, with the region's class.

Adam's moments are reset for every slot that changed. The run stops at ``optim.iters``; or, once
the primitives are frozen, when the predicted labels have stopped changing (at most
``optim.stable_fraction`` of the occupied voxels between ``optim.stable_evals`` consecutive
evaluations), or when the loss has not improved by ``optim.min_improvement`` (relative) for
``optim.patience`` iterations.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import torch

from ..core.grid import GridSpec
from ..core.superquadrics import Superquadrics, deactivate
from ..losses import LOSSES, LossTarget, balanced_class_weights
from ..metrics import OccupancyMetrics, occupancy_metrics
from ..ops import superquadric_mixture
from .auto import fit_auto


from ..parallel import select_device
from .adam import Adam
from .config import FitConfig
from .edits import coverage, leave_one_out_worth, mispredicted, reseed, split_halves
from .init import initialize

PRUNE_MASS = 0.5  # prune primitives worth less than half a voxel (leave_one_out_worth)
PRUNE_OPACITY = 0.1  # ... or below this opacity


@dataclass
class FitResult:
    """What :func:`fit` returns.

    Attributes:
        superquadrics: the fitted primitives ``(1, P)`` (detached, on the CPU).
        metrics: IoU / mIoU / per-class IoU of the final prediction.
        prediction: ``(X, Y, Z)`` uint8 predicted labels.
        history: one dict per evaluation (iteration, loss, iou, miou, seconds).
        iterations: Adam steps taken; seconds: wall time of the fit (initialisation included).
        auto: with ``primitives = "auto"``: the targets, the P chosen, whether it reached them
            and every stage's P, IoU, mIoU, iterations and seconds (:mod:`quadtk.fit.auto`).
        hull_pairs: primitive-voxel pairs the kernels visit for the final primitives: the voxels
            in the axis-aligned hulls of their support boxes (:func:`_count_hull_pairs`), an
            upper bound on the pairs with a contribution and the measure of a fit's cost.
    """

    superquadrics: Superquadrics
    metrics: OccupancyMetrics
    prediction: torch.Tensor
    history: list[dict] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    hull_pairs: int = 0
    stopped: str = "iters"
    auto: dict | None = None

    def summary(self) -> dict:
        out = {
            **self.metrics.to_dict(),
            "primitives": self.superquadrics.num_primitives,
            "iterations": self.iterations,
            "seconds": round(self.seconds, 3),
            "hull_pairs": self.hull_pairs,
            "stopped": self.stopped,
        }
        if self.auto is not None:
            out["auto"] = self.auto
        return out


class _Model:
    """The fitted parameters and their optimiser.

    Means are optimised in metres (clamped to the grid), scales as logarithms (clamped to
    the configured range): Adam's step is then a distance and a relative change, the same
    along every axis and at every size. Exponents and opacity go through sigmoids into their
    ranges and class logits through a softmax. ``shape="gaussian"`` pins eps1 = eps2 = 1.
    Learning rates decay exponentially to 10 % over the run.
    """

    def __init__(self, init: Superquadrics, grid: GridSpec, cfg: FitConfig, device):
        self.grid = grid
        self.cfg = cfg
        self.ranges = cfg.ranges
        self.lo = torch.tensor(grid.origin, device=device)
        self.hi = torch.tensor(grid.upper, device=device)
        self.params = {k: v.detach().to(device).clone().requires_grad_(True) for k, v in self._encode(init.to(device)).items()}
        lr = cfg.optim.lr
        rates = {"means": lr.means, "log_scales": lr.scales, "quats": lr.quats, "opacity": lr.opacity,
                 "semantics": lr.semantics}
        if cfg.shape == "superquadric":
            rates["eps"] = lr.eps
        self.opt = Adam([{"params": [self.params[k]], "lr": r} for k, r in rates.items()], eps=cfg.optim.adam_eps)
        self.base_lrs = [g["lr"] for g in self.opt.param_groups]
        self.steps_done = 0

    def _encode(self, sq: Superquadrics) -> dict[str, torch.Tensor]:
        raw = deactivate(sq, self.grid, self.ranges)
        return {
            "means": sq.means.clone(),
            "log_scales": torch.log(sq.scales.clamp(self.ranges.scale_min, self.ranges.scale_max)),
            "quats": raw.quats,
            "eps": raw.eps,
            "opacity": raw.opacity,
            "semantics": raw.semantics,
        }

    def superquadrics(self) -> Superquadrics:
        p, r = self.params, self.ranges
        eps = r.eps_min + (r.eps_max - r.eps_min) * torch.sigmoid(p["eps"])
        e1, e2 = eps[..., 0], eps[..., 1]
        if self.cfg.shape == "gaussian":
            e1 = e2 = torch.ones_like(e1)
        return Superquadrics(
            means=torch.maximum(torch.minimum(p["means"], self.hi), self.lo),
            scales=torch.exp(p["log_scales"]).clamp(r.scale_min, r.scale_max),
            quats=p["quats"] / p["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12),
            eps1=e1,
            eps2=e2,
            opacity=torch.sigmoid(p["opacity"]),
            semantics=torch.softmax(p["semantics"], dim=-1),
        )

    def step(self) -> None:
        """One Adam step, then the next step's rates: ``lr * 0.1 ** min(i / iters, 1)`` after i steps."""
        self.opt.step()
        self.steps_done += 1
        decay = 0.1 ** min(self.steps_done / max(self.cfg.optim.iters, 1), 1.0)
        for group, base in zip(self.opt.param_groups, self.base_lrs):
            group["lr"] = base * decay

    def reset_state(self, slots: torch.Tensor) -> None:
        for group in self.opt.param_groups:
            for p in group["params"]:
                st = self.opt.state.get(p)
                if st:
                    for key in ("exp_avg", "exp_avg_sq"):
                        if key in st:
                            st[key][:, slots] = 0

    @torch.no_grad()
    def write(self, slots: torch.Tensor, sq: Superquadrics) -> None:
        """Overwrite primitives ``slots`` with ``sq`` (``(1, len(slots))``)."""
        for name, t in self._encode(sq.to(self.lo.device)).items():
            self.params[name][:, slots] = t.to(self.params[name])
        self.reset_state(slots)


@torch.no_grad()
def densify(model: _Model, pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None,
            gen: torch.Generator) -> dict:
    """One prune-and-split step; returns counts for the log.

    Prune: faded primitives, then those worth (:func:`leave_one_out_worth`) less than
    ``PRUNE_MASS`` voxels, at most ``k``. Half of the freed slots split the primitives with the
    largest error mass along their longest axis; the rest re-seed the missed regions (see the
    module docstring).
    """
    cfg = model.cfg
    P = cfg.primitives
    fraction = cfg.prune_split.fraction
    k = max(int(fraction * P), 2 if P >= 8 and fraction > 0 else 0)  # small P: 1 split + 1 re-seed
    wrong, missed = mispredicted(pred, target, valid)
    if k < 2 or not wrong.any():
        return {"pruned": 0, "split": 0, "reseeded": 0}
    current = model.superquadrics().detach()
    with torch.enable_grad():
        mass, err_mass = coverage(current, model.grid, cfg.threshold, wrong.to(model.lo.device))
    sq = current.to("cpu")
    # a primitive's worth: the right voxels it alone keeps occupied minus the wrong ones
    # (leave_one_out_worth). Faded primitives (opacity < PRUNE_OPACITY: their class vote no longer
    # counts; their geometry has usually collapsed into a sliver between voxel centres) go first,
    # then those worth less than PRUNE_MASS voxels (0 or less: redundant or harmful), smaller first.
    loo = leave_one_out_worth(current, model.grid, cfg.threshold, target, valid)
    worth = torch.where(sq.opacity[0] < PRUNE_OPACITY, torch.full_like(mass, -math.inf), loo.to(mass))
    # as many as there are primitives with real error mass (> 2 voxels) to split, at most k
    k = min(k, int((err_mass > 2.0).sum()))
    order = torch.argsort(mass)  # by worth, and equal worth by mass, smaller first
    order = order[torch.argsort(worth[order], stable=True)]
    pruned = order[:k][worth[order[:k]] < PRUNE_MASS]
    n = pruned.numel()
    if n < 2:
        return {"pruned": 0, "split": 0, "reseeded": 0}
    err_mass[pruned] = -1
    n_split = n // 2
    parents = torch.argsort(err_mass, descending=True)[:n_split]
    # split: the parent keeps one half, a freed slot takes the other
    halves = split_halves(sq, parents, model.ranges.scale_min)
    model.write(parents, halves[0])
    model.write(pruned[:n_split], halves[1])
    # re-seed: cover the missed regions (ground-truth voxels predicted wrong), class by class and
    # connected region by region, exactly as the initialisation covers a grid
    rest = pruned[n_split:]
    reseeded = 0
    if rest.numel() and missed.any():
        seed = int(torch.randint(2**31 - 1, (1,), generator=gen))
        model.write(rest, reseed(missed, target, model.grid, rest.numel(), cfg, seed, sq.dtype))
        reseeded = rest.numel()
    return {"pruned": n, "split": n_split, "reseeded": reseeded}


def fit(
    labels,
    grid: GridSpec,
    config: FitConfig | None = None,
    *,
    valid=None,
    init: Superquadrics | None = None,
    progress: Callable[[dict], None] | None = None,
) -> FitResult:
    """Fit ``config.primitives`` semantic superquadrics to a label volume.

    Args:
        labels: ``(X, Y, Z)`` integer labels 0..17 (numpy or torch) on ``grid``.
        grid: the grid of ``labels``.
        config: settings (:class:`FitConfig`); default ``FitConfig()``.
        valid: optional ``(X, Y, Z)`` bool mask of voxels that count in loss and metric.
        init: start from these superquadrics instead of the k-means initialisation.
        progress: called with a dict (iteration, loss, iou, miou, ...) at every evaluation.

    Returns:
        A :class:`FitResult`.
    """
    cfg = config or FitConfig()
    device = torch.device(select_device(cfg.device))  # under torchrun: this rank's GPU
    if cfg.primitives == "auto":
        return fit_auto(labels, grid, cfg, fit, valid=valid, init=init, progress=progress)
    target = torch.as_tensor(labels).long()
    if tuple(target.shape) != grid.shape:
        raise ValueError(f"labels have shape {tuple(target.shape)}, grid expects {grid.shape}")
    if target.min() < 0 or target.max() > 17:
        raise ValueError(f"labels must be in 0..17, got {int(target.min())}..{int(target.max())}")
    valid_t = None if valid is None else torch.as_tensor(valid).bool()
    if not ((target >= 1) & (target <= 16)).any():
        raise ValueError("the grid has no occupied voxel (classes 1..16) to fit")

    t0 = time.perf_counter()  # seconds: the whole fit, initialisation included
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    eps0 = 1.0 if cfg.shape == "gaussian" else cfg.init_eps
    start = init if init is not None else initialize(target, grid, cfg.primitives, valid=valid_t, eps=eps0,
                                                      ranges=cfg.ranges, seed=cfg.seed)
    if start.num_primitives != cfg.primitives:
        raise ValueError(f"init has {start.num_primitives} primitives, config asks for {cfg.primitives}")
    model = _Model(start, grid, cfg, device)
    loss_cfg, optim, prune = cfg.loss, cfg.optim, cfg.prune_split
    loss_fn = LOSSES[loss_cfg.kind]
    weights = nll_weights(loss_cfg.class_weights, target, valid_t)
    weights = None if weights is None else weights.to(device)
    target_d = target.to(device)[None]
    valid_d = None if valid_t is None else valid_t.to(device)[None]
    prepared = LossTarget.of(target_d, valid_d)  # once: the loss runs every iteration

    history: list[dict] = []
    best, since_best, stopped = math.inf, 0, "iters"
    densify_stop = int(prune.until * optim.iters)
    occupied = int(((target >= 1) & (target <= 16) & (valid_t if valid_t is not None else True)).sum())
    stable_voxels = max(1, int(optim.stable_fraction * occupied))
    last_pred, stable = None, 0
    it = 0
    for it in range(1, optim.iters + 1):
        # compact: the loss's work and memory grow with the voxels the primitives reach, not the grid
        out = superquadric_mixture(model.superquadrics(), grid, threshold=cfg.threshold, check=False, compact=True)
        if loss_cfg.kind == "fit":
            ramp = min(1.0, it / max(1.0, loss_cfg.sharpen_until * optim.iters))
            loss = loss_fn(out, prepared, weights=weights, sharpness=1.0 + (loss_cfg.sharpness - 1.0) * ramp)
        else:
            loss = loss_fn(out, prepared)
        model.opt.zero_grad()
        loss.backward()
        model.step()
        lv = float(loss.detach())
        if not math.isfinite(lv):
            raise FloatingPointError(f"the loss became {lv} at iteration {it}")
        if lv < best * (1 - optim.min_improvement):
            best, since_best = lv, 0
        else:
            since_best += 1
        do_densify = prune.every and it % prune.every == 0 and it <= densify_stop
        if it % cfg.eval_every == 0 or it == 1 or do_densify:
            pred = out.labels()[0].detach().cpu()
            m = occupancy_metrics(pred, target, valid_t)
            rec = {"iteration": it, "loss": lv, "iou": m.iou, "miou": m.miou,
                   "seconds": time.perf_counter() - t0}
            if do_densify:
                rec.update(densify(model, pred, target, valid_t, gen))
                since_best = 0
            if it > densify_stop and last_pred is not None:
                changed = int((pred != last_pred).sum())
                stable = stable + 1 if changed <= stable_voxels else 0
                rec["changed"] = changed
            last_pred = None if do_densify else pred
            history.append(rec)
            if progress:
                progress(rec)
            if optim.stable_evals and stable >= optim.stable_evals:
                stopped = "converged"
                break
        if optim.patience and since_best >= optim.patience and it > densify_stop:
            stopped = "converged"
            break

    with torch.no_grad():
        sq = model.superquadrics().detach()
        out = superquadric_mixture(sq, grid, threshold=cfg.threshold, check=False, compact=True)
        pred = out.labels()[0].cpu()
        hull_pairs = _count_hull_pairs(sq, grid, cfg.threshold)
    seconds = time.perf_counter() - t0
    metrics = occupancy_metrics(pred, target, valid_t)
    final = {"iteration": it, "loss": history[-1]["loss"] if history else float("nan"), "iou": metrics.iou,
             "miou": metrics.miou, "seconds": seconds, "final": True}
    history.append(final)
    if progress:
        progress(final)
    return FitResult(
        superquadrics=sq.to("cpu"),
        metrics=metrics,
        prediction=pred.to(torch.uint8),
        history=history,
        iterations=it,
        seconds=seconds,
        hull_pairs=hull_pairs,
        stopped=stopped,
    )


def nll_weights(kind: str, target: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor | None:
    """``(18,)`` NLL class weights of the fit loss (``None`` = uniform); see ``FitLossConfig.class_weights``."""
    if kind == "uniform":
        return None
    if kind == "reference":
        from ..core.classes import REFERENCE_CLASS_WEIGHTS

        return torch.tensor(REFERENCE_CLASS_WEIGHTS)
    return balanced_class_weights(target, valid)


@torch.no_grad()
def _count_hull_pairs(sq: Superquadrics, grid: GridSpec, threshold: float) -> int:
    """Primitive-voxel pairs in the axis-aligned hulls of the support boxes (the voxels the kernels
    visit; they test the oriented box and evaluate only inside it)."""
    from ..core.superquadrics import world_to_local
    from ..ops.support import plan_support

    plan = plan_support(sq.means, world_to_local(sq.quats), sq.scales, sq.eps1, grid, threshold)
    return int(plan.candidate_voxels.sum())
