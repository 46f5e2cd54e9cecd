"""Losses (quadtk.losses): the batched Lovász against the reference, and what the losses prefer."""

import torch

from quadtk import superquadric_mixture
from quadtk.losses import fit_loss, head_loss, lovasz_softmax, lovasz_softmax_batched

from .known_scene import GRID, known_scene


def test_batched_lovasz_matches_reference():
    gen = torch.Generator().manual_seed(0)
    p = torch.softmax(torch.randn(400, 5, generator=gen, dtype=torch.float64) * 2, -1).requires_grad_(True)
    t = torch.randint(0, 5, (400,), generator=gen)
    for skip in (0.0, 0.05):
        a = lovasz_softmax(p, t, classes=[0, 1, 3], skip_below=skip)
        b = lovasz_softmax_batched(p.T, t, [0, 1, 3], skip_below=skip)
        torch.testing.assert_close(a, b)
        ga, gb = torch.autograd.grad(a, p)[0], torch.autograd.grad(b, p)[0]
        torch.testing.assert_close(ga, gb)


def test_losses_prefer_the_truth():
    sq, labels = known_scene()
    good = superquadric_mixture(sq, GRID)
    bad = superquadric_mixture(sq.replace(means=sq.means + 0.7), GRID)
    target = labels.long()[None]
    for loss in (fit_loss, head_loss):
        assert loss(good, target) < loss(bad, target)
    # false positives alone (everything inflated, nothing missed) still cost the fit loss
    fat = superquadric_mixture(sq.replace(scales=sq.scales * 1.6), GRID)
    assert fit_loss(fat, target) > 1.5 * fit_loss(good, target)
