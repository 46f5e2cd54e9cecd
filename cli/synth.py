"""``quadtk synth``: a synthetic nuScenes-like dataset (GT grids, six camera views, info pickle)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from ._common import ProgressBar, fail


class ImageFormat(str, Enum):
    jpg = "jpg"
    png = "png"


def synth(
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset root folder (created if needed).")],
    scenes: Annotated[int, typer.Option("--scenes", "-n", help="Number of frames (one procedural scene each; at least 1).")] = 10,
    seed: Annotated[int, typer.Option(help="Base seed (>= 0); frame i uses a seed derived from (seed, i).")] = 0,
    split: Annotated[str, typer.Option(help="Split name: writes synth_infos_<split>.pkl; splits can share a root.")] = "train",
    resolution: Annotated[str, typer.Option(help="Image size HxW; intrinsics are scaled from nuScenes 1600x900.")] = "224x400",
    image_format: Annotated[ImageFormat, typer.Option("--image-format", help="jpg or png.")] = ImageFormat.jpg,
    layout: Annotated[str, typer.Option(help="Scene layout: default (the busy street every training split uses) or boulevard "
                                             "(3-4 lanes per direction, 5-7 m sidewalks: a layout the default never makes, for a layout-shift split).")] = "default",
    force: Annotated[bool, typer.Option("--force", help="Regenerate the split even if it exists (complete or with other settings).")] = False,
) -> None:
    """Generate a synthetic multi-camera occupancy dataset that the real-data loader reads.

    Rerunning an interrupted run with the same settings resumes it.
    """
    from quadtk.data.cameras import parse_resolution
    from quadtk.data.scenes import layout as scene_layout
    from quadtk.data.synth import SplitExistsError, SynthConfig, SynthError, generate_dataset

    try:
        config = SynthConfig(scenes=scenes, seed=seed, split=split, resolution=parse_resolution(resolution),
                             image_format=image_format.value, scene=scene_layout(layout))
    except ValueError as e:
        fail(e, code=2)

    try:
        with ProgressBar(f"synth {split}", scenes) as bar:
            report = generate_dataset(out, config, force=force, progress=lambda done, total: bar.update(done))
    except SynthError as e:
        fail(f"{e}; use --force to regenerate it" if isinstance(e, SplitExistsError) else e)
    if report.already_complete:
        typer.echo(f"{report.infos_path} is already complete ({report.frames} frames); nothing to do (--force regenerates)")
    else:
        extra = f", {report.resumed} kept from an earlier run" if report.resumed else ""
        typer.echo(f"wrote {report.frames} frames ({report.rendered} rendered{extra}) in {report.seconds:.1f} s: "
                   f"{report.infos_path}")


def register(app: typer.Typer) -> None:
    """Add the ``synth`` command to ``app``."""
    app.command("synth")(synth)
