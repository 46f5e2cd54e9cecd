"""Fitting files and datasets: inputs, outputs and the resumable, shardable dataset loop.

Outputs of one fit, in its output folder:

- ``primitives.safetensors`` — the superquadrics (:mod:`quadtk.io.primitives`), with the
  fit's settings and metrics in the metadata;
- ``metrics.json`` — IoU, mIoU, per-class IoU, primitives, iterations, time, hull pairs, source,
  settings (written last: a folder with ``metrics.json`` is a finished fit);
- ``prediction.npy`` / ``.npz`` (optional) — the predicted grid in the input's format.

Every file is written atomically; an existing output is an error unless ``overwrite``.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.grid import GridSpec
from ..io import OccupancyGrid, load_grid, save_grid, save_primitives
from ..io.atomic import atomic_path
from ..io.errors import OutputExistsError
from ..io.infos import load_infos, resolve_path
from .config import FitConfig
from .fitter import FitResult, fit

OUTPUTS = ("primitives.safetensors", "metrics.json")
GRID_SUFFIXES = (".npy", ".npz")


@dataclass
class FitInput:
    """One grid to fit: its labels, grid, optional mask, and a name for its outputs."""

    name: str
    occupancy: OccupancyGrid


def builtin_scene() -> FitInput:
    """The built-in default: procedural driving scene seed 0 on the SurroundOcc grid."""
    from ..data import default_scene

    labels, grid = default_scene()
    occ = OccupancyGrid(labels=labels, grid=grid, source="builtin:scene-0", format="surroundocc")
    return FitInput("default", occ)


def _existing_outputs(out_dir: Path, prediction: bool) -> list[Path]:
    names = list(OUTPUTS) + (["prediction.npy", "prediction.npz"] if prediction else [])
    return [out_dir / n for n in names if (out_dir / n).exists()]


def write_outputs(out_dir: Path, item: FitInput, result: FitResult, cfg: FitConfig, *, overwrite: bool,
                  save_prediction: bool) -> dict:
    """Write a fit's outputs (module docstring) and return the metrics dict."""
    out_dir.mkdir(parents=True, exist_ok=True)
    occ = item.occupancy
    summary = {
        **result.summary(),
        "source": occ.source,
        "format": occ.format,
        "shape": cfg.shape,
        "grid": occ.grid.to_dict(),
        "config": cfg.to_dict(),
    }
    save_primitives(out_dir / "primitives.safetensors", result.superquadrics, occ.grid, shape=cfg.shape,
                    extra={"metrics": result.summary(), "config": cfg.to_dict(), "source": occ.source},
                    overwrite=overwrite)
    if save_prediction:
        pred = OccupancyGrid(labels=result.prediction.numpy(), grid=occ.grid, mask=occ.mask,
                             source=str(out_dir), format=occ.format)
        fmt = "surroundocc" if occ.format == "surroundocc" else "dense"
        name = "prediction.npy" if fmt == "surroundocc" else "prediction.npz"
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            save_grid(out_dir / name, pred, format=fmt, overwrite=overwrite)
    with atomic_path(out_dir / "metrics.json", overwrite) as tmp:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def fit_one(item: FitInput, out_dir, cfg: FitConfig, *, overwrite: bool = False, save_prediction: bool = False,
            progress: Callable[[dict], None] | None = None) -> tuple[FitResult, dict]:
    """Fit one grid and write its outputs; refuses (before fitting) to overwrite without ``overwrite``."""
    out_dir = Path(out_dir)
    existing = _existing_outputs(out_dir, save_prediction)
    if existing and not overwrite:
        raise OutputExistsError(existing[0])
    occ = item.occupancy
    result = fit(occ.labels, occ.grid, cfg, valid=occ.mask, progress=progress)
    summary = write_outputs(out_dir, item, result, cfg, overwrite=overwrite, save_prediction=save_prediction)
    return result, summary


# ---------------------------------------------------------------------------------------
# Datasets
# ---------------------------------------------------------------------------------------


def dataset_frames(source: Path) -> list[tuple[str, Path]]:
    """``(name, grid path)`` of every frame of a folder of grids or an infos pickle, sorted.

    A folder: every ``.npy``/``.npz`` below it (name = its path relative to the folder, without
    suffix; Occ3D ``labels.npz`` files are named by their folder). An infos pickle (``infos``:
    scene → frames, or a list; :func:`quadtk.io.infos.load_infos`): each frame's ``occ_path``
    (relative to the pickle's folder, :func:`quadtk.io.infos.resolve_path`), named by its
    ``token``.
    """
    if source.is_dir():
        files = sorted(p for p in source.rglob("*") if p.suffix in GRID_SUFFIXES and p.is_file())
        frames = []
        for p in files:
            rel = p.relative_to(source)
            name = str(rel.parent) if p.name == "labels.npz" else str(rel.with_suffix(""))
            frames.append((name.replace(os.sep, "__"), p))
        return frames
    frames = []
    for i, (_, fr) in enumerate(load_infos(source)[0]):
        if "occ_path" not in fr:
            raise ValueError(f"{source}: frame {i} has no 'occ_path' key")
        name = str(fr.get("token", f"frame{i:06d}"))
        frames.append((name, resolve_path(source.parent, str(fr["occ_path"])).resolve()))
    return sorted(frames)


@dataclass
class DatasetReport:
    """What :func:`fit_dataset` did: frames fitted now (``done``, with their ``metrics``), already
    finished before (``skipped``) and failed (``(name, reason)``)."""

    done: list[str]
    skipped: list[str]
    failed: list[tuple[str, str]]
    metrics: list[dict]

    def mean(self, key: str) -> float | None:
        """Mean of ``key`` (``iou``, ``miou``) over the frames fitted now; ``None`` without one."""
        vals = [m[key] for m in self.metrics if isinstance(m.get(key), float) and m[key] == m[key]]
        return float(np.mean(vals)) if vals else None


def fit_dataset(source, out_dir, cfg: FitConfig, *, shard: tuple[int, int] = (0, 1), overwrite: bool = False,
                save_prediction: bool = False, grid: GridSpec | None = None,
                on_frame: Callable[[str, str, dict | None], None] | None = None) -> DatasetReport:
    """Fit every frame of ``source`` (this shard's share: frames ``i, i + n, ...``).

    Frames whose ``metrics.json`` exists are skipped (resumable) unless ``overwrite``; a frame
    that fails is reported and the others go on. ``on_frame(name, status, metrics)`` is called
    after each frame with status ``done``, ``skipped`` or ``failed: <reason>``.
    """
    source, out_dir = Path(source), Path(out_dir)
    frames = dataset_frames(source)[shard[0] :: shard[1]]
    report = DatasetReport([], [], [], [])
    for name, path in frames:
        target = out_dir / name
        if (target / "metrics.json").exists() and not overwrite:
            report.skipped.append(name)
            if on_frame:
                on_frame(name, "skipped", None)
            continue
        try:
            occ = load_grid(path, grid=grid)
            _, summary = fit_one(FitInput(name, occ), target, cfg, overwrite=True, save_prediction=save_prediction)
        except Exception as e:  # noqa: BLE001 - a failing frame must not stop the others
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            report.failed.append((name, reason))
            with open(out_dir / "failures.log", "a") as log:
                log.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {name}: {reason}\n{traceback.format_exc()}\n")
            if on_frame:
                on_frame(name, f"failed: {reason}", None)
            continue
        report.done.append(name)
        report.metrics.append(summary)
        if on_frame:
            on_frame(name, "done", summary)
    return report

