"""Pruning-and-splitting on hand-made primitives: P kept, the named ones pruned, splits along the
longest axis; and the anchors' resampling that reuses the split."""

import math

import pytest
import torch

from quadtk import Superquadrics
from quadtk.core import quat_to_matrix, superquadric_volume
from quadtk.model.anchors import resample
from quadtk.model.prune_split import plan_prune_split, prune_and_split


def _scene():
    # volumes grow with the index; primitive 4 is long along its local y, rotated 90 degrees about z
    scales = torch.tensor([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [1.0, 4.0, 1.0], [2.0, 2.0, 2.0]])
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 4 + [[c, 0, 0, s]] + [[1.0, 0, 0, 0]])
    means = torch.arange(6.0)[:, None] * torch.tensor([10.0, 0.0, 0.0])
    return Superquadrics.create(means, scales, quats=quats, semantics=torch.arange(6) % 17, opacity=0.8)


def test_prune_smallest_split_largest_keeps_p():
    sq = _scene()
    feats = torch.arange(6.0)[None, :, None].repeat(1, 1, 4)
    new, f, (source, side) = prune_and_split(sq, feats, k=2, criterion="volume")
    assert new.num_primitives == 6
    # primitives 0 and 1 (smallest) are gone; 5 (2x2x2 m) and 4 (1x4x1) are split into slots 0 and 1
    assert source[0].tolist() == [5, 4, 2, 3, 4, 5]
    assert side[0].tolist() == [1, 1, 0, 0, -1, -1]
    torch.testing.assert_close(f[0, :, 0], torch.tensor([5.0, 4.0, 2.0, 3.0, 4.0, 5.0]))
    # halves of the rotated long primitive: scale 4 -> 2 along its local y, which points along world -x
    torch.testing.assert_close(new.scales[0, 1], torch.tensor([1.0, 2.0, 1.0]))
    torch.testing.assert_close(new.scales[0, 4], torch.tensor([1.0, 2.0, 1.0]))
    axis_y = quat_to_matrix(sq.quats[0, 4])[:, 1]
    torch.testing.assert_close(new.means[0, 1], sq.means[0, 4] + 2.0 * axis_y)
    torch.testing.assert_close(new.means[0, 4], sq.means[0, 4] - 2.0 * axis_y)
    # untouched primitives keep everything
    for k in ("means", "scales", "quats", "semantics"):
        torch.testing.assert_close(getattr(new, k)[0, 2:4], getattr(sq, k)[0, 2:4])
    # the two halves together span the parent's extent along the split axis
    assert (new.means[0, 1] - new.means[0, 4]).norm() == pytest.approx(4.0)


def test_opacity_volume_criterion_prunes_faded_large_primitives():
    sq = _scene()
    opacity = sq.opacity.clone()
    opacity[0, 3] = 1e-4  # a faded 1 m primitive contributes less than the small ones
    source, side = plan_prune_split(sq.replace(opacity=opacity), 1, "opacity_volume")
    assert side[0, 3] == 1 and source[0, 3] == 5


def test_k_zero_is_identity_and_k_is_capped():
    sq = _scene()
    feats = torch.randn(1, 6, 3)
    new, f, (source, side) = prune_and_split(sq, feats, k=0)
    torch.testing.assert_close(new.means, sq.means)
    assert (side == 0).all()
    _, _, (source, side) = prune_and_split(sq, feats, k=100)
    assert int((side == 1).sum()) == 3 and int((side == -1).sum()) == 3


def test_scenes_are_pruned_independently():
    a, b = _scene(), _scene()
    b = b.replace(scales=b.scales.flip(1))  # reversed volume order in the second scene
    both = Superquadrics.cat([a, b], dim=0)
    source, side = plan_prune_split(both, 2, "volume")
    sa, _ = plan_prune_split(a, 2, "volume")
    sb, _ = plan_prune_split(b, 2, "volume")
    assert torch.equal(source, torch.cat([sa, sb]))


def test_gradients_flow_through_the_gather():
    sq = _scene().map(lambda t: t.clone().requires_grad_(True))
    feats = torch.randn(1, 6, 3, requires_grad=True)
    new, f, _ = prune_and_split(sq, feats, k=2, criterion="volume")
    (new.means.sum() + new.scales.sum() + f.sum()).backward()
    assert sq.means.grad[0, 5].abs().sum() > 0 and sq.means.grad[0, 0].abs().sum() == 0
    assert feats.grad[0, 5].sum() == 6  # the parent's feature feeds both halves


def test_resample_grows_by_splitting_and_shrinks_by_worth():
    sq = _scene()
    more = resample(sq, 9)
    assert more.num_primitives == 9
    vol = lambda s: float(superquadric_volume(s.scales, s.eps1, s.eps2).sum())  # noqa: E731
    assert vol(more) == pytest.approx(vol(sq), rel=1e-5)  # two halves hold their parent's volume
    assert more.scales.max() < sq.scales.max()  # the largest were split (some twice)
    fewer = resample(sq, 2)
    torch.testing.assert_close(fewer.means, sq.means[:, [4, 5]])
