"""Reading and writing ground-truth occupancy grids: SurroundOcc, Occ3D-nuScenes, dense volumes.

Every reader returns an :class:`OccupancyGrid`: a dense ``uint8 (X, Y, Z)`` label volume in the
quadtk class table (0 noise, 1..16 classes, 17 empty; :mod:`quadtk.core.classes`), its
:class:`~quadtk.core.grid.GridSpec`, an optional ``bool (X, Y, Z)`` mask of the voxels that
count in losses and metrics, and where it came from.

Formats (``format=`` of :func:`load_grid` / :func:`save_grid`):

``"surroundocc"``
    SurroundOcc ground truth: a ``.npy`` integer array ``(M, 4)`` of rows
    ``[x_idx, y_idx, z_idx, label]`` with labels 0..16; unlisted voxels are empty (17). Float
    arrays holding whole numbers are accepted (some tools save them as float32). The file
    carries no grid: the default is :meth:`GridSpec.surroundocc`; pass ``grid=`` otherwise.
    A voxel listed twice takes the label of its later row.
``"occ3d"``
    Occ3D-nuScenes ``labels.npz`` with ``semantics`` (``uint8 (200, 200, 16)``: 0 others,
    1 barrier ... 16 vegetation, 17 free), ``mask_lidar`` and ``mask_camera``; grid
    :meth:`GridSpec.occ3d`. Occ3D numbers its classes like quadtk, so the mapping is the
    identity: **Occ3D "others" (0) becomes quadtk noise (0)** and "free" (17) becomes empty (17).
    quadtk ignores class 0 in losses and metrics (its metric is SurroundOcc's mIoU over
    classes 1..16), whereas Occ3D's official 17-class mIoU counts "others"; compare numbers
    with that in mind. ``mask="camera"`` (default) takes the visibility mask from
    ``mask_camera``, ``"lidar"`` from ``mask_lidar``, ``"none"`` keeps no mask.
``"dense"``
    A volume of any shape ``(X, Y, Z)`` in a ``.npy`` or ``.npz``: semantic labels (integers
    0..17, or floats holding them) or binary occupancy. Binary means a ``bool`` array, or an
    integer/float array whose values are all 0 or 1 (a semantic volume practically always
    contains 17 = empty; pass ``binary=False`` to read 0/1 as noise/barrier). Occupied voxels
    of a binary volume get ``occupied_class`` (default 15, manmade: a generic solid surface
    that counts in the metric) and the result has ``binary=True``. In a ``.npz`` the volume is
    under ``labels`` (or ``occupancy``, ``voxels``, ``arr_0``, or the only array), with
    optional ``origin`` (3), ``voxel_size`` (3 or 1), ``mask`` and ``binary``: what
    :func:`save_grid` writes, so its files round-trip. The grid comes from ``grid=``, else the
    ``origin=`` / ``voxel_size=`` arguments, else the stored keys, else the defaults: 0.5 m
    voxels, x and y centred on 0 and z starting at -5 m, so that a 200x200x16 volume without
    metadata lands on the SurroundOcc grid.

Every problem with an input file raises :class:`GridFormatError` (a ``ValueError``) with one
line naming the file and the problem. :func:`save_grid` writes atomically (a temporary file in
the same folder, then ``os.replace``) and never overwrites unless asked.

Example:
    >>> from quadtk.io.grids import load_grid, save_grid          # doctest: +SKIP
    >>> occ = load_grid("samples/xxx.pcd.bin.npy")                # SurroundOcc GT
    >>> occ.labels.shape, occ.format
    ((200, 200, 16), 'surroundocc')
    >>> save_grid("frame.npz", occ)                               # dense .npz with its grid
"""

from __future__ import annotations

import contextlib
import os
import warnings
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.classes import CLASS_NAMES, EMPTY, NUM_CLASSES
from ..core.grid import GridSpec
from .atomic import atomic_path
from .errors import one_line

FORMATS: tuple[str, ...] = ("surroundocc", "occ3d", "dense")
MASK_SOURCES: tuple[str, ...] = ("camera", "lidar", "none")
#: Class given to occupied voxels of a binary volume unless ``occupied_class`` says otherwise.
DEFAULT_OCCUPIED_CLASS = CLASS_NAMES.index("manmade")
#: Keys searched, in order, for the volume of a dense ``.npz``.
DENSE_LABEL_KEYS: tuple[str, ...] = ("labels", "occupancy", "voxels", "arr_0")
_DENSE_META_KEYS = ("origin", "voxel_size", "mask", "binary", "format_version")
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_DEFAULT_VOXEL = 0.5
_DEFAULT_Z_MIN = -5.0


class GridFormatError(ValueError):
    """An occupancy grid file is missing, unreadable or malformed; the message names the file."""


@dataclass
class OccupancyGrid:
    """A ground-truth (or predicted) semantic occupancy grid.

    Attributes:
        labels: ``np.uint8 (X, Y, Z)`` in 0..17 (17 = empty), indexed ``[x, y, z]``.
        grid: the grid spec; ``grid.shape == labels.shape``.
        mask: ``bool (X, Y, Z)`` voxels that count in loss and metric (e.g. Occ3D's camera
            mask), or ``None`` for all of them.
        source: path the grid was read from ("" if built in memory).
        format: "surroundocc", "occ3d" or "dense".
        binary: True if read from binary occupancy (all occupied voxels share one class).

    Integer labels of another dtype are converted to ``uint8``; a bad shape, dtype or value
    raises ``ValueError``.
    """

    labels: np.ndarray
    grid: GridSpec
    mask: np.ndarray | None = None
    source: str = ""
    format: str = "dense"
    binary: bool = False

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check (and normalise) labels, grid and mask; raises ``ValueError``."""
        if not isinstance(self.grid, GridSpec):
            raise ValueError(f"grid must be a GridSpec, got {type(self.grid).__name__}")
        labels = np.asarray(self.labels)
        if labels.ndim != 3 or labels.shape != tuple(self.grid.shape):
            raise ValueError(f"labels must have the grid's shape {self.grid.shape}, got {labels.shape}")
        if labels.dtype.kind not in "iu":
            raise ValueError(f"labels must be an integer array, got dtype {labels.dtype}")
        if labels.size and (labels.min() < 0 or labels.max() >= NUM_CLASSES):
            raise ValueError(f"labels must be in 0..{NUM_CLASSES - 1}, got {labels.min()}..{labels.max()}")
        self.labels = labels.astype(np.uint8, copy=False)
        if self.mask is not None:
            mask = np.asarray(self.mask)
            if mask.shape != labels.shape or mask.dtype != bool:
                raise ValueError(f"mask must be a bool array of shape {labels.shape}, got {mask.dtype} {mask.shape}")
            self.mask = mask
        if self.format not in FORMATS:
            raise ValueError(f"format must be one of {FORMATS}, got {self.format!r}")

    @property
    def occupied(self) -> np.ndarray:
        """``bool (X, Y, Z)``: voxels whose label is not empty (noise counts as occupied)."""
        return self.labels != EMPTY

    @property
    def num_occupied(self) -> int:
        return int(np.count_nonzero(self.labels != EMPTY))

    @classmethod
    def from_sparse(cls, rows, grid: GridSpec | None = None, source: str = "") -> "OccupancyGrid":
        """The grid of SurroundOcc rows ``(M, 4)`` ``[x, y, z, label]`` (the inverse of :meth:`to_sparse`).

        Labels are 0..16 (integers, or floats holding them); unlisted voxels are empty (17); a
        voxel listed twice takes the label of its later row. ``grid`` defaults to
        :meth:`GridSpec.surroundocc`. A bad shape or value raises :class:`GridFormatError`
        naming ``source`` (or "rows").
        """
        occ = _from_surroundocc(np.asarray(rows), source or "rows", grid)
        occ.source = source
        return occ

    def to_sparse(self) -> np.ndarray:
        """``np.int64 (M, 4)`` rows ``[x, y, z, label]`` of the non-empty voxels (C order)."""
        idx = np.nonzero(self.labels != EMPTY)
        out = np.empty((idx[0].size, 4), dtype=np.int64)
        out[:, 0], out[:, 1], out[:, 2] = idx
        out[:, 3] = self.labels[idx]
        return out


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def load_grid(
    path: str | os.PathLike,
    format: str = "auto",
    grid: GridSpec | None = None,
    origin=None,
    voxel_size=None,
    *,
    mask: str | None = "camera",
    binary: bool | None = None,
    occupied_class: int = DEFAULT_OCCUPIED_CLASS,
    allow_empty: bool = False,
) -> OccupancyGrid:
    """Read an occupancy grid file.

    Args:
        path: the file (``.npy`` or ``.npz``; recognised by its content, not its name).
        format: "auto" (npz with ``semantics`` -> occ3d; npy of shape ``(M, 4)`` ->
            surroundocc; anything else -> dense), or one of :data:`FORMATS`.
        grid: the grid spec; default SurroundOcc (surroundocc), Occ3D (occ3d), or from
            ``origin`` / ``voxel_size`` / stored keys / defaults (dense).
        origin: dense only: minimum corner (3 numbers, metres).
        voxel_size: dense only: voxel edge (1 or 3 numbers, metres).
        mask: occ3d only: "camera" (default), "lidar" or "none".
        binary: dense only: force (True) or forbid (False) reading as binary occupancy;
            ``None`` decides from the data (see the module docstring).
        occupied_class: class of occupied voxels of a binary volume (default 15 manmade).
        allow_empty: accept a grid without any occupied voxel.

    Returns:
        :class:`OccupancyGrid` with ``labels`` ``uint8 (X, Y, Z)``.

    Raises:
        GridFormatError: missing, unreadable or malformed file (one line naming the file).
        ValueError: a bad argument (unknown format or mask source).
    """
    if format != "auto" and format not in FORMATS:
        raise ValueError(f"format must be 'auto' or one of {FORMATS}, got {format!r}")
    mask = "none" if mask is None else mask
    if mask not in MASK_SOURCES:
        raise ValueError(f"mask must be one of {MASK_SOURCES}, got {mask!r}")
    if not (isinstance(occupied_class, (int, np.integer)) and 0 <= occupied_class < EMPTY):
        raise ValueError(f"occupied_class must be a class index in 0..{EMPTY - 1}, got {occupied_class!r}")
    p = Path(path)
    name = str(p)
    if not p.exists():
        raise GridFormatError(f"{name}: no such file")
    if p.is_dir():
        raise GridFormatError(f"{name}: is a directory, not a grid file")
    kind = _sniff(p)
    if kind == "npz":
        with _open_npz(p) as z:
            keys = list(z.files)
            fmt = format if format != "auto" else ("occ3d" if "semantics" in keys else "dense")
            if fmt == "surroundocc":
                raise GridFormatError(f"{name}: SurroundOcc ground truth is a .npy array, this is an .npz archive")
            if fmt == "occ3d":
                wanted = ["semantics"] + ([f"mask_{mask}"] if mask != "none" else [])
            else:
                wanted = [_dense_key(z.files, name)] + [k for k in _DENSE_META_KEYS if k in keys]
            for k in wanted:
                if k not in keys:
                    raise GridFormatError(f"{name}: missing key {k!r} (keys: {', '.join(keys) or 'none'})")
            arrays = {k: _read_member(z, k, name) for k in wanted}
        if fmt == "occ3d":
            occ = _from_occ3d(arrays, name, grid, mask)
        else:
            occ = _from_dense(arrays[wanted[0]], name, grid, origin, voxel_size, arrays, binary, occupied_class)
    else:
        arr = _read_npy(p, name)
        fmt = format if format != "auto" else ("surroundocc" if arr.ndim == 2 and arr.shape[1] == 4 else "dense")
        if fmt == "occ3d":
            raise GridFormatError(f"{name}: Occ3D labels are an .npz archive with 'semantics', this is a .npy array")
        if fmt == "surroundocc":
            occ = _from_surroundocc(arr, name, grid)
        else:
            occ = _from_dense(arr, name, grid, origin, voxel_size, {}, binary, occupied_class)
    if not allow_empty and not occ.occupied.any():
        raise GridFormatError(f"{name}: empty grid (no occupied voxel; pass allow_empty=True to accept it)")
    return occ


def _sniff(p: Path) -> str:
    try:
        with open(p, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise GridFormatError(f"{p}: cannot read ({one_line(e)})") from None
    if head.startswith(_NPY_MAGIC):
        return "npy"
    if head.startswith(_ZIP_MAGIC):
        return "npz"
    if not head:
        raise GridFormatError(f"{p}: file is empty")
    raise GridFormatError(f"{p}: not a NumPy .npy or .npz file (unrecognised header)")


_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError, RuntimeError)


def _read_npy(p: Path, name: str) -> np.ndarray:
    try:
        arr = np.load(p, allow_pickle=False)
    except _READ_ERRORS as e:
        raise GridFormatError(f"{name}: unreadable or corrupt .npy ({one_line(e)})") from None
    if not isinstance(arr, np.ndarray):
        raise GridFormatError(f"{name}: expected one array, got {type(arr).__name__}")
    return arr


@contextlib.contextmanager
def _open_npz(p: Path):
    try:
        z = np.load(p, allow_pickle=False)
    except _READ_ERRORS as e:
        raise GridFormatError(f"{p}: unreadable or corrupt .npz ({one_line(e)})") from None
    try:
        yield z
    finally:
        z.close()


def _read_member(z, key: str, name: str) -> np.ndarray:
    try:
        return np.asarray(z[key])
    except _READ_ERRORS as e:
        raise GridFormatError(f"{name}: unreadable or corrupt array {key!r} ({one_line(e)})") from None


def _dense_key(keys, name: str) -> str:
    for k in DENSE_LABEL_KEYS:
        if k in keys:
            return k
    rest = [k for k in keys if k not in _DENSE_META_KEYS]
    if len(rest) == 1:
        return rest[0]
    raise GridFormatError(
        f"{name}: missing key 'labels' (no label volume among keys: {', '.join(keys) or 'none'})"
    )


def _as_int(arr: np.ndarray, name: str, what: str) -> np.ndarray:
    """Integer view of ``arr`` (``int64``) or a GridFormatError naming the problem."""
    if arr.dtype == bool:
        return arr.astype(np.int64)
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64, copy=False)
    if arr.dtype.kind != "f":
        raise GridFormatError(f"{name}: {what} have unsupported dtype {arr.dtype} (expected integers)")
    if arr.size:
        if np.isnan(arr).any():
            raise GridFormatError(f"{name}: {what} contain NaN")
        if np.isinf(arr).any():
            raise GridFormatError(f"{name}: {what} contain infinite values")
        frac = arr != np.round(arr)
        if frac.any():
            bad = float(arr[frac].flat[0])
            raise GridFormatError(f"{name}: {what} are {arr.dtype} with non-integer values (e.g. {bad:g})")
    return arr.astype(np.int64)


def _check_range(values: np.ndarray, lo: int, hi: int, name: str, what: str) -> None:
    if values.size:
        vmin, vmax = int(values.min()), int(values.max())
        if vmin < lo or vmax > hi:
            raise GridFormatError(f"{name}: {what} span {vmin}..{vmax}, expected {lo}..{hi}")


def _from_surroundocc(arr: np.ndarray, name: str, grid: GridSpec | None) -> OccupancyGrid:
    grid = GridSpec.surroundocc() if grid is None else grid
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise GridFormatError(
            f"{name}: SurroundOcc ground truth must be an (M, 4) array of [x, y, z, label], got shape {arr.shape}"
        )
    rows = _as_int(arr, name, "SurroundOcc rows")
    for a, axis in enumerate("xyz"):
        if rows.shape[0]:
            lo, hi = int(rows[:, a].min()), int(rows[:, a].max())
            if lo < 0 or hi >= grid.shape[a]:
                raise GridFormatError(
                    f"{name}: {axis} indices span {lo}..{hi}, outside the grid's 0..{grid.shape[a] - 1} "
                    f"(grid shape {grid.shape}; pass grid=...)"
                )
    _check_range(rows[:, 3], 0, EMPTY - 1, name, "labels")
    labels = np.full(grid.shape, EMPTY, dtype=np.uint8)
    labels[rows[:, 0], rows[:, 1], rows[:, 2]] = rows[:, 3].astype(np.uint8)
    return OccupancyGrid(labels, grid, None, name, "surroundocc", False)


def _as_mask(arr: np.ndarray, shape: tuple, name: str, key: str) -> np.ndarray:
    if arr.shape != shape:
        raise GridFormatError(f"{name}: {key!r} has shape {arr.shape}, expected {shape}")
    if arr.dtype == bool:
        return arr
    vals = _as_int(arr, name, f"{key!r} values")
    _check_range(vals, 0, 1, name, f"{key!r} values")
    return vals.astype(bool)


def _from_occ3d(arrays: dict, name: str, grid: GridSpec | None, mask: str) -> OccupancyGrid:
    grid = GridSpec.occ3d() if grid is None else grid
    sem = arrays["semantics"]
    if sem.ndim != 3:
        raise GridFormatError(f"{name}: 'semantics' must be a 3-D (X, Y, Z) array, got shape {sem.shape}")
    if sem.shape != tuple(grid.shape):
        raise GridFormatError(f"{name}: 'semantics' has shape {sem.shape}, the grid has {grid.shape} (pass grid=...)")
    vals = _as_int(sem, name, "'semantics' labels")
    _check_range(vals, 0, EMPTY, name, "'semantics' labels")
    # Occ3D numbers its classes like quadtk: 0 others -> 0 noise, 1..16 unchanged, 17 free -> 17 empty
    labels = vals.astype(np.uint8)
    m = None if mask == "none" else _as_mask(arrays[f"mask_{mask}"], sem.shape, name, f"mask_{mask}")
    return OccupancyGrid(labels, grid, m, name, "occ3d", False)


def _triple(value, name: str, what: str) -> tuple[float, float, float]:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise GridFormatError(f"{name}: {what} must be numbers, got {value!r}") from None
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3 or not np.all(np.isfinite(arr)):
        raise GridFormatError(f"{name}: {what} must be 3 finite numbers, got {arr.tolist()}")
    return tuple(float(v) for v in arr)


def _resolve_dense_grid(name, shape, grid, origin, voxel_size, stored: dict) -> GridSpec:
    if grid is not None:
        if tuple(grid.shape) != shape:
            raise GridFormatError(f"{name}: volume shape {shape} does not match the grid's {grid.shape}")
        return grid
    if voxel_size is not None:
        vs = _triple(voxel_size, name, "voxel_size")
    elif "voxel_size" in stored:
        vs = _triple(stored["voxel_size"], name, "stored 'voxel_size'")
    else:
        vs = (_DEFAULT_VOXEL,) * 3
    if origin is not None:
        org = _triple(origin, name, "origin")
    elif "origin" in stored:
        org = _triple(stored["origin"], name, "stored 'origin'")
    else:
        org = (-0.5 * shape[0] * vs[0], -0.5 * shape[1] * vs[1], _DEFAULT_Z_MIN)
    try:
        return GridSpec(org, vs, shape)
    except ValueError as e:
        raise GridFormatError(f"{name}: bad grid ({e})") from None


def _from_dense(arr, name, grid, origin, voxel_size, stored: dict, binary, occupied_class) -> OccupancyGrid:
    if arr.ndim != 3:
        hint = " (SurroundOcc rows are (M, 4))" if arr.ndim == 2 else ""
        raise GridFormatError(
            f"{name}: a dense grid must be a 3-D (X, Y, Z) array, got {arr.ndim}-D shape {arr.shape}{hint}"
        )
    if arr.size == 0:
        raise GridFormatError(f"{name}: dense grid has a zero-length axis, shape {arr.shape}")
    shape = tuple(int(s) for s in arr.shape)
    g = _resolve_dense_grid(name, shape, grid, origin, voxel_size, stored)
    stored_flag = False
    if "binary" in stored:  # written by save_grid: the labels came from binary occupancy
        flag = np.asarray(stored["binary"])
        if flag.size != 1 or flag.dtype.kind not in "biu":
            raise GridFormatError(f"{name}: stored 'binary' must be one boolean, got {flag.dtype} {flag.shape}")
        stored_flag = bool(flag.reshape(-1)[0])
    vals = _as_int(arr, name, "labels")
    if binary is None:
        binary = arr.dtype == bool or (int(vals.min()) >= 0 and int(vals.max()) <= 1)
    if binary:
        _check_range(vals, 0, 1, name, "binary occupancy values")
        labels = np.where(vals.astype(bool), np.uint8(occupied_class), np.uint8(EMPTY))
    else:
        _check_range(vals, 0, EMPTY, name, "labels")
        labels = vals.astype(np.uint8)
    m = _as_mask(stored["mask"], shape, name, "mask") if "mask" in stored else None
    return OccupancyGrid(labels, g, m, name, "dense", bool(binary) or stored_flag)


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def save_grid(
    path: str | os.PathLike,
    occ: OccupancyGrid,
    format: str = "auto",
    *,
    overwrite: bool = False,
) -> Path:
    """Write ``occ`` atomically and return the path written.

    Args:
        path: target file; its folder is created if needed.
        occ: the grid to write (validated first).
        format: "auto" (``.npy`` -> surroundocc, ``.npz`` -> dense), "surroundocc" (``.npy``
            rows ``int64 (M, 4)``; the grid and mask are not stored, a warning says so when the
            grid is not SurroundOcc's), "dense" (compressed ``.npz`` with ``labels`` uint8,
            ``origin``, ``voxel_size``, ``binary`` and ``mask`` when present) or "occ3d"
            (``.npz`` with ``semantics``, ``mask_camera`` = the mask or all ones, ``mask_lidar``
            = all ones; uint8).
        overwrite: replace an existing file; otherwise ``FileExistsError``.

    The data are written to a temporary file in the target's folder and moved over the target
    with ``os.replace``: a failure leaves any old file untouched and no partial file behind.
    """
    p = Path(path)
    if not isinstance(occ, OccupancyGrid):
        raise TypeError(f"occ must be an OccupancyGrid, got {type(occ).__name__}")
    occ.validate()
    fmt = format
    if fmt == "auto":
        fmt = {".npy": "surroundocc", ".npz": "dense"}.get(p.suffix.lower())
        if fmt is None:
            raise ValueError(f"{p}: cannot tell the format from the extension; use .npy / .npz or pass format=")
    if fmt not in FORMATS:
        raise ValueError(f"format must be 'auto' or one of {FORMATS}, got {format!r}")
    want = ".npy" if fmt == "surroundocc" else ".npz"
    if p.suffix.lower() != want:
        raise ValueError(f"{p}: the {fmt} format is written to a {want} file")
    if p.is_dir():
        raise IsADirectoryError(f"{p}: is a directory")
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p}: already exists (pass overwrite=True to replace it)")

    if fmt == "surroundocc":
        if occ.grid != GridSpec.surroundocc():
            warnings.warn(
                f"{p}: SurroundOcc files do not store the grid; read it back with grid={occ.grid}",
                stacklevel=2,
            )
        rows = occ.to_sparse()

        def write(f):
            np.save(f, rows, allow_pickle=False)

    elif fmt == "dense":
        arrays = {
            "labels": occ.labels,
            "origin": np.asarray(occ.grid.origin, dtype=np.float64),
            "voxel_size": np.asarray(occ.grid.voxel_size, dtype=np.float64),
            "binary": np.asarray(bool(occ.binary)),
            "format_version": np.asarray(1, dtype=np.int64),
        }
        if occ.mask is not None:
            arrays["mask"] = occ.mask

        def write(f):
            np.savez_compressed(f, **arrays)

    else:  # occ3d
        cam = np.ones(occ.labels.shape, np.uint8) if occ.mask is None else occ.mask.astype(np.uint8)
        arrays = {"semantics": occ.labels, "mask_lidar": np.ones(occ.labels.shape, np.uint8), "mask_camera": cam}

        def write(f):
            np.savez_compressed(f, **arrays)

    p.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(p, write, overwrite)
    return p


def _atomic_write(path: Path, write: Callable, overwrite: bool) -> None:
    """Run ``write(file)`` on a temporary sibling of ``path``, then move it into place."""
    with atomic_path(path, overwrite) as tmp, open(tmp, "wb") as f:
        write(f)


__all__ = [
    "DEFAULT_OCCUPIED_CLASS", "FORMATS", "GridFormatError", "MASK_SOURCES", "OccupancyGrid",
    "load_grid", "save_grid",
]
