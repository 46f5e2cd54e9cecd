"""The centres' Chamfer term: its points, its value on hand-made grids, its pull, its edges."""

import math

import pytest
import torch

from quadtk import GridSpec
from quadtk.core.classes import EMPTY, NOISE
from quadtk.losses import centre_chamfer, chamfer_points

G = GridSpec((0.0, 0.0, 0.0), 0.5, (8, 8, 4))


def labels(*cells):
    lab = torch.full((1, *G.shape), EMPTY, dtype=torch.long)
    for (i, j, k), c in cells:
        lab[0, i, j, k] = c
    return lab


def test_points_are_the_occupied_voxel_centres_class_balanced_without_noise():
    lab = labels(((2, 3, 1), 4), ((6, 6, 2), 15), ((0, 0, 0), NOISE))
    pts = chamfer_points(lab[0], G)
    torch.testing.assert_close(pts, torch.tensor([[1.25, 1.75, 0.75], [3.25, 3.25, 1.25]]))
    big = torch.full(G.shape, EMPTY, dtype=torch.long)
    big[:, :, 0] = 11  # 64 road voxels
    big[1, 1, 1] = 4  # one car voxel
    pts = chamfer_points(big, G, points=8)
    assert pts.shape == (5, 3)  # quota 4 per class: 4 of the road, the one car voxel
    assert (pts[:, 2] == 0.25).sum() == 4 and ((pts - torch.tensor([0.75, 0.75, 0.75])).abs().sum(-1) == 0).sum() == 1
    mask = torch.zeros(G.shape, dtype=torch.bool)
    assert chamfer_points(big, G, mask).shape == (0, 3)  # nothing in the mask: no point


def test_the_value_is_the_two_mean_nearest_distances():
    lab = labels(((2, 3, 1), 4), ((6, 6, 2), 15))
    means = torch.tensor([[[1.25, 1.75, 0.75], [3.0, 3.0, 1.0]]], requires_grad=True)
    loss = centre_chamfer(means, lab, G)
    d = math.sqrt(3 * 0.25 ** 2 + 1e-4)
    near = math.sqrt(1e-4)
    assert abs(float(loss.detach()) - ((near + d) / 2 + (near + d) / 2)) < 1e-5
    loss.backward()
    assert torch.isfinite(means.grad).all()
    assert means.grad[0, 0].abs().max() < 1e-6  # a centre on a voxel centre: no pull
    assert (means.grad[0, 1] < 0).all()  # the other is drawn toward (3.25, 3.25, 1.25)


def test_it_draws_centres_to_structure_no_primitive_covers():
    lab = labels(*[((i, j, 1), 15) for i in (5, 6) for j in (5, 6)])  # a small block near (3, 3, 0.75)
    means = torch.tensor([[[0.5, 0.5, 1.5], [1.0, 3.5, 0.5]]], requires_grad=True)
    opt = torch.optim.Adam([means], lr=0.05)
    start = float(centre_chamfer(means, lab, G).detach())
    for _ in range(200):
        opt.zero_grad()
        centre_chamfer(means, lab, G).backward()
        opt.step()
    assert float(centre_chamfer(means, lab, G).detach()) < 0.25 * start
    assert ((means[0, :, :2] - 3.0).abs() < 0.6).all()  # both centres now sit on the block


def test_edges_empty_scene_batch_and_settings():
    means = torch.zeros(2, 3, 3, requires_grad=True)
    lab = torch.cat([labels(), labels(((1, 1, 1), 4))])
    loss = centre_chamfer(means, lab, G)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(means.grad).all()
    assert (means.grad[0] == 0).all()  # the empty scene adds nothing
    one = centre_chamfer(means[1:].detach(), lab[1:], G)
    assert abs(float(loss.detach()) - float(one) / 2) < 1e-6  # the mean over the scenes
    from quadtk.model import from_overrides

    for bad, match in (({"chamfer": -1.0}, "head.chamfer must be a finite number >= 0"), ({"chamfer_points": 0}, "chamfer_points")):
        with pytest.raises(ValueError, match=match):
            from_overrides({"head": bad})


def test_the_network_loss_adds_the_weighted_term_per_supervised_block():
    from quadtk.model import QuadricFormer
    from tests.test_model_quadricformer import GRID, micro, random_labels, rig_inputs

    images, l2i = rig_inputs(2)
    labels = random_labels(2)
    got = {}
    for w in (0.0, 2.0):
        torch.manual_seed(0)
        model = QuadricFormer(micro(head={"chamfer": w, "supervise_last": 2}))
        out = model(images, l2i)
        got[w] = model.loss(out, labels)
    assert got[0.0]["chamfer"] is None
    per_block = [centre_chamfer(sq.means, labels, GRID) for sq in model.supervised(out)]
    want = got[0.0]["loss"] + 2.0 * sum(per_block)
    torch.testing.assert_close(got[2.0]["loss"], want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got[2.0]["chamfer"], per_block[-1].detach())
