"""Camera rays through hand-made grids: first-hit depth and class, visibility, depth bins; the ray
head's targets and the anchors it places."""

import math

import numpy as np
import pytest
import torch

from quadtk import GridSpec
from quadtk.core.rays import DepthBins, first_hits, ray_grid, visibility_mask
from quadtk.core.views import Views
from quadtk.data.cameras import Camera

GRID = GridSpec((0.0, -8.0, -2.0), 0.5, (40, 32, 8))  # x 0..20, y -8..8, z -2..2 m
H, W = 24, 32


def forward_camera(x0=0.25) -> Views:
    """One scene's one camera at (x0, 0, 0) looking along +x (image x = -y, image y = -z), images of (H, W)."""
    rot = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera axes -> LiDAR
    K = np.array([[20.0, 0.0, W / 2], [0.0, 20.0, H / 2], [0.0, 0.0, 1.0]])
    cam = Camera("front", K, rot, np.array([x0, 0.0, 0.0]), H, W)
    return Views(torch.from_numpy(cam.lidar2img).float()[None, None], (H, W))


def wall_grid(x_index=20, label=15, z_top=6):
    """Empty grid with a wall of ``label`` filling the plane ``i = x_index`` below ``k = z_top``."""
    lab = torch.full((1, *GRID.shape), 17, dtype=torch.long)
    lab[0, x_index, :, :z_top] = label
    return lab


def test_rays_start_at_the_camera_and_reach_depth_along_the_axis():
    views = forward_camera(0.25)
    c, d = ray_grid(views, (H, W))
    torch.testing.assert_close(c[0, 0], torch.tensor([0.25, 0.0, 0.0]))
    # every ray advances one metre along the optical axis (+x) per unit of depth
    torch.testing.assert_close(d[..., 0], torch.ones_like(d[..., 0]))
    # the point at depth 5 of each ray projects back to its pixel centre at depth 5
    p = c[:, :, None, None] + 5.0 * d
    hom = torch.cat([p, torch.ones_like(p[..., :1])], -1)
    img = torch.einsum("ij,hwj->hwi", views.lidar2img[0, 0], hom[0, 0])
    torch.testing.assert_close(img[..., 2], torch.full((H, W), 5.0))
    u = img[..., 0] / img[..., 2]
    torch.testing.assert_close(u[0], torch.arange(W, dtype=torch.float32) + 0.5, atol=1e-4, rtol=0)


def test_a_wall_at_a_known_depth_gives_that_depth_and_class_where_it_is_seen():
    lab = wall_grid(x_index=20, label=15, z_top=6)  # wall face at x = 10 m, top at z = 1 m
    hits = first_hits(lab, GRID, forward_camera(0.25), (H, W), step=0.1)
    face = 10.0 - 0.25  # depth of the wall's face from the camera
    c, d = ray_grid(forward_camera(0.25), (H, W))
    at_wall = (c[:, :, None, None] + face * d)[0, 0]  # (H, W, 3): where each ray meets the face's plane
    z_at_wall = at_wall[..., 2]
    inside = (at_wall[..., 1].abs() < 8.0 - 0.05) & (z_at_wall > -2.0 + 0.05)
    sees = inside & (z_at_wall < 1.0 - 0.05)  # rays reaching the face below the wall's top
    assert sees.any() and (~sees).any()
    got = hits.depth[0, 0]
    assert (hits.classes[0, 0][sees] == 15).all()
    assert ((got[sees] - face).abs() <= 0.1 + 1e-4).all()
    # rays above the wall leave the grid without a hit: marked, depth inf
    over = z_at_wall > 1.0 + 0.6
    assert over.any()
    assert (hits.classes[0, 0][over] == -1).all() and torch.isinf(got[over]).all()
    assert not hits.hit[0, 0][over].any()


def _torch_visibility(lab, views):
    return visibility_mask(lab, GRID, views, step=0.1)


def _taichi_visibility(lab, views):
    from quadtk.data.raycast import camera_visibility

    return torch.from_numpy(camera_visibility(lab, GRID, views))


@pytest.mark.parametrize("impl", [_torch_visibility, _taichi_visibility], ids=["torch", "taichi"])
def test_a_box_behind_a_wall_is_not_visible_and_one_in_front_is(impl):
    lab = wall_grid(x_index=20, label=15, z_top=8)  # a wall of the grid's full height
    lab[0, 30:34, 14:18, 0:4] = 4  # a car behind the wall
    lab[0, 8:12, 14:18, 0:4] = 1  # a barrier in front of it
    vis = impl(lab, forward_camera(0.25))[0]
    assert not vis[30:34, 14:18, 0:4].any()  # hidden behind the wall
    assert not vis[21:].any()  # nothing behind the wall is seen
    assert vis[8, 15:17, 1:3].all()  # the barrier's front face
    assert not vis[11, 15:17, 1:3].any()  # its back, behind its front
    assert vis[20, 4:28, 1:7].any()  # the wall where the barrier does not hide it
    assert vis[2:8, 16, 3].all()  # the empty air between the camera and the barrier


def test_depth_bins_cover_the_range_and_mark_misses():
    b = DepthBins(8, 1.0, 41.0, "increasing")
    e = b.edges()
    assert e[0] == 1.0 and math.isclose(float(e[-1]), 41.0, rel_tol=1e-6)
    widths = e[1:] - e[:-1]
    assert (widths[1:] > widths[:-1]).all()  # finer near the camera
    d = torch.tensor([0.5, 1.0, float(e[3]) + 1e-3, 40.9, 41.5, math.inf])
    assert b.index(d).tolist() == [0, 0, 3, 7, 8, 8]
    u = DepthBins(4, 0.0, 8.0, "uniform")
    assert u.index(torch.tensor([1.9, 2.1, 7.99])).tolist() == [0, 1, 3]
    with pytest.raises(ValueError, match="min < max"):
        DepthBins(4, 5.0, 1.0)


def test_rays_check_their_inputs():
    with pytest.raises(ValueError, match="labels must be"):
        first_hits(torch.zeros(1, 3, 3, 3, dtype=torch.long), GRID, forward_camera(), (2, 2))
    with pytest.raises(ValueError, match="views of 2 scenes for labels of 1"):
        first_hits(wall_grid(), GRID, Views(torch.eye(4).expand(2, 1, 4, 4), (H, W)), (2, 2))
    with pytest.raises(ValueError, match=r"lidar2img must be a \(B, N, 4, 4\) tensor, got \(1, 4, 4\)"):
        Views(torch.eye(4)[None], (H, W))
    with pytest.raises(ValueError, match="image_hw must be"):
        Views(torch.eye(4)[None, None], (H, 0))


def test_the_exact_tracer_and_the_marcher_agree_on_first_hits():
    from quadtk.data.raycast import trace_rays

    lab = wall_grid(x_index=20, label=15, z_top=6)
    lab[0, 8:12, 10:16, 0:5] = 4
    views = forward_camera(0.25)
    hits = first_hits(lab, GRID, views, (H, W), step=0.05)
    c, d = ray_grid(views, (H, W))
    cls, depth, vis = trace_rays(lab[0].numpy(), GRID, c[0].expand(H * W, 3).numpy(), d[0].reshape(-1, 3).numpy())
    assert vis is None
    same = torch.from_numpy(cls.astype(np.int64)) == hits.classes.reshape(-1)
    assert same.float().mean() > 0.97  # rays that only clip a voxel's corner may differ
    both = torch.isfinite(torch.from_numpy(depth)) & same & hits.hit.reshape(-1)
    # the tracer's depth is where the ray enters the voxel; the marcher's first sample is at most one step later
    diff = hits.depth.reshape(-1)[both] - torch.from_numpy(depth)[both]
    assert (diff >= -1e-4).all() and (diff <= 0.05 + 1e-4).all()


def _log_free(labels, p=0.999):
    """``log(1 - p_occ)`` of a prediction that is ``p`` occupied where ``labels`` are, empty elsewhere."""
    return torch.where(labels != 17, math.log1p(-p), 0.0).float()


def test_rendering_a_wall_puts_the_first_hit_in_the_wall_s_bin():
    from quadtk.model.rays import render_hits

    views = forward_camera(0.0)
    labels = wall_grid(x_index=20, z_top=8)  # x in [10, 10.5), the whole plane
    bins = DepthBins(19, 1.0, 20.0, "uniform")  # 1 m bins: the wall's entry (depth 10) is bin 9
    hits = first_hits(labels, GRID, views, (H, W))
    target = bins.index(hits.depth)
    assert (target[hits.hit] == 9).all() and hits.hit.any() and (~hits.hit).any()  # some rays leave the box first
    probs = render_hits(_log_free(labels), GRID, views, (H, W), bins, step=0.5)  # (1, 1, K + 1, H, W)
    assert probs.shape == (1, 1, 20, H, W)
    torch.testing.assert_close(probs.sum(2), torch.ones(1, 1, H, W))
    got = probs.movedim(2, -1)
    assert (got[hits.hit][:, 9] > 0.95).all()  # the rays that see the wall stop there
    assert (got[~hits.hit][:, 19] > 0.95).all()  # those that leave the box see nothing
    empty = render_hits(torch.zeros(1, *GRID.shape), GRID, views, (4, 5), bins)
    assert (empty[:, :, -1] == 1).all()  # an empty prediction: no hit on any ray


def test_rendering_an_off_axis_box_agrees_with_the_ground_truth_march_ray_by_ray():
    """A bounded box off the optical axis: the rendered first hit lies in the marched target's bin
    for the rays that see it, and rays away from it see nothing (checks the image-to-grid axes,
    which a wall filling the whole view cannot)."""
    import torch.nn.functional as F

    from quadtk.model.rays import render_hits

    views = forward_camera(0.0)
    labels = torch.full((1, *GRID.shape), 17, dtype=torch.long)
    labels[0, 15:20, 20:26, 2:6] = 4  # x 7.5..10, y 2..5, z -1..1 m: left of the axis, at mid height
    bins = DepthBins(19, 1.0, 20.0, "uniform")  # the face (depth 7.5) in the middle of bin 6
    hits = first_hits(labels, GRID, views, (H, W), step=0.05)
    target = bins.index(hits.depth)  # K where the ray sees nothing
    seen = hits.hit[0, 0]
    target = target[0, 0]
    assert 0.03 < seen.float().mean() < 0.5 and (target[seen] == 6).float().mean() > 0.8  # most meet the face
    got = render_hits(_log_free(labels), GRID, views, (H, W), bins, step=0.25).argmax(2)[0, 0]
    assert (got[seen] == target[seen]).float().mean() > 0.9  # rays grazing an edge may stop a bin off
    assert ((got[seen] - target[seen]).abs() <= 1).all()
    # trilinear sampling blurs the box by half a voxel: only rays next to it may see it too
    near = F.max_pool2d(seen[None, None].float(), 3, 1, 1)[0, 0].bool()
    assert (got[~near] == bins.count).all()
    # the box is left of the axis (+y), on the image's left half (image x = -y), above nothing else
    assert seen.any(0).nonzero().max() < W // 2


def test_the_rendering_loss_prefers_the_wall_where_the_ground_truth_has_it():
    from quadtk.model.config import RayHeadConfig
    from quadtk.model.rays import RayPrediction, ray_loss, render_hits

    views = forward_camera(0.0)
    labels = wall_grid(x_index=20, z_top=8)
    cfg = RayHeadConfig(enabled=True, bins=19, depth_min=1.0, depth_max=20.0, spacing="uniform", render=1.0)
    pred = RayPrediction(torch.zeros(1, 1, 20, 6, 8), torch.zeros(1, 1, 17, 6, 8))
    losses = {}
    for x in (20, 24, 14):  # the true wall (10 m), one behind it (12 m), one in front (7 m)
        lf = _log_free(wall_grid(x_index=x, z_top=8)).requires_grad_()
        r = ray_loss(pred, labels, GRID, views, cfg, log_free=lf)
        r["render"].backward()
        assert torch.isfinite(r["render"]) and torch.isfinite(lf.grad).all() and lf.grad.abs().sum() > 0
        losses[x] = float(r["render"].detach())
    assert losses[20] < 0.1 < losses[24] < losses[14]  # missing the surface costs; hiding it costs more
    # p_occ at the edges: certainly occupied everywhere (log_free -30) and nowhere stay finite
    for lf in (torch.full((1, *GRID.shape), -30.0, requires_grad=True), torch.zeros(1, *GRID.shape, requires_grad=True)):
        r = ray_loss(pred, labels, GRID, views, cfg, log_free=lf)
        r["render"].backward()
        assert torch.isfinite(r["render"]) and torch.isfinite(lf.grad).all()
    assert "render" not in ray_loss(pred, labels, GRID, views, cfg)  # no occupancy given: no term
    # the loss is -log of render_hits' probability of the true bin (+ 1e-4 at the surface)
    lf = (torch.rand(1, *GRID.shape) * -0.5).requires_grad_()
    r = ray_loss(pred, labels, GRID, views, cfg, log_free=lf)["render"]
    bins = DepthBins(19, 1.0, 20.0, "uniform")
    target = bins.index(first_hits(labels, GRID, views, (6, 8)).depth)
    p = render_hits(lf, GRID, views, (6, 8), bins).gather(2, target[:, :, None])[:, :, 0]
    torch.testing.assert_close(r, -p.log().mean(), rtol=1e-3, atol=1e-3)


def test_occupancy_along_the_rays_marks_the_bins_of_a_thick_box_and_nothing_before_or_after_it():
    from quadtk.core.rays import ray_occupancy

    lab = torch.full((1, *GRID.shape), 17, dtype=torch.long)
    lab[0, 20:28, :, :6] = 15  # a block from x = 10 to 14 m (depth 9.75 to 13.75 from the camera), top at z = 1
    bins = DepthBins(19, 1.0, 20.0, "uniform")  # 1 m bins: bin k covers depth [1 + k, 2 + k)
    views = forward_camera(0.25)
    occ, valid = ray_occupancy(lab, GRID, views, (H, W), bins, step=0.05)
    assert occ.shape == (1, 1, H, W, 19) and valid.shape == occ.shape
    low = H // 2, W // 2  # a ray just below the optical axis: it crosses the block under its top
    c, d = ray_grid(views, (H, W))
    z_at = lambda depth: float(c[0, 0, 2] + depth * d[0, 0, low[0], low[1], 2])  # noqa: E731
    assert z_at(13.75) > -2.0 and z_at(9.75) < 1.0  # inside the grid's height while it crosses the block
    o = occ[0, 0, low[0], low[1]]
    assert (o[:8] == 0).all()  # depths 1-9 m: free
    assert (o[9:12] == 1).all()  # 10-13 m: inside the block
    assert 0 < o[8] < 1 and 0 < o[12] < 1  # the bins holding its faces (9.75, 13.75): partly
    assert (o[13:][valid[0, 0, low[0], low[1], 13:]] == 0).all()  # behind it: free again
    assert occ.min() >= 0 and occ.max() <= 1 and not occ[~valid].any()
    # the same marcher's first hits agree: the first occupied bin is the first hit's bin
    hits = first_hits(lab, GRID, views, (H, W), step=0.05)
    first = torch.where(occ > 0, torch.arange(19), torch.full_like(occ, 99, dtype=torch.long)).amin(-1)
    seen = hits.hit & (hits.depth < 20.0)
    assert seen.any()
    torch.testing.assert_close(first[seen], bins.index(hits.depth)[seen])


def test_occupancy_along_rays_that_leave_the_grid_is_not_scored_there():
    from quadtk.core.rays import ray_occupancy

    lab = torch.full((1, *GRID.shape), 17, dtype=torch.long)
    bins = DepthBins(30, 1.0, 31.0, "uniform")  # the grid ends 19.75 m in front of the camera
    occ, valid = ray_occupancy(lab, GRID, forward_camera(0.25), (H, W), bins)
    centre = valid[0, 0, H // 2, W // 2]
    assert centre[:18].all() and not centre[20:].any()  # inside to x = 20 m, beyond it nothing
    assert not occ.any()


def test_placed_anchors_surface_targets_on_a_wall_at_a_known_depth():
    """``anchors.placed_pull``'s targets: each placed anchor's ray meets the wall's face (x = 10 m)
    with the wall's class; the loss is zero at the targets, and its gradient pulls a displaced anchor
    toward its target."""
    from quadtk.model.rays import PlacedRays, surface_loss, surface_targets

    lab = wall_grid(x_index=20, label=15, z_top=6)  # face at x = 10 m, top at z = 1 m
    views = forward_camera(0.25)
    hw = (6, 8)
    index = torch.tensor([[0, 9, 20, 27, 40, 47]])  # six of the 48 rays, some above the wall's top
    points, cls, hit = surface_targets(lab, GRID, views, PlacedRays(hw, index))
    hits = first_hits(lab, GRID, views, hw)
    assert torch.equal(hit[0], hits.hit.reshape(-1)[index[0]]) and hit.any() and not hit.all()
    assert (points[hit][:, 0] - 10.0).abs().max() <= 0.25 + 1e-4  # on the face, within the march's step
    assert (cls[hit] == 15).all()
    c, d = ray_grid(views, hw)
    on_ray = (c[0, 0] + (points[0] - c[0, 0])[:, :1] * d[0, 0].reshape(-1, 3)[index[0]])  # depth along x = 1 per unit
    torch.testing.assert_close(points[0][hit[0]], on_ray[hit[0]])
    sem = torch.nn.functional.one_hot(cls, 17).float()
    at = surface_loss(points.clone(), sem, (points, cls, hit), hit)
    assert float(at) == pytest.approx(0.0, abs=1e-5)
    means = (points + torch.tensor([2.0, -0.5, 0.3])).requires_grad_(True)
    surface_loss(means, sem, (points, cls, hit), hit).backward()
    g = means.grad[hit]
    assert (g[:, 0] > 0).all() and (g[:, 1] < 0).all() and (g[:, 2] > 0).all()  # descent moves it back
    assert (means.grad[~hit] == 0).all()  # rays that hit nothing pull nothing
    none = surface_loss(means, sem, (points, cls, hit), torch.zeros_like(hit))
    assert float(none.detach()) == 0.0
