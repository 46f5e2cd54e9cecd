"""``quadtk train``: train the QuadricFormer network (resumable; one CPU or many GPUs with torchrun)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import ProgressBar, console, fail

HELP = (
    "Train the QuadricFormer network on camera frames with occupancy ground truth.\n\n"
    "Without --data it generates (once) and uses the synthetic dataset (200 train, 50 val frames in "
    "data/synth). Running it again on the same --out continues from the last checkpoint. For several "
    "GPUs or nodes start it with torchrun (one process per GPU): "
    "torchrun --nproc-per-node 8 -m quadtk_cli train --preset nuscenes-1600 --data infos_train.pkl ..."
)


def register(app: typer.Typer) -> None:
    app.command("train", help=HELP)(train_command)


def build_config(preset, config, data, val_data, steps, batch_size, accumulate, lr, workers, seed, device, shape,
                 primitives, loss, val_every, ckpt_every, weights):
    """A TrainConfig from a file and/or a preset, with the options given on top."""
    from quadtk.train import TrainConfig

    d = TrainConfig.from_file(config).to_dict() if config else {}
    model = d.setdefault("model", {})
    if preset:
        model = {"preset": preset} if not config else {**model, "preset": preset}
    elif not config:
        model = {"preset": "tiny"}
    if shape:
        model["shape"] = shape
    if primitives:
        model.setdefault("anchors", {})["num"] = primitives
    if loss:
        model.setdefault("head", {})["loss"] = loss
    if weights:
        model.setdefault("backbone", {})["weights"] = str(weights)
    d["model"] = model
    data_over = {"train": str(data) if data else None, "val": str(val_data) if val_data else None, "workers": workers}
    d["data"] = {**d.get("data", {}), **{k: v for k, v in data_over.items() if v is not None}}
    top = dict(steps=steps, batch_size=batch_size, seed=seed, device=device, val_every=val_every, ckpt_every=ckpt_every)
    d.update({k: v for k, v in top.items() if v is not None})
    optim = {"accumulate": accumulate, "lr": lr}
    d["optim"] = {**d.get("optim", {}), **{k: v for k, v in optim.items() if v is not None}}
    return TrainConfig.from_dict(d)


def train_command(
    preset: Annotated[Optional[str], typer.Option(help="Model preset: tiny (default), nuscenes-1600, nuscenes-6400, nuscenes-12800.")] = None,
    config: Annotated[Optional[Path], typer.Option(help="TOML/JSON settings file, its train table (options given here win).")] = None,
    data: Annotated[Optional[Path], typer.Option(help="Training info pickle (or a folder with synth_infos_train.pkl); default: synthetic data.")] = None,
    val_data: Annotated[Optional[Path], typer.Option("--val-data", help="Validation info pickle (default: the train one with 'train' -> 'val').")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Run folder (default out/train/<preset>); an existing run continues.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Optimizer steps in all (default 4000).")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", "-b", help="Frames per process per micro-batch (default 1).")] = None,
    accumulate: Annotated[Optional[int], typer.Option(help="Micro-batches per optimizer step (default 1).")] = None,
    lr: Annotated[Optional[float], typer.Option(help="Peak learning rate (default 4e-4).")] = None,
    workers: Annotated[Optional[int], typer.Option(help="DataLoader worker processes (default 0).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of initialisation, data order and augmentation (default 0).")] = None,
    device: Annotated[Optional[str], typer.Option(help="auto (default), cpu or cuda.")] = None,
    shape: Annotated[Optional[str], typer.Option(help="superquadric or gaussian (overrides the preset).")] = None,
    primitives: Annotated[Optional[int], typer.Option("--primitives", "-p", help="Number of primitives (overrides the preset).")] = None,
    loss: Annotated[Optional[str], typer.Option(help="head (reference) or fit (overrides the preset).")] = None,
    weights: Annotated[Optional[Path], typer.Option(help="Pretrained trunk: torchvision ResNet or mmdet-style checkpoint.")] = None,
    val_every: Annotated[Optional[int], typer.Option("--val-every", help="Steps between validations (default 500).")] = None,
    ckpt_every: Annotated[Optional[int], typer.Option("--ckpt-every", help="Steps between checkpoints (default 100).")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Continue from this checkpoint (default: the run folder's newest).")] = None,
    until_step: Annotated[Optional[int], typer.Option("--until-step", help="Leave at this step of the --steps schedule, with a checkpoint (the schedule is not shortened; the same command without it continues).")] = None,
    time_limit: Annotated[Optional[float], typer.Option("--time-limit", help="Leave after the first step that ends this many seconds into the command, with a checkpoint (for jobs with a wall-clock limit).")] = None,
    threads: Annotated[Optional[int], typer.Option(help="CPU threads per process (default QUADTK_THREADS or all cores; 0 = all cores).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    from quadtk.train import CheckpointError, RunError, train

    try:
        cfg = build_config(preset, config, data, val_data, steps, batch_size, accumulate, lr, workers, seed, device,
                           shape, primitives, loss, val_every, ckpt_every, weights)
    except ValueError as e:
        fail(e, code=2)
    if until_step is not None and until_step < 1:
        fail(f"--until-step must be >= 1, got {until_step}", code=2)
    if time_limit is not None and not time_limit > 0:
        fail(f"--time-limit must be > 0 seconds, got {time_limit}", code=2)
    _threads(threads)
    run_dir = out or Path("out") / "train" / (preset or "tiny")
    if not quiet:
        console.print(f"run {run_dir}; settings:")
        console.print_json(json.dumps(cfg.to_dict()))
    try:
        with ProgressBar("train", cfg.steps, quiet) as bar:
            result = train(cfg, run_dir, resume=resume, until_step=until_step, time_limit_s=time_limit, log=console.print,
                           on_step=lambda r: bar.update(r["step"], f"loss {r['loss']:.4f}  lr {r['lr']:.2e}  {r['frames_per_s']:.2f} frames/s"))
    except (RunError, CheckpointError, FileNotFoundError, FloatingPointError) as e:
        fail(_with_hint(e))
    except KeyboardInterrupt:
        fail(f"interrupted; continue with: quadtk train --out {run_dir}", code=130)
    if result.stopped_by_signal:
        fail(f"stopped by SIGTERM at step {result.step}; continue with: quadtk train --out {run_dir}", code=143)
    if result.step < cfg.steps:  # --until-step or --time-limit
        again = " without --until-step" if until_step is not None and result.step >= until_step else ""
        console.print(f"left at step {result.step} of {cfg.steps} with a checkpoint; the same command{again} continues")
    best = result.best
    if result.final is not None:
        console.print(f"step {result.step}: val IoU {result.final['iou']:.4f}, mIoU {result.final['miou']:.4f}"
                      + (f"; best mIoU {best['miou']:.4f} at step {best['step']}" if best else ""))
    console.print(f"checkpoints in {run_dir / 'checkpoints'}; TensorBoard: tensorboard --logdir {run_dir / 'tb'}")


def _with_hint(error: Exception) -> str:
    """The library's one line, with the option that gets past it where there is one."""
    from quadtk.train import RunError, SettingsDiffer

    if isinstance(error, SettingsDiffer):
        return f"{error}; use another --out folder to start a new run"
    if isinstance(error, RunError) and error.older is not None:
        return f"{error}; resume from an older one with --resume {error.older}"
    return str(error)


def _threads(threads: int | None) -> None:
    """torch and Taichi threads: ``--threads``, else QUADTK_THREADS, else all cores (0 = all cores)."""
    from quadtk.ops import runtime

    try:
        runtime.set_threads(threads)
    except ValueError as e:
        fail(e, code=2)
