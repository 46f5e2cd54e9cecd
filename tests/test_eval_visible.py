"""Evaluation over camera-visible voxels, and with mean-colour images."""

import pytest
import torch

from quadtk.core.views import Views
from quadtk.train import DataConfig, evaluate, mean_colour
from tests.test_train import GRID, small_data  # noqa: F401  (the session's small dataset)


def test_visible_metrics_are_the_confusion_matrix_restricted_to_what_the_cameras_see(small_data):  # noqa: F811
    from quadtk.core.views import Views
    from quadtk.data import collate_occupancy
    from quadtk.data.raycast import camera_visibility
    from quadtk.metrics import occupancy_metrics
    from quadtk.train import open_dataset

    ds = open_dataset(small_data / "synth_infos_val.pkl", DataConfig(), (48, 96))
    guess = torch.full(GRID.shape, 17, dtype=torch.long)
    guess[:, :, :4] = 11
    res = evaluate(lambda batch: guess[None], ds, visible=True)
    preds, gts, masks = [], [], []
    for i in range(len(ds)):
        b = collate_occupancy([ds[i]])
        vis = torch.from_numpy(camera_visibility(b["labels"], GRID, Views(b["lidar2img"], (48, 96))))
        preds.append(guess[None]), gts.append(b["labels"]), masks.append(vis)
    want = occupancy_metrics(torch.cat(preds), torch.cat(gts), torch.cat(masks))
    assert res.visible.iou == pytest.approx(want.iou) and res.visible.miou == pytest.approx(want.miou)
    share = float(torch.cat(masks).float().mean())
    assert 0 < share < 1 and res.visible_share == pytest.approx(share)
    d = res.to_dict()
    assert d["visible"]["miou"] == pytest.approx(want.miou) and "per_class_iou" in d["visible"]
    assert "visible" not in evaluate(lambda batch: guess[None], ds).to_dict()


def test_mean_colour_gives_the_predictor_flat_images(small_data):  # noqa: F811
    from quadtk.train import open_dataset

    ds = open_dataset(small_data / "synth_infos_val.pkl", DataConfig(), (48, 96))
    seen = []

    def predictor(batch):
        seen.append(batch["images"])
        return torch.full((1, *GRID.shape), 17, dtype=torch.long)

    evaluate(mean_colour(predictor), ds, frames=1)
    (images,) = seen
    flat = images.flatten(-2)
    assert (flat.std(-1) < 1e-5).all()  # one colour per image and channel
    from quadtk.data import collate_occupancy

    real = collate_occupancy([ds[0]])["images"]
    torch.testing.assert_close(flat[..., 0], real.mean(dim=(-2, -1)))


def test_visible_loss_scores_the_head_loss_on_what_the_cameras_see(small_data):  # noqa: F811
    from quadtk.data import collate_occupancy
    from quadtk.data.raycast import camera_visibility
    from quadtk.model import QuadricFormer
    from quadtk.train import Dist, open_dataset
    from quadtk.train.step import TrainStep, build_optimizer
    from tests.test_train import micro_run

    cfg = micro_run(small_data, visible_loss=True)
    torch.manual_seed(0)
    model = QuadricFormer(cfg.model)
    opt, sched = build_optimizer(model, cfg)
    step = TrainStep(model, opt, sched, cfg, Dist())
    ds = open_dataset(small_data / "synth_infos_val.pkl", cfg.data, cfg.model.image_size)
    batch = collate_occupancy([ds[0]])
    out = model(batch["images"], batch["lidar2img"])
    got = step.loss(out, batch)["loss"]
    seen = torch.from_numpy(camera_visibility(batch["labels"], GRID, Views.of_images(batch["images"], batch["lidar2img"])))
    assert 0 < seen.float().mean() < 1
    torch.testing.assert_close(got, model.loss(out, batch["labels"], seen)["loss"])
    assert not torch.isclose(got, model.loss(out, batch["labels"])["loss"])
    assert TrainStep(model, opt, sched, cfg.replace(visible_loss=False), Dist()).loss(out, batch)["loss"] == \
        model.loss(out, batch["labels"])["loss"]


def test_other_frame_images_give_each_frame_the_next_frames_images(small_data):  # noqa: F811
    from quadtk.train import OtherFrameImages, open_dataset

    ds = open_dataset(small_data / "synth_infos_train.pkl", DataConfig(), (48, 96))
    other = OtherFrameImages(ds, frames=3)
    assert len(other) == 3 and other.grid == ds.grid
    for i, j in ((0, 1), (1, 2), (2, 0)):  # the first three frames in a ring
        got, own, theirs = other[i], ds[i], ds[j]
        torch.testing.assert_close(got["images"], theirs["images"])
        torch.testing.assert_close(got["lidar2img"], own["lidar2img"])
        assert torch.equal(torch.as_tensor(got["labels"]), torch.as_tensor(own["labels"]))
    assert not torch.equal(other[0]["images"], ds[0]["images"])
    with pytest.raises(ValueError, match="at least two frames"):
        OtherFrameImages(ds, frames=1)
