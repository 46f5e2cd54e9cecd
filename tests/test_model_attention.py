"""Deformable cross-attention: key points, projection, masking of invalid points, sampling."""

import torch

from quadtk import Superquadrics
from quadtk.core.views import Views
from quadtk.model.attention import DeformableCrossAttention, fixed_key_points, key_points_world, project
from quadtk.model.config import AttentionConfig

H, W = 40, 80


def _camera(f=50.0):
    """lidar2img of a camera at the origin looking along +x (image u to the right = world -y)."""
    K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    R = torch.tensor([[0, -1.0, 0, 0], [0, 0, -1.0, 0], [1.0, 0, 0, 0], [0, 0, 0, 1]])  # lidar -> camera axes
    return K @ R


def _views(*cams) -> Views:
    """One scene seen by ``cams`` (lidar2img each) in ``(H, W)`` images."""
    return Views(torch.stack(cams)[None], (H, W))


def test_fixed_key_points_follow_scale_and_rotation():
    c, s = 2 ** -0.5, 2 ** -0.5
    sq = Superquadrics.create([[1.0, 2.0, 3.0]], [[2.0, 1.0, 0.5]], quats=[[c, 0, 0, s]])  # 90 deg about z
    pts = key_points_world(sq, fixed_key_points(0.5))[0, 0]
    torch.testing.assert_close(pts[0], torch.tensor([1.0, 2.0, 3.0]))
    torch.testing.assert_close(pts[1], torch.tensor([1.0, 3.0, 3.0]), atol=1e-6, rtol=0)  # +x local -> +y world, 0.5*2 m
    torch.testing.assert_close(pts[5], torch.tensor([1.0, 2.0, 3.25]), atol=1e-6, rtol=0)


def test_projection_of_a_known_point_and_invalid_ones():
    pts = torch.tensor([[[[10.0, 0.0, 0.0], [10.0, -2.0, 1.0], [-10.0, 0.0, 0.0], [10.0, 30.0, 0.0]]]])
    uv, valid = project(pts, _views(_camera()))
    torch.testing.assert_close(uv[0, 0, 0, 0], torch.tensor([0.5, 0.5]))
    torch.testing.assert_close(uv[0, 0, 0, 1] * torch.tensor([W, H]), torch.tensor([W / 2 + 10.0, H / 2 - 5.0]))
    assert valid[0, 0, 0].tolist() == [True, True, False, False]  # behind the camera; outside the image


def _attention(camera_embed=True):
    torch.manual_seed(0)
    cfg = AttentionConfig(groups=2, learned_points=0, camera_embed=camera_embed)
    att = DeformableCrossAttention(8, levels=1, cams=2, cfg=cfg)
    torch.nn.init.normal_(att.weights.weight)  # non-uniform weights
    return att


def test_invalid_points_get_zero_weight_and_unseen_primitives_zero_output():
    att = _attention()
    views = _views(_camera(), _camera())  # two identical cameras
    sq = Superquadrics.create([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]], [[1.0, 20.0, 1.0], [1.0, 1.0, 1.0]])
    feat, embed = torch.randn(1, 2, 8), torch.randn(1, 2, 8)
    pts = att.key_points(sq, feat)
    _, valid = project(pts, views)
    w = att.attention_weights(feat, embed, views, valid)  # (B, P, N, L, K, G)
    v = valid.permute(0, 2, 1, 3)[:, :, :, None, :, None].expand_as(w)
    assert (w[~v] == 0).all() and (w[v] > 0).all()
    torch.testing.assert_close(w[0, 0].sum(dim=(0, 1, 2)), torch.ones(2))  # softmax over cams x levels x points
    assert not valid[0, :, 0].all()  # the long primitive pokes out of the image: some points invalid
    assert (w[0, 1] == 0).all()  # the primitive behind the cameras
    maps = [torch.randn(1, 2, 8, 10, 20)]
    out = att(sq, feat, embed, maps, views)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[0, 1], att.output.bias)  # nothing sampled: only the projection's bias


def test_a_point_at_a_known_pixel_samples_the_feature_there():
    att = DeformableCrossAttention(4, levels=1, cams=1, cfg=AttentionConfig(groups=1, learned_points=0, fixed_scale=0.0))
    with torch.no_grad():
        att.output.weight.copy_(torch.eye(4))
        att.output.bias.zero_()
    fmap = torch.zeros(1, 1, 4, H, W)
    u, v = 50, 12  # the point (10, -2, 1) m projects to pixel centre (50, 15) -> rows/cols below
    sq = Superquadrics.create([[10.0, -2.0 - 0.5 * 10 / 50, 1.0 + 2.5 * 10 / 50]], [[1.0, 1.0, 1.0]])
    uv, valid = project(sq.means[:, :, None], _views(_camera()))
    col, row = int(uv[0, 0, 0, 0, 0] * W), int(uv[0, 0, 0, 0, 1] * H)
    assert (col, row) == (u, v) and valid.all()
    fmap[0, 0, :, row, col] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    out = att(sq, torch.zeros(1, 1, 4), torch.zeros(1, 1, 4), [fmap], _views(_camera()))
    torch.testing.assert_close(out[0, 0], torch.tensor([1.0, 2.0, 3.0, 4.0]), atol=1e-5, rtol=0)


def _dense_reference(att, sq, feat, embed, maps, views):
    """The attention sampled the plain way: every point in every camera's map, weighted sum."""
    import torch.nn.functional as F

    B, P, D = feat.shape
    N, G = views.cams, att.groups
    pts = att.key_points(sq, feat)
    uv, valid = project(pts, views)
    w = att.attention_weights(feat, embed, views, valid)
    grid = (uv * 2.0 - 1.0).reshape(B * N, P, -1, 2)
    out = feat.new_zeros(B, P, G, D // G)
    for level, fmap in enumerate(maps):
        s = F.grid_sample(fmap.flatten(0, 1), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        out = out + torch.einsum("bngcpk,bpnkg->bpgc", s.reshape(B, N, G, D // G, P, -1), w[:, :, :, level])
    return att.output(out.reshape(B, P, D))


def test_sampling_only_the_seen_points_matches_sampling_every_camera():
    """Two scenes, three cameras (two overlapping), two levels: the stacked sampling of the valid
    points gives the dense computation's output and gradients, edges of the maps included."""
    torch.manual_seed(1)
    att = DeformableCrossAttention(8, levels=2, cams=3, cfg=AttentionConfig(groups=2, learned_points=3))
    torch.nn.init.normal_(att.weights.weight, std=0.5)
    turn = torch.tensor([[0, 1.0, 0, 0], [-1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1]])  # 90 deg about z
    cams = torch.stack([_camera(), _camera(30.0), _camera() @ turn])
    views = Views(torch.stack([cams, cams.flip(0)]), (H, W))
    means = torch.cat([torch.rand(2, 30, 1) * 30 - 5, torch.rand(2, 30, 2) * 24 - 12], -1)  # some behind, some off-image
    means.requires_grad_()
    sq = Superquadrics.create(means, torch.rand(2, 30, 3) * 2 + 0.2)
    feat = torch.randn(2, 30, 8, requires_grad=True)
    embed = torch.randn(2, 30, 8)
    maps = [torch.randn(2, 3, 8, 10, 20, requires_grad=True), torch.randn(2, 3, 8, 5, 10, requires_grad=True)]
    _, valid = project(att.key_points(sq, feat), views)
    assert 0 < valid.float().mean() < 0.6 and valid.any(1).float().mean() < 1  # seen by some cameras, not all
    got, ref = att(sq, feat, embed, maps, views), _dense_reference(att, sq, feat, embed, maps, views)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(got)
    inputs = [feat, means, *maps, att.weights.weight, att.learned.weight]
    grads = torch.autograd.grad((got * g).sum(), inputs)
    grads_ref = torch.autograd.grad((ref * g).sum(), inputs)
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
