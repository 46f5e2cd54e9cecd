"""Anchors from the training set's voxel prior (``anchors.init = "prior"``).

The voxel prior (:class:`quadtk.train.VoxelPrior`: each voxel's most frequent training label) is
what a network that never looks at an image would predict. Fitting the model's ``anchors.num``
superquadrics to it (:func:`quadtk.fit.fit`, semi-axes and exponents inside the model's ranges)
gives the learned anchors a start at that prediction, so that with ``refine.residual`` a new
network predicts the prior from its first step and learns what the images change (design §10.6).

The fit is made once per training set and settings and cached next to the training infos
(``<infos stem>.prior-anchors-<shape>-<P>-<key>.safetensors``, ``key`` a hash of what decides the
fit: the grid, the fit's settings and the infos file's bytes, so a new frame list is fitted anew;
ground-truth files rewritten in place under unchanged infos are not noticed — delete the cache
file then), written atomically; a later run, a resumed run and every rank of a data-parallel run read
the same file (ranks that find none fit the same deterministic prior and write the same file).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path
from typing import Callable

from ..model.config import ModelConfig
from .config import DataConfig


def fit_settings(model: ModelConfig):
    """The :class:`quadtk.fit.FitConfig` of the prior's fit: P = ``anchors.num``, the model's
    shape, the fitter's smallest semi-axis (0.1 m) or the model's if larger, the model's largest
    semi-axis and exponent range, seed ``anchors.seed``; every other setting the fitter's default."""
    from ..fit import FitConfig
    from ..fit.config import FIT_RANGES

    r = model.ranges
    ranges = replace(FIT_RANGES, scale_min=max(FIT_RANGES.scale_min, r.scale_min), scale_max=r.scale_max,
                     eps_min=r.eps_min, eps_max=r.eps_max)
    return FitConfig(primitives=model.anchors.num, shape=model.shape, ranges=ranges, seed=model.anchors.seed)


def prior_anchors_path(train_infos: Path, model: ModelConfig) -> Path:
    """Where the prior's fit for these training frames and settings is cached."""
    fit = fit_settings(model)
    infos = Path(train_infos)
    content = hashlib.sha256(infos.read_bytes()).hexdigest() if infos.is_file() else infos.name
    key = json.dumps({"grid": model.grid.to_dict(), "fit": fit.to_dict(), "infos": content},
                     sort_keys=True, default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:10]
    return infos.with_name(f"{infos.stem}.prior-anchors-{model.shape}-{model.anchors.num}-{digest}.safetensors")


def prior_anchors(train_infos: Path, data: DataConfig, model: ModelConfig, log: Callable[[str], None] = print) -> Path:
    """The cached fit of the training frames' voxel prior (made now when missing); returns its path."""
    from ..fit import fit
    from ..io import save_primitives
    from .evaluate import VoxelPrior
    from .frames import open_dataset

    path = prior_anchors_path(train_infos, model)
    if path.exists():
        return path
    log(f"anchors: fitting {model.anchors.num} {model.shape}s to the voxel prior of {train_infos} (once; cached in {path})")
    prior = VoxelPrior.fit(open_dataset(Path(train_infos), data, model.image_size))
    if tuple(prior.labels.shape) != tuple(model.grid.shape):
        raise ValueError(f"{train_infos}: ground-truth grids of shape {tuple(prior.labels.shape)}, the model's grid is "
                         f"{tuple(model.grid.shape)}")
    res = fit(prior.labels, model.grid, fit_settings(model))
    log(f"anchors: the prior's fit reaches IoU {res.metrics.iou:.4f}, mIoU {res.metrics.miou:.4f} against the prior")
    save_primitives(path, res.superquadrics, model.grid, shape=model.shape, overwrite=True,
                    extra={"prior_of": str(train_infos), "iou": res.metrics.iou, "miou": res.metrics.miou})
    return path
