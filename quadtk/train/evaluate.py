"""Evaluation: SurroundOcc IoU / mIoU over a dataset, inference latency and memory, and the
voxel-prior baseline.

:func:`evaluate_checkpoint` scores a checkpoint on its run's validation (or training, or synthetic
layout-shift: :func:`~quadtk.train.frames.shift_split`) frames or on an info pickle: the network rebuilt from the checkpoint, the frames found and opened as the
run's settings say, then :func:`evaluate`.

:func:`evaluate` runs a predictor frame by frame (batch 1), adds up one 18x18 confusion matrix
over the whole set (:mod:`quadtk.metrics`; the Occ3D camera mask restricts it when the data
has one) and times each prediction; under torchrun each rank takes every ``world``-th frame
and the matrices are summed over the ranks. The latency is the median over the frames after
the first (warm), the model's forward and the mixture head, without data loading. The peak
memory is :func:`peak_memory_mb`'s.

With ``visible=True`` the metrics are computed a second time over the voxels the cameras see
(:func:`quadtk.data.raycast.camera_visibility`: a voxel some camera ray reaches at or before its
first occupied voxel, traced through the frame's ground truth with the frame's ``lidar2img``, one
ray per pixel of the images the predictor gets), inside the dataset's own mask if it has one.
The all-voxel figures follow the SurroundOcc convention (comparable with the paper); the visible
ones leave out what no camera could show, where a prior that ignores the images scores for free.

:func:`mean_colour` wraps a predictor so that every image is replaced by its mean colour: the
drop from the normal score is what the images' content carries. :class:`OtherFrameImages` gives
every frame the images of the next one (the last the first's), with its own ground truth and
camera matrices: the drop says how much of the score the images of *this* scene earn, beyond
what any street's images do.

:class:`VoxelPrior` is the baseline that sees no image: every voxel gets the label it has most
often in the training ground truth.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..core.classes import NUM_CLASSES
from ..core.views import Views
from ..metrics import OccupancyMetrics, confusion_matrix
from .checkpoint import load_model
from .distributed import Dist, all_reduce_sum
from .frames import open_dataset, resolve_splits, shift_split


@dataclass
class EvalResult:
    """Metrics of a dataset, and the predictor's speed on it."""

    metrics: OccupancyMetrics
    frames: int
    latency_s: float | None = None
    peak_memory_mb: float | None = None
    latencies: list[float] = field(default_factory=list)
    visible: OccupancyMetrics | None = None  # the metrics over camera-visible voxels (``visible=True``)
    visible_share: float | None = None  # share of the scored voxels that are visible

    def to_dict(self) -> dict:
        d = {**self.metrics.to_dict(), "frames": self.frames, "latency_s": self.latency_s,
             "peak_memory_mb": self.peak_memory_mb}
        if self.visible is not None:
            d["visible"] = {**self.visible.to_dict(), "share": self.visible_share}
        return d


def reset_peak_memory(device: str) -> None:
    """Start :func:`peak_memory_mb`'s count afresh (on a GPU; the CPU's cannot be reset)."""
    if device == "cuda" and torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()


def peak_memory_mb(device: str) -> float:
    """Peak memory in MiB.

    On a GPU: the most CUDA memory torch had allocated at once since :func:`reset_peak_memory`
    (:func:`evaluate` resets it when it starts) — the network's tensors and every buffer of the
    mixture kernels, which are torch tensors. Not in it: the CUDA context, torch's cached but
    unused blocks, and Taichi's own device memory (its runtime, allocated once when it starts,
    and the device copies of host arrays handed to it), which torch cannot see.
    On the CPU: the process's resident-set high-water mark since it started (everything,
    Taichi included).
    """
    if device == "cuda" and torch.cuda.is_available():
        return torch.cuda.max_memory_allocated() / 2 ** 20
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def model_predictor(model, device: str) -> Callable[[dict], torch.Tensor]:
    """``batch -> (B, X, Y, Z)`` labels of a :class:`~quadtk.model.QuadricFormer` (eval mode)."""
    model.eval()

    def predict(batch: dict) -> torch.Tensor:
        _, occ = model.predict(batch["images"].to(device), batch["lidar2img"].to(device))
        return occ.labels()

    return predict


def mean_colour(predict: Callable[[dict], torch.Tensor]) -> Callable[[dict], torch.Tensor]:
    """``predict`` on the batch with every image replaced by its mean colour (module docstring)."""

    def flat(batch: dict) -> torch.Tensor:
        images = batch["images"]
        return predict({**batch, "images": images.mean(dim=(-2, -1), keepdim=True).expand_as(images).contiguous()})

    return flat


class OtherFrameImages:
    """``dataset`` (its first ``frames`` frames, 0 = all) with frame ``i`` given the images of frame
    ``(i + 1) mod n`` — its own ground truth, mask and camera matrices (module docstring)."""

    def __init__(self, dataset, frames: int = 0):
        self.dataset = dataset
        self.n = len(dataset) if frames <= 0 else min(frames, len(dataset))
        if self.n < 2:
            raise ValueError("another frame's images need at least two frames")

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return {**self.dataset[i], "images": self.dataset[(i + 1) % self.n]["images"]}

    def __getattr__(self, name):  # grid, ground_truth, ... of the wrapped dataset
        if name == "dataset":  # not set yet (an unpickled copy): no recursion
            raise AttributeError(name)
        return getattr(self.dataset, name)


def _visible(batch: dict, grid) -> torch.Tensor:
    """``(B, X, Y, Z)`` camera visibility of a batch's frames on ``grid`` (module docstring)."""
    from ..data.raycast import camera_visibility

    vis = torch.from_numpy(camera_visibility(batch["labels"], grid, Views.of_images(batch["images"], batch["lidar2img"])))
    return vis if batch["mask"] is None else vis & batch["mask"].bool()


def evaluate(predict: Callable[[dict], torch.Tensor], dataset, *, dist: Dist = Dist(), frames: int = 0,
             device: str = "cpu", progress: Callable[[int, int], None] | None = None, visible: bool = False) -> EvalResult:
    """Score ``predict`` on ``dataset`` (module docstring); ``frames > 0`` takes the first N only;
    ``visible``: also score the camera-visible voxels."""
    from ..data import collate_occupancy

    n = len(dataset) if frames <= 0 else min(frames, len(dataset))
    mine = list(range(dist.rank, n, dist.world_size))
    cm = torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)
    cm_vis = torch.zeros_like(cm) if visible else None
    seen = total = 0
    grid = None
    if visible and mine:  # the frames' grid, read once (a dataset without grid metadata: from its first frame)
        grid = getattr(dataset, "grid", None) or dataset.ground_truth(mine[0]).grid
    times = []
    reset_peak_memory(device)
    for k, i in enumerate(mine):
        batch = collate_occupancy([dataset[i]])
        if batch["labels"] is None:
            raise ValueError(f"frame {i} of the evaluation data has no ground truth")
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.no_grad():
            pred = predict(batch)
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        cm += confusion_matrix(pred.cpu(), batch["labels"], batch["mask"])
        if cm_vis is not None:
            vis = _visible(batch, grid)
            cm_vis += confusion_matrix(pred.cpu(), batch["labels"], vis)
            seen += int(vis.sum())
            total += int(batch["labels"].numel() if batch["mask"] is None else batch["mask"].sum())
        if progress:
            progress(k + 1, len(mine))
    on_gpu = dist.enabled and device == "cuda"
    cm = all_reduce_sum(cm.to("cuda") if on_gpu else cm, dist).cpu()
    vis_metrics = share = None
    if cm_vis is not None:
        counts = torch.tensor([seen, total], dtype=torch.int64)
        cm_vis = all_reduce_sum(cm_vis.to("cuda") if on_gpu else cm_vis, dist).cpu()
        counts = all_reduce_sum(counts.to("cuda") if on_gpu else counts, dist).cpu()
        vis_metrics, share = OccupancyMetrics(cm_vis), float(counts[0]) / max(1, int(counts[1]))
    warm = times[1:] if len(times) > 1 else times
    return EvalResult(OccupancyMetrics(cm), n, statistics.median(warm) if warm else None, peak_memory_mb(device), times,
                      vis_metrics, share)


@dataclass
class CheckpointEval:
    """What :func:`evaluate_checkpoint` returns: the scores of ``checkpoint`` (at ``step``) on ``data``."""

    checkpoint: Path
    step: int
    data: Path
    result: EvalResult
    mean_colour: EvalResult | None = None  # the scores with mean-colour images (``mean_colour_images``)
    other_frame: EvalResult | None = None  # the scores with the next frame's images (``other_frame_images``)


SPLITS = ("val", "train", "shift")  # the run's splits evaluate_checkpoint knows by name


def evaluate_checkpoint(path, data=None, *, split: str = "val", frames: int = 0, device: str = "cpu",
                        progress: Callable[[int, int], None] | None = None,
                        log: Callable[[str], None] = print, visible: bool = False,
                        mean_colour_images: bool = False, other_frame_images: bool = False,
                        loaded=None) -> CheckpointEval:
    """Score the network of checkpoint ``path`` (module docstring).

    Args:
        data: an info pickle to evaluate on; None: the ``split`` of the run's data settings —
            ``"val"``, ``"train"`` or, for a run on the synthetic dataset, ``"shift"`` (the
            layout-shift split); synthetic splits are generated if they are missing.
        frames: the first N frames only (0 = all); device: ``"cpu"`` or ``"cuda"``;
        progress: called as ``progress(done, total)`` after each frame; log: one-line messages.
        visible: also score the camera-visible voxels (:func:`evaluate`).
        mean_colour_images: score a second time with every image replaced by its mean colour
            (:func:`mean_colour`), into ``CheckpointEval.mean_colour``.
        other_frame_images: score once more with every frame given the next frame's images
            (:class:`OtherFrameImages`), into ``CheckpointEval.other_frame``.
        loaded: what :func:`~quadtk.train.checkpoint.load_model` returned for ``path`` on
            ``device``, to score one network on several splits without rebuilding it.
    Raises:
        CheckpointError: the checkpoint cannot be used; FileNotFoundError: the frames are missing.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    model, cfg, ckpt = loaded if loaded is not None else load_model(path, device)
    if data is not None:
        infos = Path(data)
    elif split == "shift":
        infos = shift_split(cfg.data, cfg.model.grid, log=log)
    else:
        infos = resolve_splits(cfg.data, cfg.model.grid, log=log)[split == "val"]
    dataset = open_dataset(infos, cfg.data, cfg.model.image_size)
    predictor = model_predictor(model, device)
    res = evaluate(predictor, dataset, frames=frames, device=device, progress=progress, visible=visible)
    flat = evaluate(mean_colour(predictor), dataset, frames=frames, device=device) if mean_colour_images else None
    other = (evaluate(predictor, OtherFrameImages(dataset, frames), device=device) if other_frame_images else None)
    return CheckpointEval(Path(path), ckpt["step"], infos, res, flat, other)



class VoxelPrior:
    """The most frequent training label of every voxel (ties: the lower class index).

    Build with :meth:`fit` over datasets whose frames share one grid; call on a batch like a
    predictor.
    """

    def __init__(self, labels: torch.Tensor):
        self.labels = labels

    @classmethod
    def fit(cls, dataset, progress: Callable[[int, int], None] | None = None) -> "VoxelPrior":
        counts = None
        for i in range(len(dataset)):
            lab = np.asarray(dataset.ground_truth(i).labels, dtype=np.int64)  # no images are decoded
            if counts is None:
                counts = np.zeros((NUM_CLASSES,) + lab.shape, dtype=np.int64)
            if lab.shape != counts.shape[1:]:
                raise ValueError(f"frame {i} has a grid of shape {lab.shape}, others {counts.shape[1:]}")
            n = lab.size
            counts += np.bincount(lab.ravel() * n + np.arange(n), minlength=NUM_CLASSES * n).reshape(counts.shape)
            if progress:
                progress(i + 1, len(dataset))
        if counts is None:
            raise ValueError("no training frames to build the prior from")
        return cls(torch.from_numpy(counts.argmax(0)))

    def __call__(self, batch: dict) -> torch.Tensor:
        B = batch["labels"].shape[0]
        return self.labels.expand(B, *self.labels.shape)
