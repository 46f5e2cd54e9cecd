"""``quadtk train``: train the QuadricFormer network (resumable; one CPU or many GPUs with torchrun)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import PRINT_CONFIG_HELP, ProgressBar, checked, console, fail, print_config

HELP = (
    "Train the QuadricFormer network on camera frames with occupancy ground truth.\n\n"
    "Without --data it generates (once) and uses the synthetic dataset (200 train, 50 val frames in "
    "data/synth). Running it again on the same --out continues from the last checkpoint. For several "
    "GPUs or nodes start it with torchrun (one process per GPU): "
    "torchrun --nproc-per-node 8 -m quadtk_cli train --preset nuscenes-1600 --data infos_train.pkl ...\n\n"
    "Settings: options given here win over the --config file, the file over the model preset (--preset, "
    "else the file's model.preset, else tiny), the preset over the defaults; the file and the options "
    "change only the settings they name. --print-config shows the result."
)

#: The setting each option of ``quadtk train`` sets (a dotted path in :class:`quadtk.train.TrainConfig`).
SETTINGS = {
    "preset": "model.preset", "data": "data.train", "val_data": "data.val", "workers": "data.workers",
    "steps": "steps", "batch_size": "batch_size", "seed": "seed", "device": "device", "val_every": "val_every",
    "ckpt_every": "ckpt_every", "accumulate": "optim.accumulate", "lr": "optim.lr", "shape": "model.shape",
    "primitives": "model.anchors.num", "loss": "model.head.loss_kind", "weights": "model.backbone.weights",
}


def register(app: typer.Typer) -> None:
    app.command("train", help=HELP)(train_command)


def build_config(config: Path | None = None, **options):
    """``(TrainConfig, preset name)``: the defaults, the preset, the file ``config`` and the
    ``options`` (keyword per :data:`SETTINGS`; None = not given), each over the one before."""
    from quadtk.train import TrainConfig
    from quadtk.train.config import layered_settings

    given = {SETTINGS[k]: str(v) if isinstance(v, Path) else v for k, v in options.items()}
    d = layered_settings(config, given)
    return TrainConfig.from_dict(d), d["model"]["preset"]


def train_command(
    preset: Annotated[Optional[str], typer.Option(help="Model preset: tiny, tiny-paper (the paper's recipe on the tiny network), nuscenes-1600, nuscenes-6400, nuscenes-12800 (default: the --config file's model.preset, else tiny); wins over the file's.")] = None,
    config: Annotated[Optional[Path], typer.Option(help="TOML/JSON settings file, its train table: over the preset, under the options given here.")] = None,
    data: Annotated[Optional[Path], typer.Option(help="Training info pickle (or a folder with synth_infos_train.pkl); default: synthetic data.")] = None,
    val_data: Annotated[Optional[Path], typer.Option("--val-data", help="Validation info pickle (default: the train one with 'train' -> 'val').")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Run folder (default out/train/<preset>); an existing run continues.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Optimizer steps in all (default 4000; at least 1).")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", "-b", help="Frames per process per micro-batch (default 1; at least 1).")] = None,
    accumulate: Annotated[Optional[int], typer.Option(help="Micro-batches per optimizer step (default 1; at least 1).")] = None,
    lr: Annotated[Optional[float], typer.Option(help="Peak learning rate (default 4e-4; positive, at least optim.min_lr).")] = None,
    workers: Annotated[Optional[int], typer.Option(help="DataLoader worker processes (default 0: frames are read in the training process).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of initialisation, data order and augmentation (default 0; >= 0).")] = None,
    device: Annotated[Optional[str], typer.Option(help="auto (default), cpu or cuda.")] = None,
    shape: Annotated[Optional[str], typer.Option(help="superquadric or gaussian (overrides the preset).")] = None,
    primitives: Annotated[Optional[int], typer.Option("--primitives", "-p", help="Number of primitives (overrides the preset's, 600 in tiny; 0 = the anchors file's, with anchors.init = \"file\").")] = None,
    loss: Annotated[Optional[str], typer.Option(help="head (reference) or fit (overrides the preset).")] = None,
    weights: Annotated[Optional[Path], typer.Option(help="Pretrained trunk: torchvision ResNet or mmdet-style checkpoint.")] = None,
    val_every: Annotated[Optional[int], typer.Option("--val-every", help="Steps between validations (default 500; 0 = only at the end).")] = None,
    ckpt_every: Annotated[Optional[int], typer.Option("--ckpt-every", help="Steps between checkpoints (default 100; 0 = only at the end).")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Continue from this checkpoint (default: the run folder's newest).")] = None,
    until_step: Annotated[Optional[int], typer.Option("--until-step", help="Leave at this step of the --steps schedule, with a checkpoint (the schedule is not shortened; the same command without it continues).")] = None,
    time_limit: Annotated[Optional[float], typer.Option("--time-limit", help="Leave after the first step that ends this many seconds into the command, with a checkpoint (for jobs with a wall-clock limit).")] = None,
    threads: Annotated[Optional[int], typer.Option(help="CPU threads per process (default QUADTK_THREADS or all cores; 0 = all cores).")] = None,
    print_settings: Annotated[bool, typer.Option("--print-config", help=PRINT_CONFIG_HELP)] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    from quadtk.ops.runtime import set_threads
    from quadtk.train import CheckpointError, RunError, select_device, train

    try:
        cfg, preset_name = build_config(
            config, preset=preset, data=data, val_data=val_data, workers=workers, steps=steps, batch_size=batch_size,
            seed=seed, device=device, val_every=val_every, ckpt_every=ckpt_every, accumulate=accumulate, lr=lr,
            shape=shape, primitives=primitives, loss=loss, weights=weights)
    except ValueError as e:
        fail(e, code=2)
    if print_settings:
        print_config(cfg.to_dict())
    if until_step is not None and until_step < 1:
        fail(f"--until-step must be >= 1, got {until_step}", code=2)
    if time_limit is not None and not time_limit > 0:
        fail(f"--time-limit must be > 0 seconds, got {time_limit}", code=2)
    checked(set_threads, threads)
    checked(select_device, cfg.device)
    run_dir = out or Path("out") / "train" / preset_name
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

