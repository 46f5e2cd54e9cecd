"""Reading nuScenes-style info pickles (the SurroundOcc / mmdet3d layout, docs/design.md §7.6).

An info pickle holds ``infos``: a flat list of frame dicts, or a dict scene name -> ordered
list of frames (GaussianFormer-style), plus an optional ``metadata`` dict; ``quadtk synth``
writes the same layout. A frame carries ``token``, ``lidar_path``, ``lidar2ego_*``,
``ego2global_*``, ``cams`` (camera name -> ``data_path``, ``sensor2lidar_rotation``,
``sensor2lidar_translation``, ``cam_intrinsic``) and, in SurroundOcc's and quadtk's files,
``occ_path``. :func:`load_infos` reads the frames in file order; :func:`resolve_path` finds
the files a frame names. The frame contents are checked by their readers
(:class:`quadtk.data.OccupancyDataset`, the fitter's dataset mode).

Every problem with the file raises :class:`DatasetError` (a ``ValueError``) with one line
naming it.
"""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path

from .errors import one_line


class DatasetError(ValueError):
    """A dataset file is missing, unreadable or malformed; the one-line message names it."""


def load_infos(path: str | os.PathLike) -> tuple[list[tuple[str, dict]], dict]:
    """Read an info pickle: ``infos`` as a flat list of frames or a dict scene -> frames.

    Returns:
        ``(frames, metadata)``: ``frames`` a list of ``(scene name, frame dict)`` in file order
        (for a flat list the scene is the frame's ``scene_name`` / ``scene_token``, else "");
        ``metadata`` the pickle's ``metadata`` dict (or ``{}``).

    Raises:
        DatasetError: missing or unreadable file, no ``infos`` key, frames that are not dicts,
            or a ``synth_infos_<split>.pkl`` whose ``synth_<split>.manifest.json`` beside it
            does not say the dataset is complete.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: info file not found")
    _check_synth_manifest(p)
    try:
        with open(p, "rb") as f:
            data = pickle.load(f)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise DatasetError(f"{p}: cannot read the info pickle ({one_line(e)})") from None
    if isinstance(data, dict):
        if "infos" not in data:
            raise DatasetError(f"{p}: key 'infos' missing (top-level keys: {sorted(map(str, data))})")
        infos, meta = data["infos"], data.get("metadata") or {}
    elif isinstance(data, list):
        infos, meta = data, {}
    else:
        raise DatasetError(f"{p}: expected a dict with key 'infos', got {type(data).__name__}")
    frames: list[tuple[str, dict]] = []
    if isinstance(infos, dict):
        for scene, seq in infos.items():
            if not isinstance(seq, (list, tuple)):
                raise DatasetError(f"{p}: infos[{scene!r}] must be a list of frames, got {type(seq).__name__}")
            frames.extend((str(scene), fr) for fr in seq)
    elif isinstance(infos, (list, tuple)):
        for fr in infos:
            scene = fr.get("scene_name", fr.get("scene_token", "")) if isinstance(fr, dict) else ""
            frames.append((str(scene), fr))
    else:
        raise DatasetError(f"{p}: key 'infos' must be a list or a dict of lists, got {type(infos).__name__}")
    for i, (_, fr) in enumerate(frames):
        if not isinstance(fr, dict):
            raise DatasetError(f"{p}: frame {i} must be a dict, got {type(fr).__name__}")
    if not isinstance(meta, dict):
        meta = {}
    return frames, meta


def _check_synth_manifest(p: Path) -> None:
    """Refuse the infos of a ``quadtk synth`` run that has not finished (its manifest says so)."""
    m = re.fullmatch(r"synth_infos_(.+)\.pkl", p.name)
    if not m:
        return
    man = p.with_name(f"synth_{m.group(1)}.manifest.json")
    if man.exists():
        try:
            status = json.loads(man.read_text()).get("status")
        except (OSError, ValueError, AttributeError):
            status = None
        if status != "complete":
            raise DatasetError(f"{man}: the synthetic dataset is not complete (status {status!r}); rerun quadtk synth")


def resolve_path(root: str | os.PathLike, stored: str) -> Path:
    """Where a path stored in an info file lives.

    Tries: the path itself if absolute and present; ``root / stored``; ``root`` joined with the
    part from ``samples/`` / ``sweeps/`` / ``gts/`` on (real infos carry ``./data/nuscenes/...``).
    Returns ``root / stored`` (or the absolute path) when nothing exists.
    """
    root, p = Path(root), Path(stored)
    if p.is_absolute() and p.exists():
        return p
    cand = root / p
    if cand.exists():
        return cand
    parts = p.parts
    for anchor in ("samples", "sweeps", "gts"):
        if anchor in parts:
            alt = root.joinpath(*parts[parts.index(anchor):])
            if alt.exists():
                return alt
    return p if p.is_absolute() else cand


__all__ = ["DatasetError", "load_infos", "resolve_path"]
