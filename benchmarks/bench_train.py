"""Training benchmark: the tiny network on the synthetic dataset, its variants side by side.

    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_train            # resumes where it stopped

Variants, all the tiny network with the paper's recipe (the ``tiny-paper`` preset) and the
variant's options on top, the same steps and wall budget:

- ``superquadric``: the paper's recipe (head loss, pruning-and-splitting k = 100), the baseline;
  ``gaussian``: eps1 = eps2 = 1 (the GaussianFormer-style baseline on the same code);
  ``no-prune-split``: superquadrics with k = 0 (the blocks after the step still run);
  ``fit-loss``: the fitting loss instead of the head loss; ``superquadric-seed1``: seed 1;
- each option of design §10 alone: ``rays`` (the ray head's dense image-plane supervision,
  §10.9), ``rays-evidence`` (that, and 432 anchors placed per frame beside the 600 learned, on
  the rays the head sees most surely hit something, one per 2 m cell, objects and structure first;
  placement needs the ray head), ``residual-refine`` (every block refines all attributes as
  residuals from a zero-initialised output layer, §10.6), ``last`` (only the last block
  supervised), ``visible-loss`` (the occupancy loss on camera-visible voxels only);
- ``recipe``: the best combination of the screening rounds (design §11.5) and the ``tiny``
  preset's default: ray head, evidence-placed anchors, residual refine, the last block supervised;
  ``recipe-seed1`` its second seed, and the paper's two ablations on it, two seeds each:
  ``recipe-gaussian(-seed1)``, ``recipe-no-prune-split(-seed1)``;
- on the recipe: ``recipe-balanced`` (the occupancy NLL's class weights balanced per frame,
  ``head.class_weights``, empty at 0.5), ``recipe-empty`` (the empty class's NLL weight 0.1
  instead of the reference's 0.5, ``head.empty_weight``), ``recipe-offset`` (the ray head also predicts where in
  its depth bin the hit lies, and the placed anchors sit there, ``ray_head.offset``), ``recipe-render``
  (the rendering loss at weight 1: the predicted occupancy marched along the ray head's rays,
  scored against their first hits, ``ray_head.render``);
- ``recipe-teacher01`` and ``recipe-lr12-teacher01``: the teacher primitives at weight 0.1
  (design §11.7), at the base rate and three times it; their teacher fits (``quadtk teachers``,
  into ``<data>/teachers-600``) are made first where missing; ``recipe-lr12``, three times the
  rate without teachers, is their control;
- kept for their options: ``rays-placed`` (432 of the 600 anchors placed on a regular grid of
  rays, 6 x 12 per camera) and ``recipe-frozen1`` (the trunk's stem and first stage frozen);
- combinations: ``a+b`` (any variants joined by ``+``) trains their settings merged in order, a
  later part's value winning where two set the same key (``recipe-offset+recipe-pull``).

Each variant trains in its own run folder (``--runs``, default ``out/bench_train``) until
``--steps`` steps (or only to step ``--stop-step`` of that schedule, so that variants trained on a
loaded machine still compare at the same step) or ``--budget`` minutes of training, whichever comes first; a call may stop
earlier (``--max-minutes``) and a later call continues every unfinished variant from its
checkpoint, so the benchmark can be done in several parts. Training time is summed over the
parts (``bench_state.json`` in each run folder). A finished variant's figures and curves go to
``--results`` (``benchmarks/results/bench_train/<variant>.json``, small and kept in git), so the
report does not need the run folders and a later run trains only the variants without a result
at its target step (a variant stopped at an earlier ``--stop-step`` is shown as unfinished, at its
step, and trains on from its run folder when named again). Finished variants are evaluated on every
held-out validation frame (``quadtk.train.evaluate``: SurroundOcc IoU, mIoU, latency), and
the **voxel prior** (each voxel's most frequent training label; no images) is scored on the
same frames. The table shows the variants named in the call and those with a result or a run
folder (``--results`` / ``--runs``); ``--section`` picks the BENCHMARKS.md section (the two-hour
runs of the paper's recipe are section ``bench_train_2h``, their results in
``benchmarks/results/bench_train_2h/``). Below the table, the periodic validations (``--val-every`` steps, the first
``--val-frames`` held-out frames) of every variant side by side. The table goes between ``<!-- bench_train:start -->`` and
``<!-- bench_train:end -->`` of BENCHMARKS.md, the learning curves to ``docs/train_curves.png``.
``--note`` lines follow the table (how each row was made); a report-only call (``--variants ''``)
that adds a row passes ``--keep-notes`` to keep the section's notes (each once) before its own.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: make the project importable
    sys.path.insert(0, str(ROOT))
import benchmarks._env  # noqa: E402,F401  (thread defaults before torch)
from benchmarks._report import command_line, machine, machine_line, markers, section_notes, write_section  # noqa: E402
from quadtk.io.settings import nested_settings  # noqa: E402

#: The paper's recipe on the tiny network (the ``tiny-paper`` preset): the base of every variant,
#: so that the variants do not change when the ``tiny`` preset does.
PAPER = {"model.preset": "tiny-paper"}
#: Options by dotted path (``quadtk.io.settings.nested_settings``).
RAYS = {"model.ray_head.enabled": True}
EVIDENCE = {**RAYS, "model.anchors.placed": [6, 12], "model.anchors.placed_select": "evidence"}
RESIDUAL = {"model.refine.residual": True}
LAST = {"model.head.supervise_last": 1}
#: The best recipe of the screening rounds (design §11.5): ray head, 432 evidence-placed anchors
#: beside the 600 learned, residual refine, the last block supervised.
RECIPE = {**EVIDENCE, **RESIDUAL, **LAST}
#: Each variant's settings over the common ones (``variant_config``): keys of the ``model`` table
#: (its ``preset`` too) and run settings (``seed``, ``visible_loss``, ...).
VARIANTS = {name: nested_settings({**PAPER, **dotted}) for name, dotted in {
    # the paper's recipe and its ablations (the two-hour table)
    "superquadric": {},
    "gaussian": {"model.shape": "gaussian"},
    "no-prune-split": {"model.prune_split.k": 0},
    "fit-loss": {"model.head.loss_kind": "fit"},
    # each option alone on the paper's recipe
    "rays": RAYS,
    "rays-evidence": EVIDENCE,
    "residual-refine": RESIDUAL,
    "last": LAST,
    "visible-loss": {"visible_loss": True},
    # the best recipe, a second seed, and the paper's two ablations on it (two seeds each)
    "recipe": RECIPE,
    "recipe-seed1": {**RECIPE, "seed": 1},
    "recipe-gaussian": {**RECIPE, "model.shape": "gaussian"},
    "recipe-gaussian-seed1": {**RECIPE, "model.shape": "gaussian", "seed": 1},
    "recipe-no-prune-split": {**RECIPE, "model.prune_split.k": 0},
    "recipe-no-prune-split-seed1": {**RECIPE, "model.prune_split.k": 0, "seed": 1},
    "superquadric-seed1": {"seed": 1},
    # screening leftovers kept for their options: grid-placed anchors, a frozen trunk stage
    "rays-placed": {**RAYS, "model.anchors.num": 168, "model.anchors.placed": [6, 12]},
    "recipe-frozen1": {**RECIPE, "model.backbone.frozen_stages": 1},
    # the recipe with frequency-balanced NLL weights (empty at the reference's 0.5), with the empty
    # class's NLL weight at 0.1 (against 0.5), with in-bin depth offsets
    "recipe-balanced": {**RECIPE, "model.head.class_weights": "balanced", "model.head.empty_weight": 0.5},
    "recipe-empty": {**RECIPE, "model.head.empty_weight": 0.1},
    "recipe-offset": {**RECIPE, "model.ray_head.offset": True},
    # the recipe with the rendering loss: its occupancy marched along the ray head's rays
    "recipe-render": {**RECIPE, "model.ray_head.render": 1.0},
    # the recipe with the exponents capped at 1 (no heavy-tailed, diamond-like shapes: design §11.5),
    # and with the fitting loss (Lovász over the empty voxels too)
    "recipe-eps1": {**RECIPE, "model.ranges.eps_max": 1.0, "model.anchors.eps": 0.9},
    "recipe-fit": {**RECIPE, "model.head.loss_kind": "fit"},
    # the recipe with the head's contribution threshold at 0.05 (tails cut at 6 semi-axes, not 9.2, at eps1 = 2)
    "recipe-tau05": {**RECIPE, "model.head.threshold": 0.05},
    # the recipe at twice the peak learning rate (and final rate): it underfits its own training frames
    "recipe-lr8": {**RECIPE, "optim.lr": 8e-4, "optim.min_lr": 8e-5},
    "recipe-lr16": {**RECIPE, "optim.lr": 1.6e-3, "optim.min_lr": 1.6e-4},
    # the recipe with the ray head also predicting the occupancy along each ray (past the first hit too)
    "recipe-rayocc": {**RECIPE, "model.ray_head.occupancy": 1.0},
    # the recipe with twice the placed anchors (864: the one lever of the screens that added primitives where
    # the cameras see something)
    "recipe-placed864": {**RECIPE, "model.anchors.placed": [12, 12]},
    # the recipe with every placed anchor pulled to its ray's ground-truth first hit after every block
    "recipe-pull": {**RECIPE, "model.anchors.placed_pull": 1.0},
    # the recipe on five times the training frames (1,000 generated frames instead of 200)
    "recipe-frames1000": {**RECIPE, "data.synth_train": 1000},
    # the recipe with the teacher primitives at a tenth of the voxel loss (design §11.7), at the base rate
    # and at three times it (the memorisation screen's best pair)
    "recipe-teacher01": {**RECIPE, "teacher.weight": 0.1},
    "recipe-lr12-teacher01": {**RECIPE, "optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4, "teacher.weight": 0.1},
    # its control: three times the rate without the teachers
    "recipe-lr12": {**RECIPE, "optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4},
}.items()}
QUICK_MODEL = {"image_size": [48, 96], "dim": 16, "ffn_dim": 32, "blocks": 1, "neck": {"channels": 16},
               "anchors": {"num": 40}, "attention": {"groups": 2}, "prune_split": {"k": 6, "extra_blocks": 1},
               "grid": {"origin": [-12.0, -12.0, -5.0], "voxel_size": [0.5, 0.5, 0.5], "shape": [48, 48, 16]}}


def is_variant(name: str) -> bool:
    """A variant of :data:`VARIANTS`, or a combination of them joined by ``+`` (``recipe-offset+recipe-pull``)."""
    return name in VARIANTS or ("+" in name and all(part in VARIANTS for part in name.split("+")))


def variant_settings(name: str) -> dict:
    """A variant's settings over the common ones; a combination ``a+b`` merges its parts' in order
    (a later part's value wins where two set the same key)."""
    from quadtk.io.settings import merge_settings

    if name in VARIANTS:
        return VARIANTS[name]
    if not is_variant(name):
        raise KeyError(f"unknown variant {name!r}")
    merged: dict = {}
    for part in name.split("+"):
        merged = merge_settings(merged, VARIANTS[part])
    return merged


def known_variants(args) -> list[str]:
    """Every variant the table may show: :data:`VARIANTS`, then the combinations named in this call
    or with a result (``--results``) or a run folder (``--runs``) from an earlier one."""
    combos = [n for n in getattr(args, "names", []) if n not in VARIANTS]
    for folder, found in ((args.results, lambda p: p.suffix == ".json" and p.stem),
                          (args.runs, lambda p: p.is_dir() and p.name)):
        if folder.is_dir():
            combos += sorted(n for p in folder.iterdir() if (n := found(p)) and "+" in n and is_variant(n))
    return list(VARIANTS) + list(dict.fromkeys(combos))


def variant_config(name: str, args):
    from quadtk.io.settings import merge_settings
    from quadtk.train import TrainConfig

    model = {"preset": "tiny-paper", **(QUICK_MODEL if args.quick else {})}
    # a variant with more training frames reads its own dataset beside the common one, ``<data>-<frames>``
    # (the first 200 of its frames are the common set's: frame i's seed depends on (seed, i) only)
    frames = variant_settings(name).get("data", {}).get("synth_train")
    root = f"{args.data}-{frames}" if frames else str(args.data)
    data = {"synth_root": root, "val_frames": args.val_frames}
    settings = merge_settings({
        "model": model, "data": data, "steps": args.steps, "seed": 0, "device": "cpu",
        "val_every": args.val_every, "ckpt_every": args.ckpt_every, "log_every": 10,
        "optim": {"warmup": min(500, max(1, args.steps // 10))},
    }, variant_settings(name))
    if args.quick:
        settings["data"].update(synth_train=4, synth_val=1, synth_shift=2)
        settings["keep_checkpoints"] = 0  # a smoke run: last.pt alone (the resume reads it)
        placed = settings["model"].get("anchors", {}).get("placed")
        if placed:  # at most the quick images' ray head level: 6 x 12 pixels per camera
            settings = merge_settings(settings, {"model": {"anchors": {"placed": [min(placed[0], 6), min(placed[1], 12)]}}})
    if settings.get("teacher", {}).get("weight") and not settings["teacher"].get("folder"):
        # the teachers of a dataset sit beside it, one folder per primitive budget (quadtk teachers' default)
        budget = TrainConfig.from_dict(merge_settings(settings, {"teacher": {"weight": 0.0}})).model.anchors.num
        settings = merge_settings(settings, {"teacher": {"folder": f"{root}/teachers-{budget}"}})
    return TrainConfig.from_dict(settings)


def fit_missing_teachers(cfg, args, log) -> None:
    """The teacher fits of a variant with ``teacher.weight > 0`` that are not there yet (the fitter
    at its default 200 steps, 20 with ``--quick``); kept beside the dataset and shared by variants."""
    from quadtk.train import open_dataset, resolve_splits
    from quadtk.train.teacher import fit_teachers, teacher_fit_config

    train_infos, _ = resolve_splits(cfg.data, cfg.model.grid, log=log)
    frames = open_dataset(train_infos, cfg.data, cfg.model.image_size)
    report = fit_teachers(frames, cfg.teacher.folder, teacher_fit_config(cfg.model, iters=20 if args.quick else None))
    if report.done:
        log(f"teachers: {len(report.done)} frames fitted into {cfg.teacher.folder} ({report.seconds:.0f} s)")


def _state(run: Path) -> dict:
    p = run / "bench_state.json"
    return json.loads(p.read_text()) if p.exists() else {"train_seconds": 0.0, "done": False}


def _save_state(run: Path, state: dict) -> None:
    from quadtk.io.atomic import atomic_path

    run.mkdir(parents=True, exist_ok=True)
    with atomic_path(run / "bench_state.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(state, indent=2) + "\n")


def _result(args, name: str) -> dict | None:
    """The committed result of a variant (``--results``), if it matches ``--steps``; it may stop
    short of this call's target (:func:`_reached`)."""
    p = args.results / f"{name}.json"
    if not p.exists():
        return None
    r = json.loads(p.read_text())
    return r if r.get("steps") == args.steps else None


def _target(args) -> int:
    """The step every variant trains to: ``--stop-step`` of the ``--steps`` schedule."""
    return min(args.steps, args.stop_step or args.steps)


def _reached(args, r: dict) -> bool:
    """A result (or run state) is finished for this call: at the target step, or out of budget.
    A result that stopped earlier (a shorter ``--stop-step``) is shown as it is and trains on
    from its run folder when its variant is named again."""
    return r.get("step", 0) >= _target(args) or r.get("train_seconds", 0.0) >= args.budget * 60


def save_result(args, name: str, state: dict, info: dict) -> dict:
    """Keep a finished variant's figures and curves in ``--results`` (small JSON, kept in git:
    run folders with their checkpoints need not survive for the report)."""
    from quadtk.io.atomic import atomic_path

    r = {"variant": name, "steps": args.steps, "stop_step": args.stop_step or None, "step": state.get("step"), "train_seconds": state["train_seconds"],
         "budget_min": args.budget, "eval": state.get("eval"), "curve": variant_curve(args, name),
         "machine": info, "date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M"),
         "config": variant_config(name, args).to_dict()}
    args.results.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.results / f"{name}.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(r, indent=1) + "\n")
    return r


def train_variant(name: str, args, deadline: float, log) -> dict:
    """Train one variant until its steps or budget are used, or the call's deadline; returns its state."""
    from quadtk.train import train

    run = args.runs / name
    state = _state(run)
    cfg = variant_config(name, args)
    last = _target(args)
    state["done"] = _reached(args, state)
    if state["done"]:
        return state
    budget_left = args.budget * 60 - state["train_seconds"]
    call_left = deadline - time.monotonic()
    limit = min(budget_left, call_left)
    if limit <= 0:
        return state
    if cfg.teacher.weight > 0:
        fit_missing_teachers(cfg, args, log)
    log(f"{name}: training (budget left {budget_left / 60:.1f} min, this call {call_left / 60:.1f} min)")
    t0, base = time.monotonic(), state["train_seconds"]

    def keep_time(info: dict) -> None:  # a killed call keeps the time up to its last checkpoint
        if cfg.ckpt_every and info["step"] % cfg.ckpt_every == 0:
            _save_state(run, dict(state, train_seconds=base + time.monotonic() - t0, step=info["step"]))

    res = train(cfg, run, time_limit_s=limit, until_step=last, on_step=keep_time, log=log)
    state["train_seconds"] = base + time.monotonic() - t0
    state["step"] = res.step
    state["done"] = _reached(args, state)
    _save_state(run, state)
    if res.stopped_by_signal:  # SIGTERM: leave the benchmark, not just this variant
        log(f"{name}: stopped by SIGTERM at step {res.step}; the same command continues")
        raise SystemExit(143)
    return state


def _control_scores(scored) -> dict:
    """A CheckpointEval's scores with its frames' own images, with mean-colour images and (when it
    has them) with the next frame's images."""
    out = {"step": scored.step, **scored.result.to_dict(), "miou_mean_colour": scored.mean_colour.metrics.miou,
           "iou_mean_colour": scored.mean_colour.metrics.iou}
    if scored.other_frame is not None:
        out.update(miou_other_frame=scored.other_frame.metrics.miou, iou_other_frame=scored.other_frame.metrics.iou)
    return out


def evaluate_variant(name: str, args, log) -> dict:
    """Score the variant's last checkpoint on every validation frame and every frame of the synthetic
    layout-shift split, each with its own, mean-colour and the next frame's images (cached in
    bench_state.json)."""
    from quadtk.train import evaluate_checkpoint, load_model

    run = args.runs / name
    state = _state(run)
    if "eval" in state and state["eval"].get("step") == state.get("step") and "shift" in state["eval"]:
        return state["eval"]
    ckpt = run / "checkpoints" / "last.pt"
    log(f"{name}: evaluating step {state.get('step')} on every validation frame and the layout-shift split")
    loaded = load_model(ckpt, "cpu")  # one network for both splits
    scored = evaluate_checkpoint(ckpt, log=log, visible=True, mean_colour_images=True,
                                 other_frame_images=variant_config(name, args).data.synth_val >= 2, loaded=loaded)
    shifted = evaluate_checkpoint(ckpt, split="shift", log=log, mean_colour_images=True, other_frame_images=True,
                                  loaded=loaded)
    state["eval"] = {**_control_scores(scored), "shift": _control_scores(shifted)}
    _save_state(run, state)
    return state["eval"]


def prior_baseline(args, log) -> dict:
    from quadtk.train import VoxelPrior, evaluate, open_dataset, resolve_splits
    from quadtk.train.frames import shift_split

    cfg = variant_config("superquadric", args)
    path = args.results / "prior.json"
    if path.exists() and "shift" in (kept := json.loads(path.read_text())):
        return kept
    train_infos, val_infos = resolve_splits(cfg.data, cfg.model.grid, log=log)
    log("voxel prior: counting the training labels")
    prior = VoxelPrior.fit(open_dataset(train_infos, cfg.data, cfg.model.image_size))
    res = evaluate(prior, open_dataset(val_infos, cfg.data, cfg.model.image_size), visible=True)
    shifted = evaluate(prior, open_dataset(shift_split(cfg.data, cfg.model.grid, log=log), cfg.data, cfg.model.image_size))
    out = {**res.to_dict(), "shift": shifted.to_dict()}
    args.results.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    return out


def curves(args, names: list[str]) -> dict:
    """Per named variant with a curve: ``{"loss": [(step, loss)], "val": [(step, miou, iou)]}``."""
    return {name: c for name in names if (c := variant_curve(args, name)) is not None}


def variant_curve(args, name: str) -> dict | None:
    """A variant's curve from its committed result or its run folder's metrics.jsonl, whichever
    reaches the later step."""
    kept, run = (_result(args, name) or {}).get("curve"), run_curve(args.runs / name)
    return max((c for c in (kept, run) if c and c["loss"]), key=lambda c: c["loss"][-1][0], default=kept or run)


def _other_loss(name: str) -> bool:
    """Whether a variant trains with another loss than the default (its loss values are then on
    another scale)."""
    from quadtk.model.config import HeadConfig

    return variant_settings(name).get("model", {}).get("head", {}).get("loss_kind", HeadConfig.loss_kind) != HeadConfig.loss_kind


def run_curve(run: Path) -> dict | None:
    """A run folder's curves from its metrics.jsonl (None without one)."""
    p = run / "metrics.jsonl"
    if not p.exists():
        return None
    loss, val = [], []
    for line in p.read_text().splitlines():
        r = json.loads(line)
        if "loss" in r:
            loss.append((r["step"], r["loss"]))
        if "val" in r:
            val.append((r["step"], r["val"]["miou"], r["val"]["iou"]))
    return {"loss": loss, "val": val}


def plot(curve: dict, prior: dict | None, path: Path, val_frames: int = 0, all_frames: int = 0) -> None:
    """Training loss and periodic validation mIoU of every variant; the prior's mIoU as a line.

    ``val_frames`` / ``all_frames``: frames of the periodic validations and of the final scores
    (the prior is scored on all of them), for the labels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    tab20 = plt.get_cmap("tab20").colors
    colours = tab20[0::2] + tab20[1::2]  # one colour each for up to 20 variants, the strong ones first
    for i, (name, c) in enumerate(curve.items()):
        style = {"color": colours[i % len(colours)], "ls": "-" if i < len(colours) else "--"}
        if c["loss"]:
            a.plot(*zip(*c["loss"]), label=name + (" (its own loss)" if _other_loss(name) else ""), lw=1, **style)
        if c["val"]:
            steps, miou, _ = zip(*c["val"])
            b.plot(steps, miou, marker="o", ms=3, label=name, **style)
    if prior:
        b.axhline(prior["miou"], color="grey", ls="--", lw=1, label="voxel prior" + (f" ({all_frames} frames)" if all_frames else ""))
    a.set(xlabel="step", ylabel="training loss", yscale="log", title="training loss (10-step records)")
    b.set(xlabel="step", ylabel="val mIoU", title="validation mIoU (" + (f"first {val_frames} " if val_frames else "") + "held-out frames)")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    from quadtk.io.atomic import atomic_path

    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def bev_figure(args, names: list[str], path: Path, frame: int = 0, split: str = "val") -> Path | None:
    """Bird's-eye views of one frame of ``split`` (``val``: held out; ``shift``: the layout-shift
    split): its ground truth beside each named variant's prediction from its last checkpoint
    (variants without a run folder are left out)."""
    import torch

    from quadtk.data import collate_occupancy
    from quadtk.export.render import bev_image, compose_side_by_side, save_png
    from quadtk.train import load_model, open_dataset, resolve_splits
    from quadtk.train.frames import shift_split

    images, titles, ds = [], [], None
    for name in names:
        ckpt = args.runs / name / "checkpoints" / "last.pt"
        if not ckpt.exists():
            continue
        model, cfg, meta = load_model(ckpt, "cpu")
        if ds is None:
            quiet = lambda m: None  # noqa: E731
            infos = shift_split(cfg.data, cfg.model.grid, log=quiet) if split == "shift" else \
                resolve_splits(cfg.data, cfg.model.grid, log=quiet)[1]
            ds = open_dataset(infos, cfg.data, cfg.model.image_size)
            batch = collate_occupancy([ds[frame]])
            images.append(bev_image(batch["labels"][0].numpy(), scale=2))
            titles.append(f"ground truth ({'layout-shift' if split == 'shift' else 'held-out'} frame {frame})")
        with torch.no_grad():
            _, occ = model.predict(batch["images"], batch["lidar2img"])
        images.append(bev_image(occ.labels()[0].numpy(), scale=2))
        titles.append(f"{name}, step {meta['step']}")
    if len(images) < 2:
        return None
    return save_png(compose_side_by_side(images, titles), path, overwrite=True)


def _f(x, nd=4):
    return "—" if x is None else f"{x:.{nd}f}"


def val_table(curve: dict) -> list[str]:
    """The periodic validations side by side: one row per step, ``mIoU / IoU`` per variant (the
    same held-out frames at the same steps, so variants that stopped at different steps still
    compare where they overlap)."""
    names = [n for n in curve if curve[n].get("val")]
    if not names:
        return []
    at = {n: {s: (m, i) for s, m, i in curve[n]["val"]} for n in names}
    steps = sorted({s for n in names for s in at[n]})
    cell = lambda v: "—" if v is None else f"{v[0]:.3f} / {v[1]:.3f}"  # noqa: E731
    return ["| step | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1),
            *(f"| {s} | " + " | ".join(cell(at[n].get(s)) for n in names) + " |" for s in steps)]


#: Classes shown in their own columns of the table.
SHOWN_CLASSES = ("car", "pedestrian", "manmade", "vegetation")


def _scores(ev: dict | None) -> list[str]:
    """Of an eval: IoU, mIoU, the shown classes, the visible-voxel IoU / mIoU, the mIoU with
    mean-colour and with the next frame's images; then the layout-shift split's IoU, mIoU and its
    two image controls ("—" where an eval has no such figure)."""
    ev = ev or {}
    per, vis, sh = ev.get("per_class_iou") or {}, ev.get("visible") or {}, ev.get("shift") or {}
    return [_f(ev.get("iou")), _f(ev.get("miou")), *(_f(per.get(c), 3) for c in SHOWN_CLASSES),
            _f(vis.get("iou")), _f(vis.get("miou")), _f(ev.get("miou_mean_colour")), _f(ev.get("miou_other_frame")),
            _f(sh.get("iou")), _f(sh.get("miou")), _f(sh.get("miou_mean_colour")), _f(sh.get("miou_other_frame"))]


def shown(args, states: dict) -> list[str]:
    """The variants of the table: those named in this call and those with a result or a run folder
    that has trained (so a table shows its own rows, not every variant ever defined). ``states``:
    every known variant's standing, in table order (:func:`known_variants`, read once by ``main``)."""
    return [n for n in states if n in args.names or states[n].get("step")]


def report(args, info, states, evals, prior, cmd, curve: dict | None = None) -> tuple[list[list[str]], str]:
    rows = []
    for name in shown(args, states):
        st, ev = states.get(name, {}), evals.get(name)
        per_step = st.get("train_seconds", 0) / st["step"] if st.get("step") else None
        rows.append([name, str(st.get("step", 0)), f"{st.get('train_seconds', 0) / 60:.1f}", _f(per_step, 2),
                     "yes" if st.get("done") else "no", *_scores(ev), _f(ev and ev["latency_s"], 3)])
    if prior:
        rows.append(["voxel prior (no images)", "—", "—", "—", "—", *_scores(prior), "—"])
    headers = ["variant", "steps", "train min", "s/step", "finished", "IoU", "mIoU", *SHOWN_CLASSES,
               "visible IoU", "visible mIoU", "mIoU, mean-colour images", "mIoU, next frame's images",
               "shift IoU", "shift mIoU", "shift mIoU, mean-colour", "shift mIoU, next frame's", "eval s/frame"]
    date = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    start, end = markers(args.section)
    lines = [
        start,
        # a sub-section of BENCHMARKS.md's "Training the tiny network": one per budget
        f"### {args.budget:g} minutes of training, {args.steps}-step schedule (`--section {args.section}`, {date})",
        "",
        machine_line(info) + " Synthetic dataset (`quadtk synth` defaults: "
        f"{args.train_frames} train frames seed 0, {args.val_frames_total} held-out val frames seed 1, 224x400 images "
        f"resized to the preset's 112x200). Every variant: the paper's recipe on the tiny network (`tiny-paper` preset, "
        f"P = 600 learned primitives) with the variant's options on top, a {args.steps}-step schedule"
        + (f" trained to step {args.stop_step}" if args.stop_step else "")
        + f", at most {args.budget:.0f} min of training; scores of the last checkpoint on all held-out frames (SurroundOcc IoU and "
        "mIoU over classes 1-16), with their own images, with mean-colour images and with the next frame's; *shift*: the same on "
        f"the layout-shift split ({args.shift_frames} frames of the `boulevard` layout, seed 2: 3-4 lanes per direction, 5-7 m "
        "sidewalks, a median and a crossing road every time — `quadtk eval --split shift`); eval s/frame = median inference "
        "latency, batch 1, warm.",
        "",
        f"Command: `{cmd}`",
        "",
        "| " + " | ".join(headers) + " |",
        "|" + "---|" * len(headers),
        *("| " + " | ".join(r) + " |" for r in rows),
        "",
        f"Learning curves: `docs/{args.curves.name}`.",
        *(["", f"Validation during training (mIoU / IoU on the first {args.val_frames or args.val_frames_total} "
               "held-out frames, every variant at the same steps):", "", *vt] if (vt := val_table(curve or {})) else []),
        *([""] + [f"- {n}" for n in args.note] if args.note else []),
        end,
    ]
    return rows, "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help="comma-separated subset of the variants; a+b trains the combination of variants a and b "
                         "(their settings merged in order)")
    ap.add_argument("--steps", type=int, default=3600, help="steps per variant (default 3600)")
    ap.add_argument("--stop-step", type=int, default=0,
                    help="train each variant only to this step of the --steps schedule (0 = all of it); with it, "
                         "variants compare at the same step whatever the machine's load")
    ap.add_argument("--budget", type=float, default=120.0, help="training minutes per variant (default 120)")
    ap.add_argument("--max-minutes", type=float, default=1e9, help="stop this call after about this many minutes")
    ap.add_argument("--val-every", type=int, default=300, help="steps between validations for the curves")
    ap.add_argument("--val-frames", type=int, default=10, help="frames of those validations (0 = all)")
    ap.add_argument("--ckpt-every", type=int, default=100)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "synth", help="synthetic dataset root")
    ap.add_argument("--runs", type=Path, default=ROOT / "out" / "bench_train", help="run folders")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "bench_train",
                    help="finished variants' figures and curves (JSON, kept in git)")
    ap.add_argument("--quick", action="store_true", help="micro network, 4 + 2 frames (smoke test)")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md or the plot")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--section", default="bench_train",
                    help="the BENCHMARKS.md section the table goes to (default bench_train; its curves go to "
                         "docs/train_curves.png, another section's to docs/<section>_curves.png)")
    ap.add_argument("--note", action="append", default=[], help="a line added to the section (how the run went)")
    ap.add_argument("--keep-notes", action="store_true",
                    help="keep the section's notes already in BENCHMARKS.md (each once), then add the --note lines")
    ap.add_argument("--bev", default="", help="variants whose prediction of held-out frame 0 docs/train_bev.png shows "
                                              "beside its ground truth (bird's-eye view), e.g. superquadric,rays-placed")
    ap.add_argument("--bev-split", choices=("val", "shift"), default="val",
                    help="the split of that frame: val (held out) or shift (the layout-shift split)")
    args = ap.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    for n in names:
        if not is_variant(n):
            ap.error(f"unknown variant {n!r} (a variant or variants joined by +); known: {', '.join(VARIANTS)}")
    args.names = names
    args.curves = ROOT / "docs" / ("train_curves.png" if args.section == "bench_train" else f"{args.section}_curves.png")
    args.train_frames, args.val_frames_total = (4, 1) if args.quick else (200, 50)
    args.shift_frames = variant_config("superquadric", args).data.synth_shift  # for the table's text
    from rich.console import Console

    console = Console(width=max(Console().width, 140))
    log = lambda m: console.print(f"[dim]{m}[/dim]")  # noqa: E731
    deadline = time.monotonic() + args.max_minutes * 60
    for name in names:
        r = _result(args, name)
        if r is not None and _reached(args, r):
            continue
        state = train_variant(name, args, deadline, log)
        if state["done"]:
            evaluate_variant(name, args, log)
            save_result(args, name, _state(args.runs / name), machine())
    prior = prior_baseline(args, log)
    states, evals = {}, {}
    for n in known_variants(args):  # every variant's standing: its committed result, else its run folder
        r = _result(args, n)
        states[n] = ({"step": r["step"], "train_seconds": r["train_seconds"], "done": _reached(args, r)}
                     if r else _state(args.runs / n))
        if r and r.get("eval"):
            evals[n] = r["eval"]
    info = machine()
    if args.keep_notes:
        kept = section_notes(args.output, args.section)
        args.note = kept + [n for n in args.note if n not in kept]
    args_shown, skip = [], False  # the command without its --note lines (they follow the table)
    for a in (argv if argv is not None else sys.argv[1:]):
        if skip or a == "--note":
            skip = a == "--note"
            continue
        args_shown.append(a)
    cmd = command_line("benchmarks.bench_train", args_shown, info["threads"])
    curve = curves(args, shown(args, states))  # the table and the plot: the same variants
    rows, md = report(args, info, states, evals, prior, cmd, curve)
    for r in rows:
        console.print(" | ".join(r))
    if not args.no_write:
        plot(curve, prior, args.curves, args.val_frames, args.val_frames_total)
        write_section(args.output, args.section, md)
        console.print(f"wrote {args.output} and {args.curves.relative_to(ROOT)}")
        if args.bev and bev_figure(args, [n for n in args.bev.split(",") if n], ROOT / "docs" / "train_bev.png",
                                 split=args.bev_split):
            console.print("wrote docs/train_bev.png")
    return {"rows": rows, "markdown": md, "states": states, "evals": evals, "prior": prior}


if __name__ == "__main__":
    main()
