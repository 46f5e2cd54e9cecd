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
            out.append(dict(
                name=CLASS_NAMES[c], true=s["true"],
                iou=s["tp"] / max(1, s["pred"] + s["true"] - s["tp"]),
                recall=s["tp"] / max(1, s["true"]), recall1=s["rec1"] / max(1, s["true"]),
                precision1=s["prec1"] / max(1, s["pred"]), ratio=s["pred"] / max(1, s["true"]),
                p_occ=_median(torch.cat(self.p_occ[c]) if self.p_occ[c] else torch.zeros(0))))
        return out


def depth_errors(depth_logits: torch.Tensor, hit: torch.Tensor, hit_depth: torch.Tensor, bins):
    """``(no_hit, error)`` per ray that hits (``hit``, ``hit_depth`` ``(B, N, h, w)``): whether the
    head's most likely outcome for ``depth_logits`` ``(B, N, K + 1, h, w)`` is "no hit", and
    ``|bin centre - true depth|`` (:func:`quadtk.model.rays.predicted_depth` without offsets;
    NaN where it says no hit)."""
    from quadtk.model.rays import predicted_depth

    no_hit = depth_logits.argmax(2) == bins.count
    err = (predicted_depth(depth_logits, None, bins) - hit_depth).abs()
    return no_hit[hit], torch.where(no_hit, torch.full_like(err, float("nan")), err)[hit]


def _median(t: torch.Tensor, q: float = 0.5) -> float:
    """The ``q`` quantile of ``t``'s finite values (q = 0.5: ``torch.median``, the lower middle); NaN when there are none."""
    t = t[torch.isfinite(t)]
    if not t.numel():
        return float("nan")
    return float(t.median() if q == 0.5 else t.quantile(q))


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
    frames = min(frames, len(dataset))
    tally = OccupancyTally(classes)
    depth: dict[int, list[tuple[torch.Tensor, torch.Tensor]]] = {}
    stages: dict[tuple[int, str], list[tuple[torch.Tensor, torch.Tensor]]] = {}  # (distances, longest semi-axes)
    placed = {}
    # the anchors placed on the rays, before the first block (PlacedAnchors returns (superquadrics, features))
    hook = model.placed.register_forward_hook(lambda m, a, out: placed.update(sq=out[0])) \
        if model.placed is not None else None
    bins = depth_bins(cfg.model.ray_head) if model.ray_head is not None else None
    try:
        for i in range(frames):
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
                no_hit, err = depth_errors(out.rays.depth, hits.hit, hits.depth, bins)
                cls = hits.classes[hits.hit]
                for c in classes:
                    depth.setdefault(c, []).append((no_hit[cls == c], err[cls == c]))
            named = ([("placed", placed["sq"])] if "sq" in placed else []) + \
                [(f"block {j}", sq) for j, sq in enumerate(out.layers)]
            for stage, sq in named:
                pc = sq.semantics[0].argmax(-1)
                for c in classes:
                    stages.setdefault((c, stage), []).append(
                        (centre_distances(sq.means[0], pc, truth, voxel_centres, c), sq.scales[0][pc == c].max(-1).values))
    finally:
        if hook is not None:
            hook.remove()
    depth_rows = []
    for c, parts in depth.items():
        nh, e = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        if nh.numel():
            depth_rows.append(dict(name=CLASS_NAMES[c], rays=int(nh.numel()), no_hit=float(nh.float().mean()),
                                   median=_median(e), p25=_median(e, 0.25)))
    stage_rows = []
    for (c, stage), parts in stages.items():
        d, s = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        stage_rows.append(dict(name=CLASS_NAMES[c], stage=stage, per_frame=s.numel() / max(1, frames),
                               median=_median(d), p25=_median(d, 0.25), longest=_median(s)))
    return {"occupancy": tally.rows(), "depth": depth_rows, "stages": stage_rows,
            "bin_edges": None if bins is None else [round(float(x), 2) for x in bins.edges()]}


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
    if args.frames < 1:
        raise SystemExit(f"diagnose_train: --frames must be >= 1, got {args.frames}")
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
