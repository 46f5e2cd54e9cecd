"""The ray head and the anchors it places: settings, placement on the rays, gradients, overfitting."""

import pytest
import torch

from quadtk.core.rays import ray_grid
from quadtk.core.views import Views
from quadtk.model import ModelConfig, QuadricFormer
from quadtk.model.rays import depth_bins
from tests.test_model_quadricformer import GRID, H, W, micro, random_labels, rig_inputs
from tests.test_train import small_data  # noqa: F401  (the session's small dataset)

RAYS = {"enabled": True, "bins": 12, "depth_max": 30.0}


def rays_model(placed=(3, 4), num=20, anchor_over=None, **over):
    anchors = {"num": num, "scale": 1.0, "placed": list(placed), **(anchor_over or {})}
    return QuadricFormer(micro(**{"ray_head": RAYS, "anchors": anchors, **over}))


def test_ray_options_round_trip_through_settings_files(tmp_path):
    cfg = micro(ray_head={**RAYS, "spacing": "uniform", "depth_weight": 0.5, "offset": True, "offset_weight": 2.0,
                          "render": 0.5, "render_step": 0.4, "occupancy": 0.3},
                anchors={"num": 8, "placed": [2, 3], "placed_scale": 0.7, "placed_select": "evidence",
                         "placed_pull": 0.5},
                head={"class_weights": "balanced", "empty_weight": 0.25})
    for name in ("m.json", "m.toml"):
        cfg.save(tmp_path / name)
        back = ModelConfig.from_file(tmp_path / name)
        assert back == cfg and back.anchors.placed == (2, 3) and back.ray_head.spacing == "uniform"
        assert back.anchors.placed_pull == 0.5
        assert back.anchors.placed_select == "evidence" and back.ray_head.offset and back.ray_head.offset_weight == 2.0
        assert back.head.class_weights == "balanced" and back.head.empty_weight == 0.25
        assert back.ray_head.render == 0.5 and back.ray_head.render_step == 0.4 and back.ray_head.occupancy == 0.3
    assert ModelConfig.from_dict(micro().to_dict()).head.empty_weight is None  # unset stays unset


def test_head_class_weights_default_balanced_and_the_empty_weight():
    from quadtk.core.classes import EMPTY, REFERENCE_CLASS_WEIGHTS

    labels = torch.full((1, 4, 4, 2), EMPTY)
    labels[0, 0, 0, 0] = 1  # one barrier voxel
    labels[0, 1:, :, 0] = 11  # 12 of road
    labels[0, 0, 1:, 0] = 4  # 3 of car
    labels[0, 3, 3, 1] = 0  # noise: left out
    assert QuadricFormer(micro()).head.class_weights(labels) is None  # the loss's own table
    w = QuadricFormer(micro(head={"empty_weight": 0.1})).head.class_weights(labels)
    assert w[EMPTY] == pytest.approx(0.1) and w[1] == pytest.approx(REFERENCE_CLASS_WEIGHTS[1])
    w = QuadricFormer(micro(head={"loss_kind": "fit", "empty_weight": 0.1})).head.class_weights(labels)
    assert w[EMPTY] == pytest.approx(0.1) and w[1] == 1.0  # the fit loss's own table is uniform
    w = QuadricFormer(micro(head={"class_weights": "balanced"})).head.class_weights(labels)
    # median of the counts present (1, 3, 12) is 3: barrier sqrt(3), car 1, road sqrt(1/4) clipped to 1
    assert w[1] == pytest.approx(3 ** 0.5) and w[4] == 1.0 and w[11] == 1.0 and w[EMPTY] == 1.0
    mask = torch.ones_like(labels, dtype=torch.bool)
    mask[0, 0, 0, 0] = False  # the barrier voxel masked out: car and road present, median 3
    w = QuadricFormer(micro(head={"class_weights": "balanced", "empty_weight": 0.5})).head.class_weights(labels, mask)
    assert w[1] == 1.0 and w[EMPTY] == 0.5


def test_the_head_loss_weights_change_the_loss_and_keep_it_finite():
    torch.manual_seed(0)
    images, l2i = rig_inputs(2)
    labels = random_labels(2)
    losses = {}
    for name, head in (("default", {}), ("empty", {"empty_weight": 0.1}), ("balanced", {"class_weights": "balanced"})):
        torch.manual_seed(0)
        model = QuadricFormer(micro(head=head))
        L = model.loss(model(images, l2i), labels)
        L["loss"].backward()
        assert torch.isfinite(L["loss"]) and all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        losses[name] = float(L["loss"].detach())
    assert len({round(v, 6) for v in losses.values()}) == 3


def test_placed_anchors_need_the_ray_head():
    with pytest.raises(ValueError, match="needs ray_head.enabled"):
        micro(anchors={"num": 8, "placed": [2, 3]})


def test_placed_anchors_lie_on_their_rays_at_the_predicted_depth():
    torch.manual_seed(0)
    model = rays_model(placed=(3, 4)).eval()
    assert model.num_primitives == 20 + 6 * 3 * 4
    bins = depth_bins(model.cfg.ray_head)
    j = 2  # make the head predict bin j everywhere
    last = model.ray_head.net[-1]
    torch.nn.init.zeros_(last.weight)
    with torch.no_grad():
        last.bias.zero_()
        last.bias[j] = 10.0
    images, l2i = rig_inputs(1)
    out = model(images, l2i)
    rays = out.rays
    assert rays.depth.shape[2] == model.cfg.ray_head.bins + 1
    assert out.views.lidar2img is l2i and out.views.image_hw == (H, W)
    sq, _, _ = model.placed(rays, model.image_features(images)[0], out.views)
    c, d = ray_grid(Views(l2i, (H, W)), (3, 4))
    want = (c[:, :, None, None] + float(bins.centres()[j]) * d).reshape(1, -1, 3)
    lo, hi = torch.tensor(GRID.origin), torch.tensor(GRID.upper)
    inside = ((want > lo + 1e-3) & (want < hi - 1e-3)).all(-1)
    assert inside.sum() >= 6  # some rays' points at that depth are inside the small grid
    torch.testing.assert_close(sq.means[inside], want[inside], atol=1e-4, rtol=0)
    assert ((sq.means >= lo) & (sq.means <= hi)).all()  # the others are clamped into it
    torch.testing.assert_close(sq.semantics.sum(-1), torch.ones(1, 72))


def test_with_offsets_placed_anchors_sit_at_the_predicted_fraction_of_their_bin():
    torch.manual_seed(0)
    model = QuadricFormer(micro(ray_head={**RAYS, "offset": True}, anchors={"num": 20, "scale": 1.0, "placed": [3, 4]})).eval()
    bins = depth_bins(model.cfg.ray_head)
    K, C = bins.count, model.ray_head.num_classes
    j, frac = 5, 0.25  # every ray: bin j, a quarter of the way into it
    last = model.ray_head.net[-1]
    assert last.out_channels == K + 1 + C + K
    torch.nn.init.zeros_(last.weight)
    with torch.no_grad():
        last.bias.zero_()
        last.bias[j] = 10.0
        last.bias[K + 1 + C + j] = float(torch.logit(torch.tensor(frac)))
    images, l2i = rig_inputs(1)
    out = model(images, l2i)
    assert out.rays.offset.shape[2] == K
    sq, _, _ = model.placed(out.rays, model.image_features(images)[0], out.views)
    e = bins.edges()
    c, d = ray_grid(Views(l2i, (H, W)), (3, 4))
    want = (c[:, :, None, None] + float(e[j] + frac * (e[j + 1] - e[j])) * d).reshape(1, -1, 3)
    lo, hi = torch.tensor(GRID.origin), torch.tensor(GRID.upper)
    inside = ((want > lo + 1e-3) & (want < hi - 1e-3)).all(-1)
    assert inside.sum() >= 6
    torch.testing.assert_close(sq.means[inside], want[inside], atol=1e-4, rtol=0)


def test_the_offset_loss_is_the_l1_of_the_fraction_at_the_true_bin():
    from quadtk.model.rays import _offset_loss, predicted_depth
    from quadtk.core.rays import DepthBins

    bins = DepthBins(4, 0.0, 8.0, "uniform")  # bins of 2 m
    depth = torch.tensor([[[[1.5, 6.2, float("inf")]]]])  # (B, N, h, w): bin 0 at 0.75, bin 3 at 0.1, no hit
    target = bins.index(depth)
    assert target.tolist() == [[[[0, 3, 4]]]]
    logits = torch.zeros(1, 1, 4, 1, 3)  # every fraction 0.5
    assert float(_offset_loss(logits, depth, target, bins)) == pytest.approx((0.25 + 0.4) / 2)
    logits[0, 0, 0, 0, 0] = float(torch.logit(torch.tensor(0.75)))
    logits[0, 0, 3, 0, 1] = float(torch.logit(torch.tensor(0.1)))
    assert float(_offset_loss(logits, depth, target, bins)) == pytest.approx(0.0, abs=1e-6)
    # placing by that prediction gives back the depths; "no hit" gives the bins' end
    onehot = torch.nn.functional.one_hot(target, 5).movedim(-1, 2).float() * 10
    torch.testing.assert_close(predicted_depth(onehot, logits, bins), torch.tensor([[[[1.5, 6.2, 8.0]]]]))
    torch.testing.assert_close(predicted_depth(onehot, None, bins), torch.tensor([[[[1.0, 7.0, 8.0]]]]))
    nothing = bins.index(torch.full((1, 1, 1, 2), float("inf")))
    assert float(_offset_loss(logits[..., :2], torch.full((1, 1, 1, 2), float("inf")), nothing, bins)) == 0.0


def test_rays_are_chosen_one_per_cell_by_score_then_the_others():
    from quadtk.core.grid import GridSpec
    from quadtk.model.rays import select_rays

    grid = GridSpec((-10.0, -10.0, -2.0), (0.5, 0.5, 0.5), (40, 40, 8))
    # rays 0-2 see one surface (one 2 m cell), ray 3 a far one, ray 4 another cell with a low score
    points = torch.tensor([[[1.1, 1.1, 0.1], [1.5, 1.2, 0.3], [1.9, 1.9, 0.9], [8.0, -7.0, 0.0], [-5.0, 3.0, 0.0]]])
    score = torch.tensor([[0.5, 0.9, 0.7, 0.6, 0.1]])
    pick = select_rays(score, points, grid, cell=2.0, count=3)
    assert pick.tolist() == [[1, 3, 4]]  # the best ray of each cell, by score
    pick = select_rays(score, points, grid, cell=2.0, count=5)
    assert pick.tolist() == [[1, 3, 4, 2, 0]]  # then the other rays, by score
    # a point outside the grid still falls into a border cell; two scenes chosen on their own
    far = torch.cat([points, points.flip(1) * 100], 0)
    pick = select_rays(torch.cat([score, score.flip(1)]), far, grid, cell=2.0, count=2)
    assert pick.shape == (2, 2) and pick[0].tolist() == [1, 3]
    with pytest.raises(ValueError, match="cannot place 6 anchors on 5 rays"):
        select_rays(score, points, grid, cell=2.0, count=6)


def test_level_size_is_the_feature_maps_and_too_many_evidence_anchors_are_refused_in_the_settings():
    for size in ((48, 96), (50, 70)):
        cfg = micro(image_size=list(size), neck={"channels": 16, "extra_levels": 1})
        maps = QuadricFormer(cfg).image_features(torch.zeros(1, 1, 3, *size))
        assert [tuple(m.shape[-2:]) for m in maps] == [cfg.level_size(level) for level in range(len(maps))]
    assert micro(ray_head=RAYS, anchors={"placed": [6, 12], "placed_select": "evidence"}).level_size(0) == (6, 12)
    with pytest.raises(ValueError, match=r"anchors.placed 6 x 13 asks for more anchors per camera than the ray "
                                         r"head's level 0 has pixels \(6 x 12"):
        micro(ray_head=RAYS, anchors={"placed": [6, 13], "placed_select": "evidence"})
    micro(ray_head=RAYS, anchors={"placed": [6, 13]})  # a grid of rays may be finer than the level


def test_evidence_placed_anchors_sit_on_the_head_pixels_that_see_a_hit():
    torch.manual_seed(0)
    model = rays_model(placed=(1, 2), anchor_over={"placed_select": "evidence", "placed_cell": 1.0}).eval()
    assert model.num_primitives == 20 + 6 * 1 * 2
    images, l2i = rig_inputs(1)
    out = model(images, l2i)
    level = model.image_features(images)[0]
    h, w = level.shape[-2:]
    # the head says "no hit" everywhere except one pixel per camera, which hits at bin 3
    bins = depth_bins(model.cfg.ray_head)
    depth = torch.full_like(out.rays.depth, -10.0)
    depth[:, :, -1] = 10.0
    depth[:, :, 3, 1, 2] = 20.0
    out.rays.depth = depth
    sq, feats, _ = model.placed(out.rays, level, out.views)
    c, d = ray_grid(out.views, (h, w))
    want = c[0] + float(bins.centres()[3]) * d[0, :, 1, 2]  # (N, 3)
    lo, hi = torch.tensor(GRID.origin), torch.tensor(GRID.upper)
    want = torch.maximum(torch.minimum(want, hi - 1e-3), lo + 1e-3)
    got = sq.means[0]
    for n in range(6):  # each camera's hit pixel carries an anchor
        assert (got - want[n]).norm(dim=-1).min() < 1e-4
    assert feats.shape == (1, 12, model.cfg.dim)


def test_ray_losses_reach_the_trunk_and_a_micro_run_overfits_one_frame():
    torch.manual_seed(0)
    model = rays_model(ray_head={**RAYS, "offset": True, "offset_weight": 10.0, "render": 1.0, "occupancy": 1.0},
                       head={"class_weights": "balanced", "empty_weight": 0.25})
    images, l2i = rig_inputs(1)
    labels = random_labels(1)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    first = None
    for step in range(30):
        out = model(images, l2i)
        L = model.loss(out, labels)
        opt.zero_grad()
        L["loss"].backward()
        if step == 0:
            first = {k: float(v) for k, v in L["rays"].items()} | {"loss": float(L["loss"].detach())}
            assert model.backbone.conv1.weight.grad.abs().sum() > 0
            assert model.placed.feature.weight.grad.abs().sum() > 0
            assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        opt.step()
    last = {k: float(v) for k, v in L["rays"].items()} | {"loss": float(L["loss"].detach())}
    assert last["depth"] < 0.6 * first["depth"] and last["class"] < 0.6 * first["class"]
    assert last["offset"] < 0.6 * first["offset"] and last["render"] < 0.8 * first["render"]
    assert last["occupancy"] < 0.8 * first["occupancy"]
    assert last["loss"] < 0.6 * first["loss"]


def test_state_dict_round_trip_with_the_ray_head():
    torch.manual_seed(0)
    a = rays_model().eval()
    b = rays_model().eval()
    b.load_state_dict(a.state_dict())
    images, l2i = rig_inputs(1)
    torch.testing.assert_close(a(images, l2i).final.means, b(images, l2i).final.means)


def test_a_run_with_the_ray_head_and_placed_anchors_resumes_exactly(small_data, tmp_path):  # noqa: F811
    from quadtk.train import DataConfig, train
    from quadtk.train.checkpoint import load_checkpoint
    from tests.test_train import GRID as TRAIN_GRID, _records, micro_run

    model = micro(grid=TRAIN_GRID.to_dict(), ray_head={**RAYS, "offset": True, "render": 1.0, "occupancy": 0.5},
                  anchors={"num": 20, "scale": 1.0, "placed": [2, 3], "placed_select": "evidence",
                           "placed_pull": 1.0},
                  head={"class_weights": "balanced", "empty_weight": 0.25})
    cfg = micro_run(small_data, model=model, steps=4, ckpt_every=0, val_every=0,
                    data=DataConfig(train=str(small_data), augment=True))
    whole = train(cfg, tmp_path / "whole", log=lambda m: None)
    first = train(cfg, tmp_path / "split", until_step=2, log=lambda m: None)
    torch.manual_seed(7)
    rest = train(cfg, tmp_path / "split", log=lambda m: None)
    assert first.losses + rest.losses == whole.losses
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "split" / "checkpoints" / "last.pt")["model"]
    assert any(k.startswith("ray_head.") for k in a) and all(torch.equal(a[k], b[k]) for k in a)
    records = [r for r in _records(tmp_path / "split") if "loss" in r]
    assert all(set(r["rays"]) == {"depth", "class", "offset", "occupancy", "render", "pull"} for r in records)


def test_the_occupancy_along_the_rays_has_its_own_channels_and_loss():
    torch.manual_seed(0)
    both = rays_model(ray_head={**RAYS, "offset": True, "occupancy": 1.0})
    K, C = both.cfg.ray_head.bins, both.ray_head.num_classes
    assert both.ray_head.net[-1].out_channels == K + 1 + C + K + K
    images, l2i = rig_inputs(1)
    labels = random_labels(1)
    out = both(images, l2i)
    assert out.rays.offset.shape == out.rays.occupancy.shape == out.rays.depth[:, :, :K].shape
    L = both.loss(out, labels)
    assert torch.isfinite(L["rays"]["occupancy"]) and L["rays"]["occupancy"] > 0
    off = rays_model(ray_head={**RAYS, "offset": True})
    assert off.ray_head.net[-1].out_channels == K + 1 + C + K and off(images, l2i).rays.occupancy is None
    assert "occupancy" not in off.loss(off(images, l2i), labels)["rays"]
    # the term is the mean binary cross-entropy of the logits against the marched shares
    from quadtk.core.rays import ray_occupancy
    from quadtk.model.rays import ray_loss

    h, w = out.rays.depth.shape[-2:]
    target, valid = ray_occupancy(labels, both.cfg.grid, out.views, (h, w), depth_bins(both.cfg.ray_head))
    logits = out.rays.occupancy.movedim(2, -1)[valid]
    want = torch.nn.functional.binary_cross_entropy_with_logits(logits, target[valid])
    got = ray_loss(out.rays, labels, both.cfg.grid, out.views, both.cfg.ray_head)["occupancy"]
    torch.testing.assert_close(got, want)


def test_the_placed_pull_reaches_the_blocks_and_skips_split_slots():
    torch.manual_seed(0)
    model = rays_model(placed=(2, 3), anchor_over={"placed_pull": 1.0}, prune_split={"k": 6, "extra_blocks": 1})
    images, l2i = rig_inputs(1)
    labels = random_labels(1)
    out = model(images, l2i)
    assert out.placed is not None and out.placed.index.shape == (1, 36) and out.prune_split is not None
    L = model.loss(out, labels)
    assert "pull" in L["rays"] and torch.isfinite(L["rays"]["pull"]) and float(L["rays"]["pull"]) > 0
    L["loss"].backward()
    assert model.blocks[0].refine.mlp[-1].weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    off = rays_model(placed=(2, 3), prune_split={"k": 6, "extra_blocks": 1})
    off.load_state_dict(model.state_dict())
    assert "pull" not in off.loss(off(images, l2i), labels)["rays"]
    # a slot that pruning-and-splitting changed has no target after the step
    from quadtk.model.rays import surface_loss, surface_targets

    side = out.prune_split[1][:, model.anchors.num:]
    assert (side != 0).any() and len(out.layers) == 2  # the step changed some placed slots (9 of 36 here)
    t = surface_targets(labels, model.cfg.grid, out.views, out.placed)
    last, n = out.final, model.anchors.num
    want = surface_loss(last.means[:, n:], last.semantics[:, n:], t, t[2] & (side == 0))
    first = surface_loss(out.layers[0].means[:, n:], out.layers[0].semantics[:, n:], t, t[2])
    torch.testing.assert_close(model.placed_pull(out, labels), (first + want) / 2)
