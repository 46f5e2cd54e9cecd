"""Export superquadric scenes and voxel grids: meshes (:mod:`.mesh`), files (:mod:`.writers`)
and pictures (:mod:`.render`).

Importing this package loads neither Open3D nor a renderer; they are imported where used.
"""

from .mesh import (
    DEFAULT_RESOLUTION,
    ISO_F,
    Mesh,
    PrimitiveMesh,
    iso_semi_axes,
    primitive_meshes,
    primitives_to_labels,
    scene_mesh,
    superquadric_mesh,
    superquadric_volume,
    voxel_mesh,
    voxel_points,
)
from .writers import (
    MESH_FORMATS,
    read_primitives_json,
    write_mesh,
    write_point_cloud,
    write_primitive_meshes,
    write_primitives_json,
)

__all__ = [
    "DEFAULT_RESOLUTION", "ISO_F", "Mesh", "PrimitiveMesh", "iso_semi_axes", "primitive_meshes",
    "primitives_to_labels", "scene_mesh", "superquadric_mesh", "superquadric_volume", "voxel_mesh",
    "voxel_points", "MESH_FORMATS", "read_primitives_json", "write_mesh", "write_point_cloud",
    "write_primitive_meshes", "write_primitives_json",
]
