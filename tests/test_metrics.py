"""SurroundOcc metrics (quadtk.metrics): IoU of occupied vs empty, mIoU over classes 1..16."""

import pytest
import torch

from quadtk.metrics import occupancy_metrics


def test_metrics_conventions():
    gt = torch.tensor([1, 1, 2, 17, 17, 0, 3])
    pred = torch.tensor([1, 2, 2, 17, 1, 5, 17])
    m = occupancy_metrics(pred, gt)
    # class 1: tp 1, fp 1 (from empty), fn 1 -> 1/3; class 2: tp 1, fp 1 -> 1/2; class 3: fn -> 0
    assert m.per_class["barrier"] == pytest.approx(1 / 3)
    assert m.per_class["bicycle"] == pytest.approx(1 / 2)
    assert m.per_class["bus"] == 0.0
    assert m.per_class["car"] is None  # absent from both
    assert m.miou == pytest.approx((1 / 3 + 1 / 2 + 0) / 3)
    # binary: occupied gt {0,1,2,6}, predicted occupied {0,1,2,4}; noise voxel ignored
    assert m.iou == pytest.approx(3 / 5)
    masked = occupancy_metrics(pred, gt, mask=torch.tensor([1, 1, 1, 1, 0, 1, 0]).bool())
    assert masked.iou == 1.0
    assert (m + m).confusion.sum() == 2 * m.confusion.sum()
