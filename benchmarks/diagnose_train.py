"""Where a trained checkpoint's prediction misses, class by class (design §11.5).

Three tables on the first ``--frames`` held-out frames of the checkpoint's run (or ``--data``):

1. **occupancy** per class: IoU, recall, recall and precision within one voxel ("±1": a predicted
   voxel counts when a true voxel of its class lies in its 3 x 3 x 3 neighbourhood, and the other
   way round), predicted / true voxel counts, and the median ``p_occ`` over the true voxels —
   is the class missing, misplaced by a voxel, or present but too faint?
2. **ray depth** per first-hit class (with the ray head): the median distance between the centre
   of the head's most likely depth bin and the marched first hit, the share of rays the head
   calls "no hit", and the bin width there — can the placed anchors start on the surfaces?
3. **primitives per stage** (placed anchors, then every block): for the primitives whose most
   likely class is c, how many there are and how far their centres lie from the nearest true
   voxel of class c, and their longest semi-axis — do the blocks keep them on the surfaces?

Usage::

    python -m benchmarks.diagnose_train RUN/checkpoints/last.pt --frames 10

Prints markdown tables; trains nothing and writes nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import torch.nn.functional as F

from quadtk.core.classes import CLASS_NAMES, EMPTY, NOISE

#: The classes the tables report by default: objects, ground, structure.
DEFAULT_CLASSES = ("car", "truck", "pedestrian", "driveable_surface", "terrain", "manmade", "vegetation")


def _near(mask: torch.Tensor) -> torch.Tensor:
    """``(X, Y, Z)`` bool → voxels within one voxel (3 x 3 x 3) of a True one."""
    return F.max_pool3d(mask[None, None].float(), 3, 1, 1)[0, 0].bool()


class OccupancyTally:
    """Sums, over frames, what table 1 reports for each class of ``classes`` (indices)."""

    def __init__(self, classes: list[int]):
        self.classes = classes
        self.sums = {c: dict(tp=0, pred=0, true=0, rec1=0, prec1=0) for c in classes}
        self.p_occ: dict[int, list[torch.Tensor]] = {c: [] for c in classes}

    def add(self, pred: torch.Tensor, truth: torch.Tensor, p_occ: torch.Tensor) -> None:
        """One frame: ``(X, Y, Z)`` predicted and true labels, ``(X, Y, Z)`` predicted p_occ."""
        for c in self.classes:
            g, q, s = truth == c, pred == c, self.sums[c]
            s["tp"] += int((g & q).sum())
            s["pred"] += int(q.sum())
            s["true"] += int(g.sum())
            s["rec1"] += int((g & _near(q)).sum())
            s["prec1"] += int((q & _near(g)).sum())
            self.p_occ[c].append(p_occ[g].float())

    def rows(self) -> list[dict]:
        out = []
        for c in self.classes:
            s = self.sums[c]
            p = torch.cat(self.p_occ[c]) if self.p_occ[c] else torch.zeros(0)
            out.append(dict(
                name=CLASS_NAMES[c], true=s["true"],
                iou=s["tp"] / max(1, s["pred"] + s["true"] - s["tp"]),
                recall=s["tp"] / max(1, s["true"]), recall1=s["rec1"] / max(1, s["true"]),
                precision1=s["prec1"] / max(1, s["pred"]), ratio=s["pred"] / max(1, s["true"]),
                p_occ=float(p.median()) if p.numel() else float("nan")))
        return out


def depth_errors(depth_logits: torch.Tensor, hit: torch.Tensor, hit_depth: torch.Tensor, centres: torch.Tensor):
    """``(no_hit, error)`` per ray that hits: whether the head's most likely outcome is "no hit"
    (the last of the ``K + 1`` channels of ``depth_logits`` ``(..., K + 1, h, w)``), and
    ``|bin centre - true depth|`` (NaN where it says no hit), for the rays where ``hit``."""
    k = depth_logits.argmax(-3)
    K = centres.numel()
    no_hit = k >= K
    err = (centres.to(hit_depth.dtype)[k.clamp(max=K - 1)] - hit_depth).abs()
    err = torch.where(no_hit, torch.full_like(err, float("nan")), err)
    return no_hit[hit], err[hit]


def centre_distances(means: torch.Tensor, classes: torch.Tensor, truth: torch.Tensor, centres: torch.Tensor,
                     c: int) -> torch.Tensor:
    """Distance from each primitive of class ``c`` (``means (P, 3)``, ``classes (P,)``) to the
    nearest true voxel of class ``c`` (``truth (X, Y, Z)``, voxel ``centres (X, Y, Z, 3)``);
    empty when either side has none."""
    pts = centres[truth == c].to(means.dtype)
    m = classes == c
    if not len(pts) or not m.any():
        return torch.zeros(0, dtype=means.dtype)
    return torch.cdist(means[m], pts).min(-1).values


def diagnose(model, cfg, dataset, frames: int, class_names=DEFAULT_CLASSES) -> dict:
    """The three tables (module docstring) of ``model`` (eval mode, its TrainConfig ``cfg``) on
    the first ``frames`` frames of ``dataset``; ``{"occupancy", "depth", "stages"}`` lists of rows."""
    from quadtk.core.rays import first_hits
    from quadtk.core.views import Views
    from quadtk.model.rays import depth_bins

    classes = [CLASS_NAMES.index(n) for n in class_names]
    grid = cfg.model.grid
    voxel_centres = grid.centers()
    tally = OccupancyTally(classes)
    depth: dict[int, list[tuple[torch.Tensor, torch.Tensor]]] = {}
    stages: dict[tuple[int, str], list[torch.Tensor]] = {}
    sizes: dict[tuple[int, str], list[torch.Tensor]] = {}
    placed_seen = {}
    if model.placed is not None:  # capture the anchors placed on the rays, before the first block
        forward = model.placed.forward

        def capture(*a, **k):
            out = forward(*a, **k)
            placed_seen["sq"] = out[0]
            return out

        model.placed.forward = capture
    bins = depth_bins(cfg.model.ray_head) if model.ray_head is not None else None
    try:
        for i in range(min(frames, len(dataset))):
            b = dataset[i]
            images, l2i = b["images"][None], b["lidar2img"][None]
            truth = torch.as_tensor(b["labels"])
            with torch.no_grad():
                out = model(images, l2i)
                occ = model.head(out.final)
            tally.add(occ.labels()[0], truth, occ.occupancy[0])
            if out.rays is not None:
                h, w = out.rays.depth.shape[-2:]
                hits = first_hits(truth[None], grid, Views.of_images(images, l2i), (h, w), step=cfg.model.ray_head.step)
                no_hit, err = depth_errors(out.rays.depth[0], hits.hit[0], hits.depth[0], bins.centres())
                cls = hits.classes[0][hits.hit[0]]
                for c in classes:
                    depth.setdefault(c, []).append((no_hit[cls == c], err[cls == c]))
            named = ([("placed", placed_seen["sq"])] if "sq" in placed_seen else []) + \
                [(f"block {j}", sq) for j, sq in enumerate(out.layers)]
            for stage, sq in named:
                pc = sq.semantics[0].argmax(-1)
                for c in classes:
                    stages.setdefault((c, stage), []).append(centre_distances(sq.means[0], pc, truth, voxel_centres, c))
                    sizes.setdefault((c, stage), []).append(sq.scales[0][pc == c].max(-1).values)
    finally:
        if model.placed is not None:
            model.placed.forward = forward
    n = max(1, min(frames, len(dataset)))
    edges = bins.edges() if bins is not None else None
    depth_rows = []
    for c, parts in depth.items():
        nh = torch.cat([p[0] for p in parts])
        e = torch.cat([p[1] for p in parts])
        e = e[~torch.isnan(e)]
        if not nh.numel():
            continue
        row = dict(name=CLASS_NAMES[c], rays=int(nh.numel()), no_hit=float(nh.float().mean()),
                   median=float(e.median()) if e.numel() else float("nan"),
                   p25=float(e.quantile(0.25)) if e.numel() else float("nan"))
        depth_rows.append(row)
    stage_rows = []
    for (c, stage), ds in stages.items():
        d = torch.cat(ds)
        s = torch.cat(sizes[(c, stage)])
        stage_rows.append(dict(name=CLASS_NAMES[c], stage=stage, per_frame=sum(len(x) for x in sizes[(c, stage)]) / n,
                               median=float(d.median()) if d.numel() else float("nan"),
                               p25=float(d.quantile(0.25)) if d.numel() else float("nan"),
                               longest=float(s.median()) if s.numel() else float("nan")))
    return {"occupancy": tally.rows(), "depth": depth_rows, "stages": stage_rows,
            "bin_edges": None if edges is None else [round(float(x), 2) for x in edges]}


def render(tables: dict) -> str:
    """The tables of :func:`diagnose` as markdown."""
    out = ["| class | IoU | recall | recall ±1 | precision ±1 | predicted / true | median p_occ over true voxels |",
           "|---|---|---|---|---|---|---|"]
    out += [f"| {r['name']} | {r['iou']:.3f} | {r['recall']:.3f} | {r['recall1']:.3f} | {r['precision1']:.3f} | "
            f"{r['ratio']:.2f} | {r['p_occ']:.2f} |" for r in tables["occupancy"]]
    if tables["depth"]:
        out += ["", "| first-hit class | rays | head says no hit | depth error, median (p25) |", "|---|---|---|---|"]
        out += [f"| {r['name']} | {r['rays']} | {r['no_hit']:.2f} | {r['median']:.2f} ({r['p25']:.2f}) m |"
                for r in tables["depth"]]
        out += ["", f"depth bin edges (m): {tables['bin_edges']}"]
    out += ["", "| class | stage | primitives per frame | centre → nearest true voxel of the class, median (p25) | "
            "longest semi-axis, median |", "|---|---|---|---|---|"]
    out += [f"| {r['name']} | {r['stage']} | {r['per_frame']:.0f} | {r['median']:.2f} ({r['p25']:.2f}) m | {r['longest']:.2f} m |"
            for r in sorted(tables["stages"], key=lambda r: r["name"])]
    return "\n".join(out)


def main(argv=None) -> None:
    from quadtk.ops.runtime import set_threads
    from quadtk.train.checkpoint import CheckpointError, load_model
    from quadtk.train.frames import open_dataset, resolve_splits

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", type=Path, help="a checkpoint of quadtk train (RUN/checkpoints/last.pt)")
    ap.add_argument("--frames", type=int, default=10, help="first N frames (default 10)")
    ap.add_argument("--data", type=Path, default=None, help="an info pickle (default: the run's held-out frames)")
    ap.add_argument("--classes", default=",".join(DEFAULT_CLASSES), help="comma-separated class names")
    args = ap.parse_args(argv)
    names = tuple(n.strip() for n in args.classes.split(",") if n.strip())
    unknown = [n for n in names if n not in CLASS_NAMES or CLASS_NAMES.index(n) in (NOISE, EMPTY)]
    if unknown:
        raise SystemExit(f"diagnose_train: unknown class {unknown[0]!r} (one of {', '.join(CLASS_NAMES[1:EMPTY])})")
    set_threads()  # QUADTK_THREADS, or all cores
    try:
        model, cfg, ckpt = load_model(args.checkpoint)
        infos = args.data if args.data is not None else resolve_splits(cfg.data, cfg.model.grid)[1]
        dataset = open_dataset(infos, cfg.data, cfg.model.image_size)
    except (CheckpointError, FileNotFoundError) as e:
        raise SystemExit(f"diagnose_train: {e}")
    print(f"{args.checkpoint} (step {ckpt['step']}), {min(args.frames, len(dataset))} frames of {infos}\n")
    print(render(diagnose(model, cfg, dataset, args.frames, names)))


if __name__ == "__main__":
    main()
