"""``quadtk export``: superquadrics or a voxel grid to a mesh (.ply/.obj/.glb/.gltf) or JSON."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from ._common import SCENE_FILE_HELP, checked, fail


class ExportFormat(str, Enum):
    ply = "ply"
    obj = "obj"
    glb = "glb"
    gltf = "gltf"
    json = "json"


def export(
    src: Annotated[Path, typer.Argument(help=SCENE_FILE_HELP)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output file.")],
    fmt: Annotated[ExportFormat | None, typer.Option("--format", "-f", help="Output format (default: from the suffix of --out).")] = None,
    per_primitive: Annotated[bool, typer.Option("--per-primitive", help="One mesh per primitive, index and class kept (PLY vertex attributes, OBJ objects, glTF nodes).")] = False,
    resolution: Annotated[int, typer.Option(help="Segments around each superquadric (a multiple of 4, at least 8; half as many pole to pole).")] = 24,
    min_opacity: Annotated[float, typer.Option(help="Drop primitives with opacity below this (in [0, 1); 0 keeps all).")] = 0.05,
    points: Annotated[bool, typer.Option("--points", help="Voxel grids: write voxel centres as a coloured point cloud (.ply).")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing output file.")] = False,
) -> None:
    """Export superquadric meshes (q = 0.5 surfaces, coloured by class) or voxel cube meshes."""
    from quadtk.export.mesh import check_resolution
    from quadtk.export.writers import export_file

    checked(check_resolution, resolution)
    if not 0 <= min_opacity < 1:  # opacities lie in (0, 1): 1 or more would leave nothing to write
        fail(f"--min-opacity must be in [0, 1) (0 keeps every primitive), got {min_opacity}", code=2)
    path = export_file(src, out, fmt.value if fmt else None, per_primitive, resolution, min_opacity, points, force)
    typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add the ``export`` command to ``app``."""
    app.command("export")(export)
