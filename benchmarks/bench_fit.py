"""Fitting benchmark (``quadtk fit``): superquadrics vs Gaussians across primitive budgets.

    TI_SKIP_VERSION_CHECK=ON QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_fit [--iters 150]

Measures IoU, mIoU, fit time and hull pairs (``FitResult.hull_pairs``) of :func:`quadtk.fit.fit` for
``shape="superquadric"`` and ``shape="gaussian"`` (eps1 = eps2 = 1 fixed), in one run:

1. **Losses.** At one budget (``--loss-p``, default P=64 on the crop) both losses, ``fit`` and
   ``head``, for both shapes on every scene; the better loss of each shape (mean mIoU over the
   scenes, then IoU) is the one its sweep uses.
2. **Driving scenes.** 64x64x16 crops around the ego (``grid.crop((68, 68, 0), (64, 64, 16))``)
   of ``generate_scene(seed)`` on the SurroundOcc grid, seeds ``--seeds`` (default 1..5),
   P in {16, 64, 256} on the crop: the primitive density of P in {160, 640, 2560} on the full
   200x200x16 grid (the crop covers 64*64 of 200*200 columns, 1/9.77 of the area).
3. **Objects.** Binary 64^3 grids (0.5 m voxels, one class: 15 manmade; ``benchmarks/_objects.py``)
   voxelised from Open3D meshes by inside/outside tests at voxel centres (``open3d.t.geometry.RaycastingScene``), each
   with a thin part 2 voxels thick: a torus tyre with a disc, a capsule (cylinder + two spheres)
   with a fin, a box with a hole through it (box minus cylinder) and a handle. P in {1, 4, 16}
   (P=1: one primitive per object). Reported: IoU, the thin part's recall (fraction of its
   voxels predicted occupied) and a thin-part IoU (binary IoU restricted to the thin part and
   its 1-voxel neighbourhood outside the main body, so fattening counts as false positives).
4. ``--full``: also the full 200x200x16 grid of the scenes ``--full-seeds`` (default 0..4; seed 0 is
   the built-in default scene) with P in ``--full-p`` (default 400, 1600, 6400), both shapes,
   each with its loss from step 1. This is the headline sweep; with it the plot shows
   mIoU and IoU against P on the full grid.

Every fit runs ``--iters`` iterations at most (patience as in :class:`quadtk.fit.FitConfig`;
the iterations taken are reported); all other settings are the ``FitConfig`` defaults except
``scale_max`` for the objects (``--object-scale-max``, 16 m: the objects are up to 28 m long).
One untimed warm-up fit per shape and loss compiles the kernels first. Times are wall-clock
seconds of ``fit`` (``FitResult.seconds``) plus process CPU seconds.

The results go between ``<!-- bench_fit:start -->`` and ``<!-- bench_fit:end -->`` in
``BENCHMARKS.md`` (re-read right before writing; the rest of the file is kept) and the plot to
``docs/fit_miou_vs_p.png``, unless ``--no-write``. ``--quick`` is a tiny run for the smoke test.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `quadtk fit` (cli/_common.py: fitter_process)
import benchmarks._env  # noqa: E402, F401  (thread and Taichi defaults, before torch)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from quadtk.core.classes import CLASS_NAMES  # noqa: E402
from quadtk.core.grid import GridSpec  # noqa: E402
from quadtk.core.superquadrics import SHAPES  # noqa: E402
from quadtk.data.scenes import generate_scene  # noqa: E402
from quadtk.fit import FitConfig, fit  # noqa: E402
from quadtk.io.atomic import atomic_path  # noqa: E402
from quadtk.losses import LOSS_KINDS as LOSSES  # noqa: E402
from quadtk.metrics import OccupancyMetrics, occupancy_metrics  # noqa: E402

from benchmarks._objects import build_objects  # noqa: E402
from benchmarks._report import cpu_model, loadavg, markers, rich_table, write_section  # noqa: E402

MARK_START, MARK_END = markers("bench_fit")
FULL_GRID = GridSpec.surroundocc()


# ---------------------------------------------------------------------------------------------
# machine
# ---------------------------------------------------------------------------------------------
def crop_scene(seed: int, lo: tuple[int, int, int], size: tuple[int, int, int]):
    """``(labels, grid)`` of a crop of ``generate_scene(seed)`` on the SurroundOcc grid."""
    labels = generate_scene(seed, FULL_GRID)
    grid = FULL_GRID.crop(lo, size)
    sl = tuple(slice(a, a + n) for a, n in zip(lo, size))
    return np.ascontiguousarray(labels[sl]), grid


# ---------------------------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------------------------
def run_fit(labels, grid, shape: str, loss: str, P: int, iters: int, scale_max: float | None = None) -> dict:
    ranges = {} if scale_max is None else {"scale_max": scale_max}
    cfg = FitConfig(primitives=P, shape=shape, optim={"iters": iters}, loss={"kind": loss}, ranges=ranges)
    c0 = time.process_time()
    res = fit(labels, grid, cfg)
    cpu = time.process_time() - c0
    return {"shape": shape, "loss": loss, "P": P, "iou": res.metrics.iou, "miou": res.metrics.miou,
            "seconds": res.seconds, "cpu": cpu, "hull_pairs": res.hull_pairs, "iterations": res.iterations,
            "stopped": res.stopped, "confusion": res.metrics.confusion.clone(), "prediction": res.prediction}


def _strip(r: dict) -> dict:
    return {k: v for k, v in r.items() if k not in ("confusion", "prediction")}


def _mean(rows, key):
    vals = [r[key] for r in rows if r[key] is not None and not (isinstance(r[key], float) and math.isnan(r[key]))]
    return statistics.fmean(vals) if vals else float("nan")


def summarise(rows: list[dict]) -> dict:
    """Mean over scenes plus the pooled (confusion-summed, SurroundOcc dataset-style) scores."""
    pooled = OccupancyMetrics(sum(r["confusion"] for r in rows))
    return {
        "n": len(rows),
        "iou": _mean(rows, "iou"), "miou": _mean(rows, "miou"),
        "iou_min": min(r["iou"] for r in rows), "iou_max": max(r["iou"] for r in rows),
        "miou_min": min(r["miou"] for r in rows), "miou_max": max(r["miou"] for r in rows),
        "pooled_iou": pooled.iou, "pooled_miou": pooled.miou, "per_class": pooled.per_class,
        "seconds": _mean(rows, "seconds"), "cpu": _mean(rows, "cpu"), "hull_pairs": _mean(rows, "hull_pairs"),
        "iterations": _mean(rows, "iterations"),
    }


def _log(console, msg: str) -> None:
    console.print(f"[dim]{time.strftime('%H:%M:%S')} load {loadavg()}[/dim] {msg}")


def bench(args, console) -> dict:
    seeds = [int(s) for s in str(args.seeds).split(",") if s.strip()]
    crop_lo, crop_size = tuple(args.crop_lo), tuple(args.crop_size)
    budgets = [int(p) for p in str(args.p).split(",")]
    obj_budgets = [int(p) for p in str(args.object_p).split(",")]
    scenes = {s: crop_scene(s, crop_lo, crop_size) for s in seeds}
    area = (FULL_GRID.shape[0] * FULL_GRID.shape[1]) / (crop_size[0] * crop_size[1])
    out = {"seeds": seeds, "crop_lo": crop_lo, "crop_size": crop_size, "budgets": budgets, "area_ratio": area,
           "iters": args.iters, "loss_p": args.loss_p, "object_p": obj_budgets, "object_size": args.object_size,
           "object_iters": args.object_iters}

    # warm-up: compile every kernel the fits use (untimed)
    t = time.perf_counter()
    lab0, g0 = scenes[seeds[0]]
    for shape in SHAPES:
        for loss in LOSSES:
            run_fit(lab0, g0, shape, loss, 4, 2)
    out["warmup_s"] = time.perf_counter() - t
    _log(console, f"warm-up fits {out['warmup_s']:.1f} s")

    # 1. losses at one budget
    loss_rows = []
    for shape in SHAPES:
        for loss in LOSSES:
            for s in seeds:
                r = run_fit(*scenes[s], shape, loss, args.loss_p, args.iters)
                r["seed"] = s
                loss_rows.append(r)
                _log(console, f"loss study {shape:12s} {loss:4s} P={args.loss_p} seed {s}: IoU {r['iou']:.3f} "
                              f"mIoU {r['miou']:.3f} {r['seconds']:.1f} s")
    loss_table, best_loss = {}, {}
    for shape in SHAPES:
        for loss in LOSSES:
            loss_table[(shape, loss)] = summarise([r for r in loss_rows if r["shape"] == shape and r["loss"] == loss])
        best_loss[shape] = max(LOSSES, key=lambda l: (round(loss_table[(shape, l)]["miou"], 4),
                                                       loss_table[(shape, l)]["iou"]))
    out.update(loss_rows=loss_rows, loss_table=loss_table, best_loss=best_loss)

    # 2. sweep on the crops, each shape with its better loss
    sweep_rows = []
    for shape in SHAPES:
        for P in budgets:
            for s in seeds:
                if P == args.loss_p:
                    r = next(x for x in loss_rows if x["shape"] == shape and x["loss"] == best_loss[shape]
                             and x["seed"] == s)
                else:
                    r = run_fit(*scenes[s], shape, best_loss[shape], P, args.iters)
                    r["seed"] = s
                    _log(console, f"sweep {shape:12s} {best_loss[shape]:4s} P={P} seed {s}: IoU {r['iou']:.3f} "
                                  f"mIoU {r['miou']:.3f} {r['seconds']:.1f} s")
                sweep_rows.append(r)
    sweep = {(shape, P): summarise([r for r in sweep_rows if r["shape"] == shape and r["P"] == P])
             for shape in SHAPES for P in budgets}
    out.update(sweep_rows=sweep_rows, sweep=sweep)

    # 3. objects
    t = time.perf_counter()
    objects = build_objects(args.object_size)
    out["object_build_s"] = time.perf_counter() - t
    obj_rows = []
    for o in objects:
        for shape in SHAPES:
            for P in obj_budgets:
                r = run_fit(o["labels"], o["grid"], shape, best_loss[shape], P, args.object_iters,
                            scale_max=args.object_scale_max)
                pred_occ = (r["prediction"] >= 1) & (r["prediction"] <= 16)
                thin = torch.from_numpy(o["thin"])
                r["thin_recall"] = float(pred_occ[thin].float().mean())
                r["thin_iou"] = occupancy_metrics(r["prediction"], torch.from_numpy(o["labels"]),
                                                  torch.from_numpy(o["thin_region"])).iou
                r["object"] = o["name"]
                obj_rows.append(r)
                _log(console, f"object {o['name']:24s} {shape:12s} P={P}: IoU {r['iou']:.3f} thin recall "
                              f"{r['thin_recall']:.3f} thin IoU {r['thin_iou']:.3f} {r['seconds']:.1f} s")
    out.update(objects=[{k: o[k] for k in ("name", "what", "occupied", "thin_voxels", "thin_thickness")}
                        for o in objects], object_rows=obj_rows)

    # 4. full grid
    full_rows = []
    full_budgets = [int(p) for p in str(args.full_p).split(",")]
    full_seeds = [int(s) for s in str(args.full_seeds).split(",") if s.strip()]
    if args.full:
        for s in full_seeds:
            labels = generate_scene(s, FULL_GRID)  # seed 0 is default_scene()
            for P in full_budgets:
                for shape in SHAPES:
                    r = run_fit(labels, FULL_GRID, shape, best_loss[shape], P, args.full_iters)
                    r["seed"] = s
                    del r["prediction"]
                    full_rows.append(r)
                    _log(console, f"full grid seed {s} {shape:12s} {best_loss[shape]:4s} P={P}: IoU {r['iou']:.3f} "
                                  f"mIoU {r['miou']:.3f} {r['seconds']:.1f} s, {r['iterations']} iters")
    out.update(full_rows=full_rows, full_budgets=full_budgets, full_seeds=full_seeds, full_iters=args.full_iters)
    out["full"] = {(shape, P): summarise([r for r in full_rows if r["shape"] == shape and r["P"] == P])
                   for shape in SHAPES for P in full_budgets} if full_rows else {}
    return out


# ---------------------------------------------------------------------------------------------
# reporting
# ---------------------------------------------------------------------------------------------
def _f(x, d=3):
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{d}f}"


def _pairs(x):
    return f"{x / 1e6:.2f} M" if x >= 1e5 else f"{x / 1e3:.1f} k"


def tables(res: dict) -> dict[str, tuple[list[str], list[list[str]]]]:
    """Name -> (header, rows) of every table (strings), shared by rich and Markdown."""
    T = {}
    area = res["area_ratio"]
    n = len(res["seeds"])
    hdr = ["shape", "loss", "P crop", "IoU (mean)", "mIoU (mean)", "IoU pooled", "mIoU pooled", "fit s", "CPU s",
           "hull pairs", "iters"]
    rows = []
    for (shape, loss), s in res["loss_table"].items():
        mark = " (used)" if res["best_loss"][shape] == loss else ""
        rows.append([shape, loss + mark, str(res["loss_p"]), _f(s["iou"]), _f(s["miou"]), _f(s["pooled_iou"]),
                     _f(s["pooled_miou"]), _f(s["seconds"], 1), _f(s["cpu"], 1), _pairs(s["hull_pairs"]),
                     _f(s["iterations"], 0)])
    T["losses"] = (hdr, rows)
    hdr = ["shape (loss)", "P crop", "≙ P full grid", "IoU mean [min, max]", "mIoU mean [min, max]", "IoU pooled",
           "mIoU pooled", "fit s", "CPU s", "hull pairs", "iters"]
    rows = []
    for (shape, P), s in res["sweep"].items():
        rows.append([f"{shape} ({res['best_loss'][shape]})", str(P), f"{P * area:.0f}",
                     f"{_f(s['iou'])} [{_f(s['iou_min'])}, {_f(s['iou_max'])}]",
                     f"{_f(s['miou'])} [{_f(s['miou_min'])}, {_f(s['miou_max'])}]",
                     _f(s["pooled_iou"]), _f(s["pooled_miou"]), _f(s["seconds"], 1), _f(s["cpu"], 1),
                     _pairs(s["hull_pairs"]), _f(s["iterations"], 0)])
    T["sweep"] = (hdr, rows)
    # superquadric minus gaussian, per budget
    hdr = ["P crop", "ΔIoU mean (SQ − G)", "ΔmIoU mean (SQ − G)", "scenes where SQ mIoU > G", "fit time ratio SQ / G"]
    rows = []
    for P in res["budgets"]:
        a, b = res["sweep"][("superquadric", P)], res["sweep"][("gaussian", P)]
        sq = {r["seed"]: r for r in res["sweep_rows"] if r["shape"] == "superquadric" and r["P"] == P}
        ga = {r["seed"]: r for r in res["sweep_rows"] if r["shape"] == "gaussian" and r["P"] == P}
        wins = sum(sq[s]["miou"] > ga[s]["miou"] for s in sq)
        rows.append([str(P), f"{a['iou'] - b['iou']:+.3f}", f"{a['miou'] - b['miou']:+.3f}", f"{wins} / {n}",
                     _f(a["seconds"] / b["seconds"], 2)])
    T["delta"] = (hdr, rows)
    # per-class, largest budget, pooled
    Pm = max(res["budgets"])
    a, b = res["sweep"][("superquadric", Pm)]["per_class"], res["sweep"][("gaussian", Pm)]["per_class"]
    hdr = ["class", f"superquadric P={Pm}", f"gaussian P={Pm}"]
    rows = [[c, _f(a[c]), _f(b[c])] for c in CLASS_NAMES[1:17] if a[c] is not None or b[c] is not None]
    T["per_class"] = (hdr, rows)
    hdr = ["object", "occupied voxels", "thin voxels", "shape (loss)", "P", "IoU", "thin recall", "thin IoU",
           "thin recovered", "fit s", "hull pairs", "iters"]
    rows = []
    objs = {o["name"]: o for o in res["objects"]}
    for r in res["object_rows"]:
        o = objs[r["object"]]
        rows.append([r["object"], str(o["occupied"]), str(o["thin_voxels"]), f"{r['shape']} ({r['loss']})", str(r["P"]),
                     _f(r["iou"]), _f(r["thin_recall"]), _f(r["thin_iou"]),
                     "yes" if r["thin_recall"] >= 0.5 and r["thin_iou"] >= 0.5 else "no", _f(r["seconds"], 1),
                     _pairs(r["hull_pairs"]), str(r["iterations"])])
    T["objects"] = (hdr, rows)
    if res["full_rows"]:
        hdr = ["shape (loss)", "P", "IoU mean [min, max]", "mIoU mean [min, max]", "mIoU pooled", "fit s mean",
               "fit s max", "hull pairs", "iters"]
        rows = []
        for (shape, P), s in res["full"].items():
            rs = [r for r in res["full_rows"] if r["shape"] == shape and r["P"] == P]
            rows.append([f"{shape} ({res['best_loss'][shape]})", str(P),
                         f"{_f(s['iou'])} [{_f(s['iou_min'])}, {_f(s['iou_max'])}]",
                         f"{_f(s['miou'])} [{_f(s['miou_min'])}, {_f(s['miou_max'])}]", _f(s["pooled_miou"]),
                         _f(s["seconds"], 1), _f(max(r["seconds"] for r in rs), 1), _pairs(s["hull_pairs"]),
                         _f(s["iterations"], 0)])
        T["full"] = (hdr, rows)
        hdr = ["seed", "shape", "P", "IoU", "mIoU", "fit s", "hull pairs", "iters", "lowest classes"]
        rows = []
        for r in res["full_rows"]:
            pc = OccupancyMetrics(r["confusion"]).per_class
            low = sorted((v, c) for c, v in pc.items() if v is not None)[:2]
            rows.append([str(r["seed"]), r["shape"], str(r["P"]), _f(r["iou"]), _f(r["miou"]), _f(r["seconds"], 1),
                         _pairs(r["hull_pairs"]), str(r["iterations"]), ", ".join(f"{c} {v:.2f}" for v, c in low)])
        T["full_runs"] = (hdr, rows)
        Pc = _class_budget(res["full_budgets"])
        a, b = res["full"][("superquadric", Pc)], res["full"][("gaussian", Pc)]
        hdr = ["class", "superquadric", "gaussian"]
        T["full_per_class"] = (hdr, [[c, _f(a["per_class"][c]), _f(b["per_class"][c])] for c in CLASS_NAMES[1:17]
                                     if a["per_class"][c] is not None or b["per_class"][c] is not None])
    return T


def _class_budget(budgets) -> int:
    """The full-grid budget of the per-class table: 1600 (the default P) if swept, else the largest."""
    return 1600 if 1600 in budgets else max(budgets)


def _md(hdr, rows) -> list[str]:
    return ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)] + ["| " + " | ".join(r) + " |" for r in rows]


def section(res: dict, T: dict, meta: dict) -> str:
    area = res["area_ratio"]
    cs, cl = res["crop_size"], res["crop_lo"]
    L = [MARK_START,
         f"## Fitting: superquadrics vs Gaussians (`benchmarks/bench_fit.py`, {meta['date']})",
         "",
         f"Machine: {meta['cpu']}, {meta['cores']} cores visible (load average "
         f"{meta['load_before']} before, {meta['load_after']} after; the benchmark's own two threads make ~2); threads: {meta['threads']} (Taichi and torch); "
         f"torch {torch.__version__}, Python {platform.python_version()}. Total run {meta['total_s'] / 60:.1f} min.",
         "",
         f"Command: `{meta['command']}`",
         "",
         f"Settings: at most {res['iters']} iterations per fit (patience as in `FitConfig`; mean iterations taken in "
         f"the tables), every other setting the `FitConfig` default. `gaussian` = ε1 = ε2 = 1 fixed. Driving scenes: "
         f"{cs[0]}x{cs[1]}x{cs[2]} crops `GridSpec.surroundocc().crop({cl}, {cs})` around the ego of "
         f"`generate_scene(seed)`, seeds {', '.join(map(str, res['seeds']))}. The crop covers 1/{area:.2f} of the "
         f"200x200 area, so P on the crop has the primitive density of {area:.2f}·P on the full grid (column "
         f"'≙ P full grid'). 'mean' = mean of the per-scene scores [min, max over scenes]; 'pooled' = confusion "
         f"matrices summed over the scenes (SurroundOcc dataset-style mIoU over classes 1..16). fit s = wall-clock "
         f"`FitResult.seconds`, CPU s = process CPU time of the fit (both threads), hull pairs = primitive-voxel "
         f"pairs the kernels visit for the final primitives (the voxels in the axis-aligned hulls of their support "
         f"boxes, `FitResult.hull_pairs`). Kernels compiled by untimed warm-up fits "
         f"({res['warmup_s']:.0f} s) first.",
         "",
         f"### Loss, at P={res['loss_p']} on the crop (≙ {res['loss_p'] * area:.0f} on the full grid)",
         ""]
    L += _md(*T["losses"])
    L += ["", f"Each shape's sweep uses its better loss (mean mIoU, then IoU): superquadric `{res['best_loss']['superquadric']}`, "
              f"gaussian `{res['best_loss']['gaussian']}`.", "",
          "### Primitive budget on the crops", ""]
    L += _md(*T["sweep"])
    L += ["", "Superquadric minus Gaussian, per budget:", ""]
    L += _md(*T["delta"])
    L += ["", f"Per-class IoU (pooled over the scenes) at P={max(res['budgets'])} on the crop:", ""]
    L += _md(*T["per_class"])
    n = res["object_size"]
    L += ["", f"### Objects ({n}³ binary grids, 0.5 m voxels, class 15 manmade)", "",
          f"Voxelised from Open3D meshes by inside/outside tests at voxel centres (`RaycastingScene.compute_occupancy`, "
          f"3 rays, one mesh at a time, combined with voxel booleans). At most {res['object_iters']} iterations, "
          f"`scale_max` = {meta['object_scale_max']:g} m, each shape with its loss from above. Thin recall = fraction "
          f"of the thin part's voxels predicted occupied; thin IoU = binary IoU restricted to the thin part and its "
          f"1-voxel neighbourhood outside the main body (a fattened plate costs false positives there); "
          f"'recovered' = both ≥ 0.5. Build of the grids {res['object_build_s']:.1f} s.", ""]
    for o in res["objects"]:
        L.append(f"- {o['name']}: {o['what']}; {o['occupied']} occupied voxels, thin part {o['thin_voxels']} voxels, "
                 f"measured thickness {o['thin_thickness']} voxels.")
    L += [""] + _md(*T["objects"])
    if "full" in T:
        fs = ", ".join(map(str, res["full_seeds"]))
        Pc = _class_budget(res["full_budgets"])
        L += ["", f"### Full grid (200x200x16): {len(res['full_seeds'])} scenes (seeds {fs}; seed 0 is the built-in "
                  f"default), at most {res['full_iters']} iterations", "",
              "Mean over the scenes [min, max]; pooled = confusion matrices summed over the scenes.", ""]
        L += _md(*T["full"])
        L += ["", "Every fit:", ""] + _md(*T["full_runs"])
        L += ["", f"Per-class IoU at P={Pc} (pooled over the scenes):", ""] + _md(*T["full_per_class"])
    else:
        L += ["", "Full grid (`--full`: 200x200x16, 5 scenes, P ∈ {400, 1600, 6400}): not run in this run."]
    L += ["", "Plot: `docs/fit_miou_vs_p.png` (full grid first when run, then the crops: mean over the scenes, band "
              "= min..max; objects' IoU on the right).", "", "![mIoU vs P](docs/fit_miou_vs_p.png)",
          "", *meta.get("notes", []), MARK_END]
    return "\n".join(L).replace("\n\n\n", "\n\n")


def _log_axis(ax, ticks, labels, xlabel, ylabel, title, legend_size=8) -> None:
    """A log-x axis labelled only at the budgets, with grid and legend."""
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_xticks(ticks)
    ax.set_xticklabels(labels)
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=legend_size)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    area = res["area_ratio"]
    Ps = res["budgets"]
    full = bool(res.get("full_rows"))
    fig, axes = plt.subplots(1, 4 if full else 3, figsize=(20 if full else 15, 4.6))
    colours = {"superquadric": "tab:blue", "gaussian": "tab:orange"}
    if full:
        ax, Pf = axes[0], res["full_budgets"]
        for shape in SHAPES:
            s = [res["full"][(shape, P)] for P in Pf]
            for key, ls in (("miou", "o-"), ("iou", "s:")):
                ax.plot(Pf, [v[key] for v in s], ls, color=colours[shape],
                        label=f"{shape} {'mIoU' if key == 'miou' else 'IoU'} ({res['best_loss'][shape]} loss)")
                ax.fill_between(Pf, [v[f"{key}_min"] for v in s], [v[f"{key}_max"] for v in s],
                                color=colours[shape], alpha=0.12)
        _log_axis(ax, Pf, [str(P) for P in Pf], "P (full 200x200x16 grid)", "mIoU / IoU",
                  f"full grid, {len(res['full_seeds'])} scenes, ≤ {res['full_iters']} iters")
        axes = axes[1:]
    for ax, key, title in ((axes[0], "miou", "mIoU"), (axes[1], "iou", "IoU")):
        for shape in SHAPES:
            s = [res["sweep"][(shape, P)] for P in Ps]
            y = [v[key] for v in s]
            ax.plot(Ps, y, "o-", color=colours[shape], label=f"{shape} ({res['best_loss'][shape]} loss)")
            ax.fill_between(Ps, [v[f"{key}_min"] for v in s], [v[f"{key}_max"] for v in s], color=colours[shape],
                            alpha=0.15)
            ax.plot(Ps, [v[f"pooled_{key}"] for v in s], "x--", color=colours[shape], alpha=0.6,
                    label=f"{shape}, pooled")
        _log_axis(ax, Ps, [f"{P}\n(≙{P * area:.0f})" for P in Ps],
                  f"P on the {res['crop_size'][0]}x{res['crop_size'][1]}x{res['crop_size'][2]} crop "
                  f"(≙ P on the full grid)", title,
                  f"{title} vs P, crops of {len(res['seeds'])} scenes, ≤ {res['iters']} iters")
    ax = axes[2]
    for o in res["objects"]:
        for shape, ls in (("superquadric", "-"), ("gaussian", "--")):
            rows = [r for r in res["object_rows"] if r["object"] == o["name"] and r["shape"] == shape]
            ax.plot([r["P"] for r in rows], [r["iou"] for r in rows], "o" + ls, label=f"{o['name']}, {shape}")
    _log_axis(ax, res["object_p"], [str(p) for p in res["object_p"]], "P per object", "IoU",
              f"objects ({res['object_size']}³), ≤ {res['object_iters']} iters", legend_size=7)
    fig.tight_layout()
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny run (one scene, 16x16x16 crop, 16^3 objects, 4 iters; "
                    "with --full one full-grid scene, P 8 and 16, 2 iters)")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md or the plot")
    ap.add_argument("--seeds", default="1,2,3,4,5", help="scene seeds, comma-separated")
    ap.add_argument("--iters", type=int, default=150, help="iterations per fit (at most)")
    ap.add_argument("--p", default="16,64,256", help="primitive budgets on the crop")
    ap.add_argument("--loss-p", type=int, default=64, help="budget of the loss comparison (must be in --p)")
    ap.add_argument("--crop-lo", type=int, nargs=3, default=(68, 68, 0))
    ap.add_argument("--crop-size", type=int, nargs=3, default=(64, 64, 16))
    ap.add_argument("--object-size", type=int, default=64)
    ap.add_argument("--object-p", default="1,4,16")
    ap.add_argument("--object-iters", type=int, default=None, help="iterations for the objects (default --iters)")
    ap.add_argument("--object-scale-max", type=float, default=16.0)
    ap.add_argument("--full", action="store_true", help="also fit the full 200x200x16 default scene")
    ap.add_argument("--full-p", default="400,1600,6400")
    ap.add_argument("--full-seeds", default="0,1,2,3,4", help="scene seeds of the full-grid sweep (0 = built-in default)")
    ap.add_argument("--full-iters", type=int, default=None, help="iterations of the full-grid fits (default: FitConfig's)")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--plot", type=Path, default=ROOT / "docs" / "fit_miou_vs_p.png")
    ap.add_argument("--note", action="append", default=[], help="a line added to the section (e.g. why settings were cut)")
    ap.add_argument("--json", type=Path, default=None, help="also write the per-fit results as JSON")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.p, args.loss_p = "1", "4,8", 4
        args.crop_lo, args.crop_size = (92, 92, 0), (16, 16, 16)
        args.object_size, args.object_p = 24, "1,2"
        args.iters = min(args.iters, 4)
        args.full_seeds, args.full_p, args.full_iters = "1", "8,16", 2
    if args.object_iters is None:
        args.object_iters = args.iters
    if args.full_iters is None:
        args.full_iters = FitConfig().optim.iters
    if args.loss_p not in [int(p) for p in str(args.p).split(",")]:
        ap.error("--loss-p must be one of --p")

    from rich.console import Console

    from quadtk.ops.runtime import set_threads

    console = Console(width=200)
    threads = set_threads(int(os.environ["QUADTK_THREADS"]))
    meta = {"cpu": cpu_model(), "cores": os.cpu_count(), "threads": threads,
            "date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M"), "load_before": loadavg(),
            "command": "TI_SKIP_VERSION_CHECK=ON QUADTK_THREADS=%d .venv/bin/python -m benchmarks.bench_fit%s" % (
                threads, "".join(" " + shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))),
            "object_scale_max": args.object_scale_max, "notes": list(args.note)}
    console.print(f"[bold]bench_fit[/bold] on {meta['cpu']} ({meta['cores']} cores, shared), {threads} threads, "
                  f"load {meta['load_before']}, {meta['date']}")
    t0 = time.perf_counter()
    res = bench(args, console)
    meta["total_s"] = time.perf_counter() - t0
    meta["load_after"] = loadavg()
    T = tables(res)
    for name, (hdr, rows) in T.items():
        console.print(rich_table(name, hdr, rows))
    text = section(res, T, meta)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "loss_rows": [_strip(r) for r in res["loss_rows"]],
                                         "sweep_rows": [_strip(r) for r in res["sweep_rows"]],
                                         "object_rows": [_strip(r) for r in res["object_rows"]],
                                         "full_rows": [_strip(r) for r in res["full_rows"]]}, indent=1))
    if not args.no_write:
        plot(res, args.plot)
        write_section(args.output, "bench_fit", text)
        console.print(f"wrote the bench_fit section of {args.output} and {args.plot}")
    console.print(f"total {meta['total_s'] / 60:.1f} min; load average after {meta['load_after']}")
    return {"results": res, "tables": T, "markdown": text, "meta": meta}


if __name__ == "__main__":
    main()
