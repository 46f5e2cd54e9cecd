"""Occupancy metrics with the SurroundOcc conventions (docs/design.md §8.5).

An 18×18 confusion matrix over classes 0..17 (17 = empty) with the row and column of noise
(0) zeroed; per-class ``IoU_c = TP / (TP + FP + FN)`` for the semantic classes 1..16; **mIoU**
is their mean and **IoU** is the binary IoU of "any class in 1..16" against empty. Voxels with
ground-truth noise, and voxels outside an optional mask, do not count.

For one frame, a class absent from both ground truth and prediction has no IoU (``None``)
and is left out of the mean; accumulated over a dataset (``a + b`` adds confusion matrices)
every class occurs, and this is the SurroundOcc mIoU.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .core.classes import CLASS_NAMES, EMPTY, NOISE, NUM_CLASSES

SEMANTIC = list(range(1, 17))


def confusion_matrix(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``(18, 18)`` int64 counts, rows = ground truth, columns = prediction; noise zeroed.

    Args:
        pred, target: integer labels of the same shape, values in 0..17.
        mask: optional bool tensor of that shape; False voxels are left out.
    """
    if pred.shape != target.shape:
        raise ValueError(f"prediction shape {tuple(pred.shape)} != target shape {tuple(target.shape)}")
    p = pred.reshape(-1).long()
    t = target.reshape(-1).long()
    if mask is not None:
        keep = mask.reshape(-1).bool()
        p, t = p[keep], t[keep]
    cm = torch.bincount(t * NUM_CLASSES + p, minlength=NUM_CLASSES * NUM_CLASSES).reshape(NUM_CLASSES, NUM_CLASSES)
    cm[NOISE, :] = 0
    cm[:, NOISE] = 0
    return cm.cpu()


@dataclass
class OccupancyMetrics:
    """Scores from a confusion matrix (see the module docstring)."""

    confusion: torch.Tensor
    iou: float = field(init=False)
    miou: float = field(init=False)
    per_class: dict[str, float | None] = field(init=False)

    def __post_init__(self) -> None:
        cm = self.confusion.double()
        tp = cm.diag()
        fp = cm.sum(0) - tp
        fn = cm.sum(1) - tp
        denom = tp + fp + fn
        per = {}
        vals = []
        for c in SEMANTIC:
            if denom[c] > 0:
                v = float(tp[c] / denom[c])
                per[CLASS_NAMES[c]] = v
                vals.append(v)
            else:
                per[CLASS_NAMES[c]] = None
        self.per_class = per
        self.miou = float(sum(vals) / len(vals)) if vals else float("nan")
        tp_occ = cm[1:EMPTY, 1:EMPTY].sum()
        fp_occ = cm[EMPTY, 1:EMPTY].sum()
        fn_occ = cm[1:EMPTY, EMPTY].sum()
        d = tp_occ + fp_occ + fn_occ
        self.iou = float(tp_occ / d) if d > 0 else float("nan")

    def __add__(self, other: "OccupancyMetrics") -> "OccupancyMetrics":
        return OccupancyMetrics(self.confusion + other.confusion)

    def to_dict(self) -> dict:
        return {"iou": self.iou, "miou": self.miou, "per_class_iou": self.per_class}


def occupancy_metrics(pred, target, mask=None) -> OccupancyMetrics:
    """IoU, mIoU and per-class IoU of integer label volumes (any matching shapes)."""
    return OccupancyMetrics(confusion_matrix(pred, target, mask))
