"""``primitives = "auto"``: the smallest number of primitives that reaches a target quality.

The search never starts a stage from scratch:

1. **Grow.** The first stage fits ``auto.start`` primitives (``optim.iters`` iterations). While
   the fit misses the targets (``auto.iou`` and ``auto.miou``), P grows by ``auto.growth``: the
   fitted primitives stay, half of the new ones split the primitives with the largest error mass
   along their longest axis (:func:`quadtk.fit.edits.split_halves`), the other half cover the
   *missed regions* (ground-truth voxels predicted wrong) exactly as the initialisation covers a
   grid; then ``auto.stage_iters`` iterations fit them all.
2. **Refine.** Once a stage reaches the targets, the smallest good P lies between the last P that
   missed (or 0) and it. ``auto.refine`` bisection steps each prune the smallest good fit down to
   the midpoint, keeping its most useful primitives (:func:`quadtk.fit.edits.leave_one_out_worth`,
   larger mass first on ties), and fit ``auto.stage_iters`` iterations.

The result is the smallest P that reached the targets (or, when even ``auto.max_primitives``
misses them, the fit at that P), with ``FitResult.auto``: the targets, the P chosen, whether it
reached them, and every stage seen (P, IoU, mIoU, iterations, seconds, how it started).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Callable

import torch

from ..core.grid import GridSpec
from ..core.superquadrics import Superquadrics
from ..ops import superquadric_mixture
from .config import FitConfig
from .edits import coverage, leave_one_out_worth, mispredicted, reseed, split_halves


def fit_auto(labels, grid: GridSpec, cfg: FitConfig, fit: Callable, *, valid=None, init: Superquadrics | None = None,
             progress: Callable[[dict], None] | None = None):
    """:func:`quadtk.fit.fit` with ``cfg.primitives == "auto"`` (module docstring); ``fit`` fits
    each stage's fixed P (:func:`quadtk.fit.fit` passes itself: this module does not import the fitter)."""
    a = cfg.auto
    target = torch.as_tensor(labels).long()
    valid_t = None if valid is None else torch.as_tensor(valid).bool()
    t0 = time.perf_counter()
    stages: list[dict] = []
    best = None  # (P, FitResult) of the smallest P that reached the targets
    last_miss = 0  # the largest P known to miss them

    def run(P: int, start: Superquadrics | None, iters: int, how: str):
        stage_cfg = replace(cfg, primitives=P, optim=replace(cfg.optim, iters=iters))
        wrapped = None
        if progress:
            wrapped = lambda rec: progress({**rec, "primitives": P, "stage": len(stages) + 1})  # noqa: E731
        r = fit(target, grid, stage_cfg, valid=valid_t, init=start, progress=wrapped)
        ok = r.metrics.iou >= a.iou and r.metrics.miou >= a.miou
        stages.append({"primitives": P, "iou": r.metrics.iou, "miou": r.metrics.miou, "iterations": r.iterations,
                       "seconds": round(r.seconds, 3), "reached": ok, "from": how})
        return r, ok

    P = a.start if init is None else init.num_primitives
    result, ok = run(P, init, cfg.optim.iters, "init" if init is None else "given")
    while not ok and P < a.max_primitives:
        last_miss = P
        new_p = min(a.max_primitives, max(P + 1, math.ceil(P * a.growth)))
        start = grow(result.superquadrics, new_p, target, grid, cfg, valid_t, seed=cfg.seed + len(stages))
        if start.num_primitives == P:  # nothing left to split or cover
            break
        P = start.num_primitives
        result, ok = run(P, start, a.stage_iters, f"grown from {last_miss}")
    if ok:
        best = (P, result)
        for _ in range(a.refine):
            mid = (last_miss + best[0]) // 2
            if mid <= last_miss or mid >= best[0]:
                break
            start = prune_to(best[1].superquadrics, mid, target, grid, cfg, valid_t)
            r, ok_mid = run(mid, start, a.stage_iters, f"pruned from {best[0]}")
            if ok_mid:
                best = (mid, r)
            else:
                last_miss = mid
    final = best[1] if best else result
    final.auto = {
        "targets": {"iou": a.iou, "miou": a.miou},
        "primitives": final.superquadrics.num_primitives,
        "reached": best is not None,
        "seconds": round(time.perf_counter() - t0, 3),
        "stages": stages,
    }
    final.seconds = time.perf_counter() - t0
    final.iterations = sum(s["iterations"] for s in stages)
    return final


@torch.no_grad()
def grow(sq: Superquadrics, num: int, target: torch.Tensor, grid: GridSpec, cfg: FitConfig,
         valid: torch.Tensor | None, seed: int) -> Superquadrics:
    """``(1, num)`` primitives: ``sq`` (scene 0) and ``num - P`` new ones, half splitting the
    primitives with the largest error mass, half covering the missed regions (module docstring).
    With fewer missed voxels than new primitives the rest are splits, at most P of them."""
    P = sq.num_primitives
    add = num - P
    if add <= 0:
        return sq
    out = superquadric_mixture(sq, grid, threshold=cfg.threshold, check=False, compact=True)
    pred = out.labels()[0].cpu()
    wrong, missed = mispredicted(pred, target, valid)
    n_seed = min(add - add // 2, int(missed.sum()))  # at most one new primitive per missed voxel
    n_split = min(add - n_seed, P)  # with few missed voxels (mostly false positives) P grows less
    parts = [sq]
    if n_split:
        with torch.enable_grad():
            _, err_mass = coverage(sq, grid, cfg.threshold, wrong)
        parents = torch.argsort(err_mass, descending=True)[:n_split]
        first, second = split_halves(sq, parents, cfg.ranges.scale_min)
        d = {k: v.clone() for k, v in sq.tensors().items()}
        for k, v in first.tensors().items():  # each parent becomes one half, the other is appended
            d[k][:, parents] = v
        parts = [Superquadrics(**d), second]
    if n_seed:
        parts.append(reseed(missed, target, grid, n_seed, cfg, seed, sq.dtype))
    return Superquadrics.cat(parts)


@torch.no_grad()
def prune_to(sq: Superquadrics, num: int, target: torch.Tensor, grid: GridSpec, cfg: FitConfig,
             valid: torch.Tensor | None) -> Superquadrics:
    """The ``num`` most useful primitives of ``sq`` (scene 0): largest leave-one-out worth,
    larger mass first among equals; their order is kept."""
    if num >= sq.num_primitives:
        return sq
    worth = leave_one_out_worth(sq, grid, cfg.threshold, target, valid).double()
    with torch.enable_grad():
        mass, _ = coverage(sq, grid, cfg.threshold, torch.zeros_like(target, dtype=torch.bool))
    order = torch.argsort(mass.double(), descending=True)
    order = order[torch.argsort(worth[order], descending=True, stable=True)]
    return sq.select(torch.sort(order[:num]).values)
