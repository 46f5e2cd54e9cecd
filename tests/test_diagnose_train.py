"""benchmarks/diagnose_train.py: the per-class tallies on hand-made grids, and a run on a micro checkpoint."""

import math

import pytest
import torch

from benchmarks.diagnose_train import OccupancyTally, centre_distances, depth_errors, main
from quadtk.core.classes import CLASS_NAMES, EMPTY
from quadtk.core.rays import DepthBins
from tests.test_train import small_data  # noqa: F401  (the session's small dataset)

MANMADE = CLASS_NAMES.index("manmade")


def test_a_wall_one_voxel_off_is_missed_but_counted_within_one_voxel():
    truth = torch.full((8, 8, 4), EMPTY)
    truth[4, :, :] = MANMADE
    pred = torch.full_like(truth, EMPTY)
    pred[5, :4, :] = MANMADE  # half the wall, one voxel behind it
    p_occ = torch.zeros(truth.shape)
    p_occ[4, :, :] = 0.25
    t = OccupancyTally([MANMADE])
    t.add(pred, truth, p_occ)
    (row,) = t.rows()
    assert row["iou"] == 0 and row["recall"] == 0
    assert row["recall1"] == pytest.approx(0.5 + 1 / 8)  # the predicted half, and the row next to it
    assert row["precision1"] == 1.0 and row["ratio"] == 0.5 and row["p_occ"] == 0.25


def test_depth_errors_take_the_most_likely_bin_and_mark_no_hit():
    bins = DepthBins(3, 0.0, 6.0, "uniform")  # centres 1, 3, 5 m
    logits = torch.zeros(1, 1, 4, 1, 2)  # (B, N, K + 1, h, w): 3 bins and "no hit"
    logits[0, 0, 1, 0, 0] = 5.0  # ray 0: bin 1 (3 m)
    logits[0, 0, 3, 0, 1] = 5.0  # ray 1: no hit
    hit = torch.tensor([[[[True, True]]]])
    no_hit, err = depth_errors(logits, hit, torch.tensor([[[[3.5, 2.0]]]]), bins)
    assert no_hit.tolist() == [False, True]
    assert err[0] == pytest.approx(0.5) and math.isnan(err[1])


def test_centre_distances_reach_the_nearest_voxel_of_the_same_class():
    truth = torch.full((4, 4, 4), EMPTY)
    truth[0, 0, 0] = MANMADE
    truth[3, 3, 3] = 1  # another class, nearer to the second primitive: not counted
    centres = torch.stack(torch.meshgrid(*[torch.arange(4.0) + 0.5] * 3, indexing="ij"), -1)
    means = torch.tensor([[0.5, 0.5, 2.5], [3.5, 3.5, 3.5], [3.5, 3.5, 3.5]])
    d = centre_distances(means, torch.tensor([MANMADE, MANMADE, 1]), truth, centres, MANMADE)
    assert d.tolist() == pytest.approx([2.0, math.sqrt(27)])
    assert centre_distances(means, torch.tensor([1, 1, 1]), truth, centres, MANMADE).numel() == 0


def test_the_script_prints_its_three_tables_for_a_micro_checkpoint(small_data, tmp_path, capsys):  # noqa: F811
    from quadtk.train import train
    from tests.test_model_quadricformer import micro
    from tests.test_train import GRID, micro_run

    model = micro(grid=GRID.to_dict(), ray_head={"enabled": True, "bins": 12, "depth_max": 30.0},
                  anchors={"num": 20, "scale": 1.0, "placed": [2, 3]})
    train(micro_run(small_data, model=model, steps=1, ckpt_every=0, val_every=0), tmp_path / "run", log=lambda m: None)
    main([str(tmp_path / "run" / "checkpoints" / "last.pt"), "--frames", "1", "--classes", "manmade,vegetation"])
    out = capsys.readouterr().out
    assert "| manmade |" in out and "| vegetation |" in out and "head says no hit" in out
    assert "| manmade | placed |" in out and "| manmade | block 0 |" in out


def test_the_script_refuses_a_missing_checkpoint_and_an_unknown_class(tmp_path):
    with pytest.raises(SystemExit, match="diagnose_train: .*no_such.pt"):
        main([str(tmp_path / "no_such.pt")])
    with pytest.raises(SystemExit, match="unknown class 'cars'"):
        main([str(tmp_path / "no_such.pt"), "--classes", "cars"])
    with pytest.raises(SystemExit, match="--frames must be >= 1"):
        main([str(tmp_path / "no_such.pt"), "--frames", "0"])
