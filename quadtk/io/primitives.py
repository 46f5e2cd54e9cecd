"""The primitives file: superquadrics with their grid and class table (safetensors, versioned).

Layout (``*.safetensors``; schema ``quadtk.primitives`` version 1):

- tensors ``means`` (B, P, 3) m, ``scales`` (B, P, 3) m (semi-axes), ``quats`` (B, P, 4)
  (w, x, y, z; local-to-world rotation), ``eps1`` (B, P), ``eps2`` (B, P), ``opacity`` (B, P),
  ``semantics`` (B, P, C) class probabilities over the classes named in the metadata;
- string metadata: ``format`` = ``quadtk.primitives``, ``version`` = ``1``, ``grid`` (JSON
  grid spec), ``classes`` (JSON list of names for the C channels), ``units`` = ``m``,
  ``shape`` (``superquadric`` or ``gaussian``), ``quadtk_version``, and ``extra`` (JSON: free
  metadata such as the fit's settings and metrics).

Readers check the schema and every tensor (:meth:`Superquadrics.validate`) and raise
:class:`PrimitivesFormatError` with one line naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ..core.classes import CLASS_NAMES
from ..core.grid import GridSpec
from ..core.superquadrics import SHAPES, Superquadrics
from .atomic import atomic_path

FORMAT = "quadtk.primitives"
VERSION = 1


class PrimitivesFormatError(ValueError):
    """A primitives file that cannot be read; the message is one line naming the file."""


def save_primitives(
    path,
    sq: Superquadrics,
    grid: GridSpec,
    *,
    shape: str = "superquadric",
    classes: tuple[str, ...] | None = None,
    extra: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``sq`` (detached, float32, CPU) and its metadata atomically to ``path``.

    Each tensor is written from a fresh contiguous copy, so any valid ``sq`` can be saved
    whatever its tensors share: views of one buffer, expanded tensors, or one tensor used for
    two attributes (a Gaussian's ``eps1`` and ``eps2``).
    """
    from safetensors.torch import save_file

    from .. import __version__

    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    sq.validate()
    classes = tuple(classes or CLASS_NAMES[: sq.num_classes])
    if len(classes) != sq.num_classes:
        raise ValueError(f"{len(classes)} class names for {sq.num_classes} semantic channels")
    # safetensors refuses tensors that share memory; a copy of each owns its storage
    tensors = {k: v.detach().to("cpu", torch.float32).clone(memory_format=torch.contiguous_format)
               for k, v in sq.tensors().items()}
    meta = {
        "format": FORMAT,
        "version": str(VERSION),
        "grid": json.dumps(grid.to_dict()),
        "classes": json.dumps(list(classes)),
        "units": "m",
        "shape": shape,
        "quadtk_version": __version__,
        "extra": json.dumps(extra or {}),
    }
    path = Path(path)
    with atomic_path(path, overwrite) as tmp:
        save_file(tensors, str(tmp), metadata=meta)
    return path


def load_primitives(path, device=None, dtype=torch.float32) -> tuple[Superquadrics, GridSpec, dict]:
    """Read a primitives file. Returns ``(superquadrics, grid, metadata)``.

    ``metadata`` holds ``shape``, ``classes``, ``quadtk_version``, ``version`` and ``extra``.
    """
    from safetensors import SafetensorError
    from safetensors.torch import safe_open

    path = Path(path)
    if not path.is_file():
        raise PrimitivesFormatError(f"{path}: no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise PrimitivesFormatError(f"{path}: not a readable primitives file ({str(e).splitlines()[0]})") from None
    if meta.get("format") != FORMAT:
        raise PrimitivesFormatError(f"{path}: not a quadtk primitives file (format {meta.get('format')!r})")
    try:
        version = int(meta.get("version", "0"))
    except ValueError:
        version = -1
    if version != VERSION:
        raise PrimitivesFormatError(f"{path}: schema version {meta.get('version')!r} is not supported (expected {VERSION})")
    missing = [k for k in ("means", "scales", "quats", "eps1", "eps2", "opacity", "semantics") if k not in tensors]
    if missing:
        raise PrimitivesFormatError(f"{path}: missing tensor(s) {', '.join(missing)}")
    try:
        grid = GridSpec.from_dict(json.loads(meta["grid"]))
        classes = json.loads(meta.get("classes", "[]"))
        extra = json.loads(meta.get("extra", "{}"))
    except (KeyError, ValueError, TypeError) as e:
        raise PrimitivesFormatError(f"{path}: bad metadata ({e})") from None
    sq = Superquadrics(**{k: tensors[k].to(device=device, dtype=dtype) for k in
                          ("means", "scales", "quats", "eps1", "eps2", "opacity", "semantics")})
    try:
        sq.validate()
    except ValueError as e:
        raise PrimitivesFormatError(f"{path}: {e}") from None
    if classes and len(classes) != sq.num_classes:
        raise PrimitivesFormatError(f"{path}: {len(classes)} class names for {sq.num_classes} semantic channels")
    info = {
        "shape": meta.get("shape", "superquadric"),
        "classes": classes,
        "quadtk_version": meta.get("quadtk_version"),
        "version": version,
        "extra": extra,
    }
    return sq, grid, info
