"""Memorisation benchmark: can the network learn the frames it is trained on?

    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_memorise                  # the default rows
    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_memorise --variants tiny,lr-anchors10 --frames 1

The fast screen for the learning options (a few minutes a row, where a held-out comparison takes
20 minutes to two hours): the network is trained on ``F`` synthetic training frames for ``S``
steps (no augmentation, warm-up ``S / 10``) and scored on **those same frames** — held-out frames
ask a different question. Beside it, the fitter's ceiling on the same frames: ``quadtk fit`` with
the network's number of learned primitives and its ranges of semi-axes and exponents, i.e. what
the same primitives can express when every one of them is optimised directly. Rows: 1 frame for
300 steps and 10 frames for 600 (``--frames`` / ``--steps`` pick others).

Every variant is the ``tiny`` preset (``quadtk train``'s default) with the variant's settings on
top (dotted keys, ``quadtk.io.settings.nested_settings``). Each row trains in its own run folder
(``--runs``) and resumes from it; a finished row's figures go to ``--results``
(``benchmarks/results/bench_memorise/<variant>-<F>f-<S>.json``, kept in git), the fitter's ceiling
per frame set to ``ceiling-<F>f.json``. The table goes between ``<!-- bench_memorise:start -->``
and ``<!-- bench_memorise:end -->`` of BENCHMARKS.md. CPU training is bit-reproducible for a
thread count, so a row's scores do not depend on the machine's load; its s/step does.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: make the project importable
    sys.path.insert(0, str(ROOT))
import benchmarks._env  # noqa: E402,F401  (thread defaults before torch)
from benchmarks._report import command_line, machine, machine_line, markers, write_section  # noqa: E402
from benchmarks.bench_train import QUICK_MODEL  # noqa: E402  (the micro network of --quick)
from quadtk.io.settings import nested_settings  # noqa: E402

#: Each variant's settings over ``tiny`` (dotted keys of the ``train`` table).
VARIANTS = {name: nested_settings(dotted) for name, dotted in {
    "tiny": {},
    "tiny-paper": {"model.preset": "tiny-paper"},
    # learning rates for a few thousand steps (design §11.6): per group, then all together
    "lr-anchors10": {"optim.lr_mult.anchors": 10.0},
    "lr-refine3": {"optim.lr_mult.refine": 3.0},
    "lr-heads3": {"optim.lr_mult.heads": 3.0},
    "lr-x3": {"optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4},
    "lr-x3-anchors10": {"optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4, "optim.lr_mult.anchors": 10.0},
    "lr-x6": {"optim.lr": 2.4e-3, "optim.min_lr": 2.4e-4},
    # every placed anchor pulled to its ray's ground-truth first hit (design §10.9)
    "pull1": {"model.anchors.placed_pull": 1.0},
    # the set loss toward each frame's fitted primitives (design §11.7; the fits are made once)
    "teacher1": {"teacher.weight": 1.0},
    "lr-x3-teacher1": {"optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4, "teacher.weight": 1.0},
    "lr-x3-teacher01": {"optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4, "teacher.weight": 0.1},
    "lr-x6-teacher01": {"optim.lr": 2.4e-3, "optim.min_lr": 2.4e-4, "teacher.weight": 0.1},
    "lr-x3-teacher03": {"optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4, "teacher.weight": 0.3},
    "lr-x3-teacher01-keep": {"optim.lr": 1.2e-3, "optim.min_lr": 1.2e-4, "teacher.weight": 0.1, "teacher.unmatched": 0.0},
}.items()}
#: The rows of a plain call: (frames, steps).
ROWS = ((1, 300), (10, 600))
def frames_root(args, frames: int) -> Path:
    """The synthetic dataset of the first ``frames`` training frames (frame i's scene depends on
    (seed, i) only, so they are the common training set's first frames)."""
    return args.data / f"memorise-{frames}"


def row_config(name: str, frames: int, steps: int, args):
    """The :class:`quadtk.train.TrainConfig` of a row: its frames are both the training and the
    validation set, no augmentation, warm-up a tenth of the steps, validation at thirds."""
    from quadtk.io.settings import merge_settings
    from quadtk.train import TrainConfig, resolve_splits

    model = {"preset": "tiny", **(QUICK_MODEL if args.quick else {})}
    base = TrainConfig.from_dict({"model": model, "data": {"synth_root": str(frames_root(args, frames)),
                                                           "synth_train": frames, "synth_val": 1}})
    train_infos, _ = resolve_splits(base.data, base.model.grid, log=args.log)  # generated once
    extra = {}
    if VARIANTS[name].get("teacher", {}).get("weight", 0) > 0:
        extra = {"teacher": {"folder": str(teachers(base, train_infos, frames, args))}}
    settings = merge_settings({
        "model": model, "steps": steps, "seed": 0, "device": "cpu", "log_every": max(1, min(10, steps // 10)),
        "val_every": max(1, steps // 3), "ckpt_every": max(1, min(100, steps // 3)),
        "data": {"train": str(train_infos), "val": str(train_infos), "augment": False},
        "optim": {"warmup": max(1, steps // 10)},
        **extra,
    }, VARIANTS[name])
    return TrainConfig.from_dict(settings)


def teachers(base, train_infos: Path, frames: int, args) -> Path:
    """The teacher fits of a frame set (made once, beside its dataset; the network's budget and
    ranges, :func:`quadtk.train.teacher.teacher_fit_config`)."""
    from quadtk.train import open_dataset
    from quadtk.train.teacher import fit_teachers, teacher_fit_config

    folder = frames_root(args, frames) / f"teachers-{base.model.anchors.num}{'-quick' if args.quick else ''}"
    frames_set = open_dataset(train_infos, base.data, base.model.image_size)
    rep = fit_teachers(frames_set, folder, teacher_fit_config(base.model, iters=20 if args.quick else None),
                       on_frame=lambda n, st: args.log(f"teacher {n}: {st}"))
    if rep.failed:
        raise SystemExit(f"{folder}: {len(rep.failed)} teacher fits failed (first: {next(iter(rep.failed.items()))})")
    return folder


def row_name(name: str, frames: int, steps: int) -> str:
    return f"{name}-{frames}f-{steps}"


def _records(run: Path) -> list[dict]:
    p = run / "metrics.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.exists() else []


def train_row(name: str, frames: int, steps: int, args) -> dict:
    """Train (or resume) a row and return its figures (also written to ``--results``)."""
    from quadtk.train import train

    out = args.results / f"{row_name(name, frames, steps)}.json"
    if out.exists():
        return json.loads(out.read_text())
    cfg = row_config(name, frames, steps, args)
    run = args.runs / row_name(name, frames, steps)
    args.log(f"{row_name(name, frames, steps)}: training {steps} steps on {frames} frame(s) in {run}")
    res = train(cfg, run, log=lambda m: None)
    recs = _records(run)
    val = [[r["step"], r["val"]["iou"], r["val"]["miou"]] for r in recs if "val" in r]
    rates = [r["frames_per_s"] for r in recs if r.get("frames_per_s")]
    final = next(r["val"] for r in reversed(recs) if "val" in r and r["step"] == res.step)
    row = {"variant": name, "frames": frames, "steps": steps, "step": res.step, "iou": final["iou"],
           "miou": final["miou"], "per_class_iou": final["per_class_iou"], "curve": val,
           "s_per_step": 1.0 / statistics.median(rates) if rates else None, "machine": machine(),
           "date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M")}
    args.results.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(row, indent=2) + "\n")
    return row


def ceiling(frames: int, args) -> dict:
    """The fitter on each of the frames with the network's learned-primitive budget and ranges."""
    from quadtk.fit import fit
    from quadtk.train import open_dataset
    from quadtk.train.teacher import teacher_fit_config

    out = args.results / f"ceiling-{frames}f.json"
    if out.exists():
        return json.loads(out.read_text())
    cfg = row_config("tiny", frames, 1, args)
    m = cfg.model
    r = m.ranges
    fit_cfg = teacher_fit_config(m, iters=20 if args.quick else None)
    ds = open_dataset(Path(cfg.data.train), cfg.data, m.image_size)
    ious, mious, secs = [], [], []
    for i in range(len(ds)):
        gt = ds.ground_truth(i)
        t0 = time.perf_counter()
        res = fit(gt.labels, m.grid, fit_cfg, valid=gt.mask)
        secs.append(time.perf_counter() - t0)
        ious.append(res.metrics.iou)
        mious.append(res.metrics.miou)
        args.log(f"ceiling: frame {i}: IoU {res.metrics.iou:.3f} mIoU {res.metrics.miou:.3f} ({secs[-1]:.0f} s)")
    row = {"frames": frames, "primitives": m.anchors.num, "scale_max": r.scale_max, "eps": [r.eps_min, r.eps_max],
           "iou": statistics.mean(ious), "miou": statistics.mean(mious), "fit_s": statistics.mean(secs),
           "machine": machine()}
    args.results.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(row, indent=2) + "\n")
    return row


def report(args, rows: list[dict], ceilings: dict, cmd: str) -> str:
    start, end = markers(args.section)
    date = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    lines = [start, f"## Memorisation: the network on its own training frames (`benchmarks/bench_memorise.py`, {date})", "",
             machine_line(machine()) + " The `tiny` preset (600 learned + 432 placed primitives) with each variant's "
             "settings, trained on the first F synthetic training frames (seed 0) for S steps, batch 1, no augmentation, "
             "warm-up S/10, and scored on the same frames (SurroundOcc IoU, mIoU over classes 1-16). Fitter ceiling: "
             "`quadtk fit` of each frame with the network's 600 learned primitives and its ranges (semi-axes up to "
             f"{ceilings and next(iter(ceilings.values()))['scale_max']} m), mean over the frames. s/step: median over the "
             "log records of one run (its machine's load is in the notes).", "",
             f"Command: `{cmd}`", "",
             "| variant | frames | steps | IoU | mIoU | IoU / mIoU at S/3, 2S/3 | s/step | fitter ceiling IoU / mIoU |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = ceilings.get(r["frames"])
        mid = ", ".join(f"{iou:.3f} / {miou:.3f}" for s, iou, miou in r["curve"] if s < r["steps"])
        lines.append(f"| {r['variant']} | {r['frames']} | {r['steps']} | {r['iou']:.3f} | {r['miou']:.3f} | {mid} | "
                     f"{r['s_per_step']:.2f} | " + (f"{c['iou']:.3f} / {c['miou']:.3f}" if c else "—") + " |")
    lines += [*([""] + [f"- {n}" for n in args.note] if args.note else []), end]
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default="tiny", help="comma-separated variants (default tiny); known: " + ", ".join(VARIANTS))
    ap.add_argument("--frames", type=int, default=0, help="train frames of the one row to run (0: the default rows)")
    ap.add_argument("--steps", type=int, default=0, help="steps of that row (default 300 per frame up to 600)")
    ap.add_argument("--no-ceiling", action="store_true", help="leave out the fitter's ceiling")
    ap.add_argument("--data", type=Path, default=ROOT / "data", help="where the frame sets are generated")
    ap.add_argument("--runs", type=Path, default=ROOT / "out" / "bench_memorise", help="run folders")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "bench_memorise",
                    help="finished rows' figures (JSON, kept in git)")
    ap.add_argument("--quick", action="store_true", help="micro network, 3 steps (smoke test)")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--section", default="bench_memorise")
    ap.add_argument("--note", action="append", default=[], help="a line added to the section (how the runs went)")
    args = ap.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    for n in names:
        if n not in VARIANTS:
            ap.error(f"unknown variant {n!r}; known: {', '.join(VARIANTS)}")
    if args.frames < 0 or args.steps < 0:
        ap.error("--frames and --steps must be >= 0")
    plan = [(args.frames, args.steps or min(600, 300 * args.frames))] if args.frames else list(ROWS)
    from rich.console import Console

    console = Console(width=max(Console().width, 140))
    args.log = lambda m: console.print(f"[dim]{m}[/dim]")
    rows = [train_row(n, f, s, args) for f, s in plan for n in names]
    ceilings = {} if args.no_ceiling else {f: ceiling(f, args) for f, _ in plan}
    # every finished row of the results folder, in variant order, so a call with one variant keeps the others
    kept = [json.loads(p.read_text()) for p in sorted(args.results.glob("*.json")) if not p.name.startswith("ceiling-")]
    order = {n: i for i, n in enumerate(VARIANTS)}
    table = sorted({row_name(r["variant"], r["frames"], r["steps"]): r for r in kept + rows}.values(),
                   key=lambda r: (r["frames"], r["steps"], order.get(r["variant"], len(order))))
    for p in sorted(args.results.glob("ceiling-*.json")):
        c = json.loads(p.read_text())
        ceilings.setdefault(c["frames"], c)
    given = list(argv if argv is not None else sys.argv[1:])
    shown_argv = [a for i, a in enumerate(given) if a != "--note" and (i == 0 or given[i - 1] != "--note")]  # notes go below
    md = report(args, table, ceilings, command_line("benchmarks.bench_memorise", shown_argv, int(machine()["threads"])))
    console.print(md)
    if not args.no_write:
        write_section(args.output, args.section, md)
    return {"rows": table, "ceilings": ceilings, "markdown": md}


if __name__ == "__main__":
    main()
