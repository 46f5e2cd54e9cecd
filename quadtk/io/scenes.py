"""Scene files: what ``quadtk export`` and ``quadtk render`` read, and the primitives JSON format.

A scene file is either primitives or a voxel grid, told apart by its suffix
(:func:`load_scene_file`):

- ``.json``: superquadrics in the JSON format below (:func:`write_primitives_json`);
- ``.safetensors``: a primitives file (:mod:`quadtk.io.primitives`);
- anything else: an occupancy grid (:mod:`quadtk.io.grids`: SurroundOcc ``.npy``, Occ3D
  ``labels.npz``, dense ``.npy`` / ``.npz`` volumes).

The JSON format (``format = "quadtk.superquadrics"``, ``version = 1``) is for other tools: one
scene as a list of primitives with readable fields (see :func:`write_primitives_json`). It is
written atomically (:mod:`quadtk.io.atomic`) and never overwrites unless asked.

Every problem with a scene file raises :class:`SceneFileError` (a ``ValueError``) with one line.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ..core.classes import CLASS_NAMES
from ..core.grid import GridSpec
from ..core.superquadrics import Superquadrics
from .atomic import atomic_path
from .grids import GridFormatError, OccupancyGrid, load_grid
from .primitives import PrimitivesFormatError, load_primitives

JSON_FORMAT = "quadtk.superquadrics"
JSON_VERSION = 1
_JSON_FIELDS = ("mean", "scale", "quat", "eps1", "eps2", "opacity", "probs")

__all__ = [
    "JSON_FORMAT", "JSON_VERSION", "SceneFileError", "load_scene_file", "read_primitives_json",
    "write_primitives_json",
]


class SceneFileError(ValueError):
    """A scene file is missing, unreadable or of an unknown kind; the message is one line."""


def load_scene_file(path) -> tuple[Superquadrics | OccupancyGrid, GridSpec | None]:
    """Load a primitives file or a voxel-grid file, chosen by its suffix (module docstring).

    Returns:
        ``(item, grid)``: a ``Superquadrics`` (``B = 1`` for JSON) and the grid stored with it
        (``None`` if a JSON file has none), or an :class:`OccupancyGrid` (labels
        ``uint8 (X, Y, Z)``) and its ``grid``.

    Raises:
        SceneFileError: with a one-line reason.
    """
    p = Path(path)
    if not p.exists():
        raise SceneFileError(f"{p} does not exist")
    if not p.is_file():
        raise SceneFileError(f"{p} is not a file")
    suffix = p.suffix.lower()
    try:
        if suffix == ".json":
            sq, grid, _ = read_primitives_json(p)
            return sq, grid
        if suffix == ".safetensors":
            sq, grid, _ = load_primitives(p)
            return sq, grid
        occ = load_grid(p)
    except (GridFormatError, PrimitivesFormatError, SceneFileError) as e:  # their messages name the file
        raise SceneFileError(str(e)) from None
    except ValueError as e:
        raise SceneFileError(f"{p}: {e}") from None
    return occ, occ.grid


def write_primitives_json(
    sq: Superquadrics, path, grid: GridSpec | None = None, batch_index: int = 0, metadata: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write scene ``batch_index`` of ``sq`` (shapes ``(B, P, ...)``) as JSON for other tools.

    Schema (``format = "quadtk.superquadrics"``, ``version = 1``): ``grid`` (GridSpec dict or
    null), ``class_names`` (C), ``metadata`` and ``primitives``: a list of P objects with
    ``index``, ``mean`` (3), ``scale`` (3), ``quat`` (w, x, y, z), ``eps1``, ``eps2``,
    ``opacity``, ``class_id`` (argmax), ``class_name`` and ``probs`` (C class probabilities).

    Returns:
        The written path.

    Raises:
        ValueError: ``batch_index`` is out of range. FileExistsError: ``path`` exists and
        ``overwrite`` is false.
    """
    if not 0 <= batch_index < sq.batch_size:
        raise ValueError(f"batch index {batch_index} out of range for {sq.batch_size} scene(s)")
    arr = {k: v[batch_index].detach().cpu().double().numpy() for k, v in sq.tensors().items()}
    cls = arr["semantics"].argmax(axis=1)
    prims = []
    for p in range(len(arr["means"])):
        c = int(cls[p])
        prims.append({
            "index": p,
            "mean": arr["means"][p].tolist(),
            "scale": arr["scales"][p].tolist(),
            "quat": arr["quats"][p].tolist(),
            "eps1": float(arr["eps1"][p]),
            "eps2": float(arr["eps2"][p]),
            "opacity": float(arr["opacity"][p]),
            "class_id": c,
            "class_name": CLASS_NAMES[c] if c < len(CLASS_NAMES) else str(c),
            "probs": arr["semantics"][p].tolist(),
        })
    doc = {
        "format": JSON_FORMAT,
        "version": JSON_VERSION,
        "grid": None if grid is None else grid.to_dict(),
        "class_names": list(CLASS_NAMES[: sq.num_classes]),
        "metadata": metadata or {},
        "primitives": prims,
    }
    with atomic_path(path, overwrite) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=1)
    return Path(path)


def read_primitives_json(path) -> tuple[Superquadrics, GridSpec | None, dict]:
    """Read a file written by :func:`write_primitives_json`.

    Returns:
        ``(superquadrics, grid, metadata)``: float64 ``Superquadrics`` with ``B = 1`` (shapes
        ``(1, P, ...)``), the stored ``GridSpec`` or ``None``, and the metadata dict.

    Raises:
        SceneFileError: the file is not valid JSON in this schema (the message says what is wrong).
    """
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except json.JSONDecodeError as e:
        raise SceneFileError(f"{path} is not valid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise SceneFileError(f"{path} is not a text JSON file") from None
    if not isinstance(doc, dict) or doc.get("format") != JSON_FORMAT:
        raise SceneFileError(f"{path} is not a quadtk superquadrics JSON file (format != {JSON_FORMAT!r})")
    prims = doc.get("primitives")
    if not isinstance(prims, list):
        raise SceneFileError(f"{path}: 'primitives' must be a list")
    try:
        cols = {k: [p[k] for p in prims] for k in _JSON_FIELDS}
        num_classes = len(prims[0]["probs"]) if prims else len(doc.get("class_names") or CLASS_NAMES[:17])
        t = {k: torch.tensor(v, dtype=torch.float64) for k, v in cols.items()}
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise SceneFileError(f"{path}: malformed primitive entry ({type(e).__name__}: {e})") from None
    P = len(prims)
    sq = Superquadrics(
        means=t["mean"].reshape(1, P, 3),
        scales=t["scale"].reshape(1, P, 3),
        quats=t["quat"].reshape(1, P, 4),
        eps1=t["eps1"].reshape(1, P),
        eps2=t["eps2"].reshape(1, P),
        opacity=t["opacity"].reshape(1, P),
        semantics=t["probs"].reshape(1, P, num_classes),
    )
    try:
        sq.validate()
        grid = GridSpec.from_dict(doc["grid"]) if doc.get("grid") else None
    except ValueError as e:
        raise SceneFileError(f"{path}: {e}") from None
    return sq, grid, doc.get("metadata") or {}
