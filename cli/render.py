"""``quadtk render`` (PNG pictures, headless) and ``quadtk view`` (an Open3D window)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from ._common import SCENE_FILE_HELP, checked, fail


class View(str, Enum):
    perspective = "perspective"
    bev = "bev"


def render(
    src: Annotated[Path, typer.Argument(help=SCENE_FILE_HELP)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output PNG.")],
    compare: Annotated[Path | None, typer.Option(help="A second scene drawn beside the first with the same camera (e.g. GT vs fit).")] = None,
    view: Annotated[View, typer.Option(help="perspective (Open3D offscreen) or bev (top-most class per column).")] = View.perspective,
    width: Annotated[int, typer.Option(help="Image width in pixels (at least 16).")] = 960,
    height: Annotated[int, typer.Option(help="Image height in pixels (at least 16).")] = 720,
    resolution: Annotated[int, typer.Option(help="Segments around each superquadric (a multiple of 4, at least 8).")] = 24,
    bev_method: Annotated[str, typer.Option(help="How superquadrics become voxels for bev: mixture (the occupancy op) or iso (q >= 0.5 regions).")] = "mixture",
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing PNG.")] = False,
) -> None:
    """Render a scene (or two side by side) to a PNG, without a display."""
    from quadtk.export.mesh import check_resolution
    from quadtk.export.render import RenderError, check_image_size, render_file

    checked(check_image_size, width, height)
    checked(check_resolution, resolution)
    try:
        path = render_file(src, out, compare=compare, view=view.value, width=width, height=height,
                           resolution=resolution, bev_method=bev_method, overwrite=force)
    except RenderError as e:
        fail(e, code=2)
    typer.echo(f"wrote {path}")


def view(
    src: Annotated[Path, typer.Argument(help="Primitives file or voxel grid to show.")],
    resolution: Annotated[int, typer.Option(help="Segments around each superquadric (a multiple of 4, at least 8).")] = 24,
) -> None:
    """Show a scene in an interactive Open3D window (needs a display)."""
    from quadtk.export.mesh import check_resolution
    from quadtk.export.render import RenderError, view_file

    checked(check_resolution, resolution)
    try:
        view_file(src, resolution=resolution)
    except RenderError as e:
        fail(e, code=2)


def register(app: typer.Typer) -> None:
    """Add the ``render`` and ``view`` commands to ``app``."""
    app.command("render")(render)
    app.command("view")(view)
