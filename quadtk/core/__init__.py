"""Shared building blocks: the grid spec, the class table, the superquadric container, the camera
views (:mod:`.views`) and the device check (:mod:`.device`)."""

from .classes import CLASS_NAMES, EMPTY, NOISE, NUM_CLASSES, NUM_SEMANTIC, PALETTE
from .grid import GridSpec, grid_bounds
from .superquadrics import (
    ParamRanges,
    RawParams,
    Superquadrics,
    activate,
    deactivate,
    matrix_to_quat,
    matrix_to_quat_np,
    quat_to_matrix,
    quat_to_matrix_np,
    split_longest_axis,
    superquadric_volume,
    world_to_local,
)
from .views import Views

__all__ = [
    "CLASS_NAMES", "EMPTY", "NOISE", "NUM_CLASSES", "NUM_SEMANTIC", "PALETTE", "GridSpec",
    "ParamRanges", "RawParams", "Superquadrics", "activate", "deactivate", "grid_bounds", "matrix_to_quat",
    "matrix_to_quat_np", "quat_to_matrix", "quat_to_matrix_np", "split_longest_axis", "superquadric_volume",
    "Views", "world_to_local",
]
