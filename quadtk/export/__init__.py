"""Export superquadric scenes and voxel grids: meshes (:mod:`.mesh`), mesh files (:mod:`.writers`)
and pictures (:mod:`.render`). The scene files they read (and the primitives JSON format) are
in :mod:`quadtk.io.scenes`.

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
    voxel_mesh,
    voxel_points,
)
from .writers import MESH_FORMATS, export_file, write_mesh, write_point_cloud, write_primitive_meshes

__all__ = [
    "DEFAULT_RESOLUTION", "ISO_F", "Mesh", "PrimitiveMesh", "iso_semi_axes", "primitive_meshes",
    "primitives_to_labels", "scene_mesh", "superquadric_mesh", "voxel_mesh",
    "voxel_points", "MESH_FORMATS", "export_file", "write_mesh", "write_point_cloud", "write_primitive_meshes",
]
