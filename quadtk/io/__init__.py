"""File I/O: ground-truth occupancy grids (SurroundOcc, Occ3D-nuScenes, dense volumes)."""

from .grids import (
    DEFAULT_OCCUPIED_CLASS,
    FORMATS,
    MASK_SOURCES,
    GridFormatError,
    OccupancyGrid,
    load_grid,
    save_grid,
)

__all__ = [
    "DEFAULT_OCCUPIED_CLASS", "FORMATS", "GridFormatError", "MASK_SOURCES", "OccupancyGrid",
    "load_grid", "save_grid",
]
