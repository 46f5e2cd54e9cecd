"""``quadtk fit``: fit semantic superquadrics to a voxel grid, a folder of grids or an infos pickle."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import PRINT_CONFIG_HELP, ProgressBar, checked, console, fail, fitter_process, print_config

HELP = (
    "Fit semantic superquadrics to ground-truth voxel occupancy.\n\n"
    "GRID is a SurroundOcc .npy, an Occ3D labels.npz, a dense .npy/.npz volume, a folder of such files, "
    "or an infos pickle (dataset mode: resumable, shardable). Without GRID the built-in procedural "
    "driving scene is fitted. Writes primitives.safetensors and metrics.json to the output folder.\n\n"
    "Settings: options given here win over the --config file, the file over the defaults; the file and the "
    "options change only the settings they name. --print-config shows the result."
)


def register(app: typer.Typer) -> None:
    app.command("fit", help=HELP)(fit_command)


def fit_command(
    grid: Annotated[Optional[Path], typer.Argument(help="Grid file, folder of grids or infos pickle; default: built-in scene.")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output folder (default out/fit/<name>).")] = None,
    primitives: Annotated[Optional[str], typer.Option("--primitives", "-p", help="Number of primitives P (default 1600), or 'auto': the smallest P that reaches IoU 0.99 and mIoU 0.98 (auto.iou, auto.miou in --config), grown from 32 without refitting from scratch.")] = None,
    shape: Annotated[Optional[str], typer.Option(help="superquadric (default), or gaussian (eps fixed to 1).")] = None,
    iters: Annotated[Optional[int], typer.Option(help="Maximum Adam steps (default 200; 0 = evaluate the initialisation only).")] = None,
    loss: Annotated[Optional[str], typer.Option(help="fit (default: penalises false positives) or head (reference).")] = None,
    device: Annotated[Optional[str], typer.Option(help="cpu or cuda.")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Random seed (default 0; >= 0).")] = None,
    scale_min: Annotated[Optional[float], typer.Option(help="Smallest semi-axis in metres (default 0.1).")] = None,
    scale_max: Annotated[Optional[float], typer.Option(help="Largest semi-axis in metres (default 12).")] = None,
    config: Annotated[Optional[Path], typer.Option(help="JSON or TOML file of settings, its fit table: over the defaults, under the options given here.")] = None,
    origin: Annotated[Optional[str], typer.Option(help="Grid origin x,y,z for dense volumes without one.")] = None,
    voxel_size: Annotated[Optional[float], typer.Option(help="Voxel size in metres (positive) for dense volumes without one.")] = None,
    save_prediction: Annotated[bool, typer.Option("--save-prediction", help="Also write the predicted grid.")] = False,
    shard: Annotated[Optional[str], typer.Option(help="Dataset mode: this process's share i/n (default torchrun's RANK/WORLD_SIZE).")] = None,
    threads: Annotated[Optional[int], typer.Option(help="CPU threads (default QUADTK_THREADS or all cores; 0 = all cores).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs.")] = False,
    print_settings: Annotated[bool, typer.Option("--print-config", help=PRINT_CONFIG_HELP)] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar or table.")] = False,
) -> None:
    fitter_process()  # before torch: OpenMP workers that sleep when idle
    from quadtk.core.device import resolve_device
    from quadtk.fit import FitConfig
    from quadtk.fit.run import FitInput, builtin_scene, fit_one
    from quadtk.io import GridFormatError, load_grid
    from quadtk.ops.runtime import set_threads

    try:
        with warnings.catch_warnings(record=True) as moved:
            warnings.simplefilter("always", FutureWarning)
            cfg = FitConfig.from_file(config) if config else FitConfig()
        for w in moved:
            typer.echo(f"warning: {config}: {w.message}", err=True)
        overrides = {"primitives": primitives, "shape": shape, "optim.iters": iters, "loss.kind": loss,
                     "device": device, "seed": seed, "ranges.scale_min": scale_min, "ranges.scale_max": scale_max}
        cfg = cfg.updated({k: v for k, v in overrides.items() if v is not None})
        grid_kw = {}
        if origin is not None:
            try:
                grid_kw["origin"] = tuple(float(v) for v in origin.split(","))
            except ValueError:
                grid_kw["origin"] = ()
            if len(grid_kw["origin"]) != 3:
                raise ValueError(f"--origin must be three numbers x,y,z, got {origin!r}")
        if voxel_size is not None:
            if not voxel_size > 0:
                raise ValueError(f"--voxel-size must be positive, got {voxel_size}")
            grid_kw["voxel_size"] = voxel_size
    except ValueError as e:
        fail(str(e), code=2)
    if print_settings:
        print_config(cfg.to_dict())
    n_threads = checked(set_threads, threads)
    checked(resolve_device, cfg.device)

    if grid is not None and (grid.is_dir() or grid.suffix == ".pkl"):
        _dataset(grid, out, cfg, shard, force, save_prediction, quiet)
        return
    try:
        item = builtin_scene() if grid is None else FitInput(grid.stem, load_grid(grid, **grid_kw))
    except GridFormatError as e:
        fail(str(e))
    target = out or Path("out") / "fit" / item.name
    if not quiet:
        occ = item.occupancy
        count = "an automatic number of" if cfg.primitives == "auto" else cfg.primitives
        console.print(f"fitting {count} {cfg.shape}s to {occ.source} "
                      f"({occ.num_occupied} occupied voxels, grid {occ.grid.shape}) on {cfg.device}, {n_threads} threads")
    try:
        with ProgressBar("fit", cfg.optim.iters, quiet) as bar:
            stage = [1]

            def show(r: dict) -> None:
                if r.get("stage", 1) != stage[0]:  # primitives = auto: a new stage with another P
                    stage[0] = r["stage"]
                    bar.restart(cfg.auto.stage_iters, f"fit P={r['primitives']}")
                bar.update(r["iteration"], f"loss {r['loss']:.4f}  IoU {r['iou']:.4f}  mIoU {r['miou']:.4f}")

            result, summary = fit_one(item, target, cfg, overwrite=force, save_prediction=save_prediction, progress=show)
    except (ValueError, FloatingPointError) as e:  # an existing output: the --force hint is added on the way out
        fail(str(e))
    if not quiet:
        _print_table(summary)
        console.print(f"wrote {target}/primitives.safetensors and metrics.json")


def _dataset(source, out, cfg, shard, force, save_prediction, quiet):
    from quadtk.fit.run import fit_dataset
    from quadtk.parallel import parse_shard

    try:
        sh = parse_shard(shard)
    except ValueError as e:
        fail(str(e), code=2)
    if out is None:
        fail("dataset mode needs --out FOLDER", code=2)
    out.mkdir(parents=True, exist_ok=True)

    def on_frame(name, status, metrics):
        if quiet:
            return
        extra = f" IoU {metrics['iou']:.4f} mIoU {metrics['miou']:.4f} {metrics['seconds']:.1f}s" if metrics else ""
        console.print(f"[{sh[0]}/{sh[1]}] {name}: {status}{extra}")

    try:
        report = fit_dataset(source, out, cfg, shard=sh, overwrite=force, save_prediction=save_prediction,
                             on_frame=on_frame)
    except ValueError as e:
        fail(str(e))
    means = ""
    if report.done:
        means = f"; over the {len(report.done)} fitted: mean IoU {report.mean('iou'):.4f}, mean mIoU {report.mean('miou'):.4f}"
    console.print(f"shard {sh[0]}/{sh[1]}: {len(report.done)} fitted, {len(report.skipped)} already done, "
                  f"{len(report.failed)} failed{means}")
    if report.failed:
        raise typer.Exit(1)


def _print_table(summary: dict) -> None:
    from rich.table import Table

    title = (f"{summary['primitives']} {summary['shape']}s, {summary['iterations']} iterations, "
             f"{summary['seconds']:.1f} s ({summary['stopped']})")
    auto = summary.get("auto")
    if auto:
        seen = ", ".join(f"{s['primitives']}: {s['iou']:.3f}/{s['miou']:.3f}" for s in auto["stages"])
        title += (f"\nP chosen automatically ({'reached' if auto['reached'] else 'MISSED'} IoU {auto['targets']['iou']}"
                  f" / mIoU {auto['targets']['miou']}); P: IoU/mIoU seen {seen}")
    t = Table(title=title)
    t.add_column("class")
    t.add_column("IoU", justify="right")
    for name, v in summary["per_class_iou"].items():
        if v is not None:
            t.add_row(name, f"{v:.4f}")
    t.add_section()
    t.add_row("[b]IoU (occupied)[/b]", f"[b]{summary['iou']:.4f}[/b]")
    t.add_row("[b]mIoU (classes present)[/b]", f"[b]{summary['miou']:.4f}[/b]")
    console.print(t)
