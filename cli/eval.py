"""``quadtk eval``: IoU, mIoU and per-class IoU of a trained network, with its latency and memory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import ProgressBar, checked, console, fail

HELP = (
    "Evaluate a checkpoint: SurroundOcc IoU (occupied vs empty) and mIoU over classes 1-16, a per-class "
    "table, inference latency (median over frames, batch 1, warm) and peak memory. The Occ3D camera mask "
    "restricts the metric when the data has one. The same figures over the camera-visible voxels (reached by "
    "some camera ray at or before its first occupied voxel) follow, unless --no-visible. With --controls the "
    "frames are scored twice more: with every image replaced by its mean colour, and with every frame given "
    "the next frame's images — what the images of this scene earn. Writes the figures as JSON.\n\n"
    "Settings: the network and the data settings (image and ground-truth folders, format, the run's "
    "splits) come from the checkpoint; the options given here win over them."
)


def register(app: typer.Typer) -> None:
    app.command("eval", help=HELP)(eval_command)


def eval_command(
    checkpoint: Annotated[Path, typer.Argument(help="A checkpoint of quadtk train (e.g. RUN/checkpoints/best.pt).")],
    data: Annotated[Optional[Path], typer.Option(help="Info pickle to evaluate on (default: the run's data, --split); wins over --split.")] = None,
    split: Annotated[str, typer.Option(help="val (default), train, or shift (the synthetic layout-shift split: boulevard "
                                            "layout, generated on first use; synthetic runs only): which split, without --data.")] = "val",
    frames: Annotated[int, typer.Option(help="Evaluate the first N frames only (default 0 = all; the run's data.val_frames limits only its validations).")] = 0,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="JSON file (default: RUN/eval/<split>-step<N>.json).")] = None,
    device: Annotated[str, typer.Option(help="auto (default), cpu or cuda.")] = "auto",
    threads: Annotated[Optional[int], typer.Option(help="CPU threads (default QUADTK_THREADS or all cores; 0 = all cores).")] = None,
    visible: Annotated[bool, typer.Option("--visible/--no-visible",
                                          help="Also score the camera-visible voxels (ray-traced per frame).")] = True,
    controls: Annotated[bool, typer.Option("--controls", help="Also score with mean-colour images and with the next frame's images.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar or table.")] = False,
) -> None:
    from quadtk.io.atomic import atomic_path
    from quadtk.ops.runtime import set_threads
    from quadtk.train import evaluate_checkpoint, select_device
    from quadtk.train.evaluate import SPLITS

    if split not in SPLITS:
        fail(f"--split must be one of {', '.join(SPLITS)}, got {split!r}", code=2)
    if frames < 0:
        fail("--frames must be >= 0", code=2)
    checked(set_threads, threads)
    dev = checked(select_device, device)
    with ProgressBar("eval", 0, quiet) as bar:
        scored = evaluate_checkpoint(checkpoint, data, split=split, frames=frames, device=dev, visible=visible,
                                     log=console.print, progress=lambda done, total: bar.update(done, total=total),
                                     mean_colour_images=controls, other_frame_images=controls)
    res, infos = scored.result, scored.data
    report = {"checkpoint": str(checkpoint), "step": scored.step, "data": str(infos), "device": dev, **res.to_dict()}
    for key, ev in (("mean_colour_images", scored.mean_colour), ("other_frame_images", scored.other_frame)):
        if ev is not None:
            report[key] = {"iou": ev.metrics.iou, "miou": ev.metrics.miou, "per_class_iou": ev.metrics.to_dict()["per_class_iou"]}
    named = data is None and split in ("val", "shift")
    target = out or _default_out(Path(checkpoint), split if named else infos.stem, scored.step)
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target, overwrite=True) as tmp:
        tmp.write_text(json.dumps(report, indent=2) + "\n")
    if not quiet:
        _table(report)
    seen = "" if res.visible is None else f"  visible: IoU {res.visible.iou:.4f} mIoU {res.visible.miou:.4f}"
    console.print(f"IoU {res.metrics.iou:.4f}  mIoU {res.metrics.miou:.4f}{seen}  latency {res.latency_s:.3f} s/frame  "
                  f"peak memory {res.peak_memory_mb:.0f} MB  ({res.frames} frames) -> {target}")
    for key, what in (("mean_colour_images", "mean-colour images"), ("other_frame_images", "the next frame's images")):
        if key in report:
            console.print(f"with {what}: IoU {report[key]['iou']:.4f}  mIoU {report[key]['miou']:.4f}")


def _default_out(ckpt: Path, split: str, step: int) -> Path:
    run = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent
    return run / "eval" / f"{split}-step{step}.json"


def _table(report: dict) -> None:
    from rich.table import Table

    t = Table(title=f"{report['data']} — step {report['step']}, {report['frames']} frames")
    vis = report.get("visible")
    t.add_column("class")
    t.add_column("IoU (all voxels)", justify="right")
    if vis:
        t.add_column(f"IoU (visible, {vis['share']:.1%})", justify="right")
    cell = lambda v: "—" if v is None else f"{v:.4f}"  # noqa: E731
    for name, v in report["per_class_iou"].items():
        t.add_row(name, cell(v), *([cell(vis["per_class_iou"][name])] if vis else []))
    t.add_section()
    t.add_row("[b]IoU (occupied)[/b]", f"[b]{report['iou']:.4f}[/b]", *([f"[b]{vis['iou']:.4f}[/b]"] if vis else []))
    t.add_row("[b]mIoU (classes 1-16)[/b]", f"[b]{report['miou']:.4f}[/b]", *([f"[b]{vis['miou']:.4f}[/b]"] if vis else []))
    console.print(t)
