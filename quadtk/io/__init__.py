"""File I/O: ground-truth occupancy grids (SurroundOcc, Occ3D-nuScenes, dense volumes), info pickles,
primitives files, scene files (either of them, or primitives as JSON) and settings files."""

from .errors import OutputExistsError
from .grids import (
    DEFAULT_OCCUPIED_CLASS,
    FORMATS,
    MASK_SOURCES,
    GridFormatError,
    OccupancyGrid,
    load_grid,
    save_grid,
)
from .infos import DatasetError, load_infos, resolve_path
from .primitives import PrimitivesFormatError, load_primitives, save_primitives
from .scenes import SceneFileError, load_scene_file, read_primitives_json, write_primitives_json

__all__ = [
    "DEFAULT_OCCUPIED_CLASS", "FORMATS", "GridFormatError", "MASK_SOURCES", "OccupancyGrid",
    "load_grid", "save_grid", "DatasetError", "load_infos", "resolve_path", "PrimitivesFormatError",
    "load_primitives", "save_primitives", "SceneFileError", "load_scene_file", "read_primitives_json",
    "write_primitives_json", "OutputExistsError",
]
