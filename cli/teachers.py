"""``quadtk teachers``: fit the teacher primitives of a training set (for ``teacher.weight``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import ProgressBar, checked, console, fail, fitter_process

HELP = (
    "Fit the teacher primitives of a training set: each frame's ground truth, fitted (quadtk fit) with "
    "the network's primitive budget, shape and ranges, for the set loss that pulls the network's "
    "primitives onto them (settings teacher.weight and teacher.folder; docs/design.md section 11.7).\n\n"
    "The frames and the network come from quadtk train's settings (--config, --preset, --data; without "
    "--data the synthetic training set). Resumable: finished frames are kept. Shardable: --shard i/n "
    "(default torchrun's RANK/WORLD_SIZE) for processes side by side. A frame whose fit fails is "
    "reported and the others go on; the command then exits with code 1."
)


def register(app: typer.Typer) -> None:
    app.command("teachers", help=HELP)(teachers_command)


def default_folder(train_infos: Path, primitives: int) -> Path:
    """Where the teachers of a training set go unless told: beside its infos, ``teachers-<P>``."""
    return Path(train_infos).parent / f"teachers-{primitives}"


def teachers_command(
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Teacher folder (default: the settings' teacher.folder, else teachers-<P> beside the training infos).")] = None,
    preset: Annotated[Optional[str], typer.Option(help="Model preset whose budget and ranges the fits take (as quadtk train's).")] = None,
    config: Annotated[Optional[Path], typer.Option(help="quadtk train's TOML/JSON settings file.")] = None,
    data: Annotated[Optional[Path], typer.Option(help="Training info pickle (default: the synthetic training set).")] = None,
    iters: Annotated[Optional[int], typer.Option(help="The fitter's maximum Adam steps per frame (default its own, 200; >= 1).")] = None,
    shard: Annotated[Optional[str], typer.Option(help="This process's share i/n of the frames.")] = None,
    threads: Annotated[Optional[int], typer.Option(help="CPU threads (default QUADTK_THREADS or all cores; 0 = all cores).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    fitter_process()  # before torch: OpenMP workers that sleep when idle
    from quadtk.ops.runtime import set_threads
    from quadtk.parallel import parse_shard
    from quadtk.train import open_dataset, resolve_splits
    from quadtk.train.teacher import TeacherError, fit_teachers, teacher_fit_config

    from .train import build_config

    try:
        cfg, _ = build_config(config, preset=preset, data=data)
        sh = parse_shard(shard)
    except ValueError as e:
        fail(e, code=2)
    if iters is not None and iters < 1:
        fail(f"--iters must be >= 1, got {iters}", code=2)
    checked(set_threads, threads)
    train_infos, _ = checked(resolve_splits, cfg.data, cfg.model.grid, log=console.print)
    frames = checked(open_dataset, train_infos, cfg.data, cfg.model.image_size)
    folder = out or (Path(cfg.teacher.folder) if cfg.teacher.folder else default_folder(train_infos, cfg.model.anchors.num))
    fit_cfg = teacher_fit_config(cfg.model, iters=iters)
    mine = len(range(sh[0], len(frames), sh[1]))
    if not quiet:
        console.print(f"teachers of {train_infos} ({mine} of {len(frames)} frames, shard {sh[0]}/{sh[1]}) into {folder}: "
                      f"{fit_cfg.primitives} {fit_cfg.shape}s, semi-axes {fit_cfg.ranges.scale_min}-{fit_cfg.ranges.scale_max} m")
    with ProgressBar("teachers", mine, quiet) as bar:
        seen = []

        def on_frame(name, status):
            seen.append(name)
            bar.update(len(seen), f"{name}: {status}")
            if status.startswith("failed") and not quiet:
                console.print(f"{name}: {status}")

        try:
            report = fit_teachers(frames, folder, fit_cfg, shard=sh, on_frame=on_frame)
        except TeacherError as e:
            fail(e)
    console.print(f"shard {sh[0]}/{sh[1]}: {len(report.done)} fitted, {len(report.skipped)} already done, "
                  f"{len(report.failed)} failed ({report.seconds:.0f} s); train with teacher.folder = \"{folder}\" "
                  "and teacher.weight > 0")
    if report.failed:
        raise typer.Exit(1)
