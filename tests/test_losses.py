"""Losses (quadtk.losses): the batched Lovász against the reference, and what the losses prefer."""

import torch

from quadtk import superquadric_mixture
from quadtk.core.classes import EMPTY, NUM_CLASSES
from quadtk.losses import PROB_EPS, LossTarget, fit_loss, head_loss, lovasz_softmax, lovasz_softmax_batched, sharpen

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


def dense_fit_loss(out, target, mask=None, weights=None, active_above=1e-3, skip_below=1e-2, sharpness=1.0):
    """fit_loss written plainly on the (C+1, M) probabilities of the active voxels (the
    specification the gathering implementation must equal)."""
    t = target.reshape(-1).long()
    valid = t != 0
    if mask is not None:
        valid = valid & mask.reshape(-1)
    occ, log_free = out.occupancy.reshape(-1), out.log_free.reshape(-1)
    w = torch.ones(NUM_CLASSES, dtype=occ.dtype) if weights is None else weights
    # empty voxels are gathered from the occupancy whose sharpened value, from k = 2 on, is the
    # one active_above has at k = 2
    a = active_above if sharpness < 2 else 1 / (1 + (1 / active_above - 1) ** (2 / sharpness))
    active = valid & ((t != EMPTY) | (occ >= a))
    idx = torch.nonzero(active).reshape(-1)
    if sharpness < 2.0:
        z = torch.log(occ.clamp_min(1e-12)) - log_free
        rest = torch.nn.functional.softplus(sharpness * z) if sharpness != 1.0 else -log_free
        rest_nll = rest[valid & ~active].sum()
    else:
        rest_nll = 0.0
    pa = sharpen(out.probs_at(idx), occ[idx], log_free[idx], sharpness)
    ta = t[idx]
    pick = pa.gather(0, ta[None])[0]
    n_rest = int(valid.sum()) - idx.numel()
    num = (w[ta] * -torch.log(pick.clamp(PROB_EPS, 1 - PROB_EPS))).sum() + w[EMPTY] * rest_nll
    nll = num / (w[ta].sum() + w[EMPTY] * n_rest)
    classes = torch.unique(ta).tolist()
    if EMPTY not in classes and n_rest:
        classes.append(EMPTY)
    losses = []
    for c in classes:  # the Lovász extension per class, items below skip_below left out
        fg = (ta == c).to(pa.dtype)
        err = (fg - pa[c]).abs()
        total = fg.sum() + (n_rest if c == EMPTY else 0)
        sel = err.detach() >= skip_below
        if not sel.any():
            continue
        e, order = torch.sort(err[sel], descending=True, stable=True)
        fs = fg[sel][order]
        inter, union = total - fs.cumsum(0), total + (1 - fs).cumsum(0)
        jac = 1 - inter / union
        jac = torch.cat([jac[:1], jac[1:] - jac[:-1]])
        losses.append(torch.dot(e, jac))
    return nll + (torch.stack(losses).mean() if losses else 0.0)


def test_fit_loss_equals_its_plain_definition():
    """On the listed-voxel, the dense and the compact (touched voxels only) forms of the output."""
    from quadtk.ops import MixtureOutput

    sq, labels = known_scene()
    sq = sq.replace(means=sq.means + 0.2, scales=sq.scales * 1.1).to(torch.float64)
    target = labels.long()[None]
    mask = torch.ones_like(target, dtype=torch.bool)
    mask[..., :2] = False
    weights = torch.linspace(0.5, 2.0, NUM_CLASSES, dtype=torch.float64)
    leaves = {k: getattr(sq, k).detach().clone().requires_grad_(True) for k in ("means", "scales", "semantics", "opacity")}
    for k_sharp, m, w in ((1.0, None, None), (1.5, mask, weights), (4.0, None, weights)):
        out = superquadric_mixture(sq.replace(**leaves), GRID)
        dense = MixtureOutput(out.occupancy, out.probs, out.log_free, out.weight)
        a = fit_loss(out, target, m, weights=w, sharpness=k_sharp)
        b = dense_fit_loss(out, target, m, weights=w, sharpness=k_sharp)
        c = fit_loss(dense, target, m, weights=w, sharpness=k_sharp)  # the dense form of the output
        comp = superquadric_mixture(sq.replace(**leaves), GRID, compact=True)  # the touched voxels only
        d = fit_loss(comp, target, m, weights=w, sharpness=k_sharp)
        torch.testing.assert_close(a, b)
        torch.testing.assert_close(c, b)
        torch.testing.assert_close(d, b)
        gd = torch.autograd.grad(d, list(leaves.values()), retain_graph=True)
        prepared = LossTarget.of(target, m)  # what a fit passes, made once
        torch.testing.assert_close(fit_loss(out, prepared, weights=w, sharpness=k_sharp), a, rtol=0, atol=0)
        ga = torch.autograd.grad(a, list(leaves.values()), retain_graph=True)
        gb = torch.autograd.grad(b, list(leaves.values()), retain_graph=True)
        for x, y, z in zip(ga, gb, gd):
            assert x.abs().max() > 0
            torch.testing.assert_close(x, y)
            torch.testing.assert_close(z, y)
    # both kinds of active voxel were there: touched ones and occupied ones no primitive reaches
    touched = comp.touched()[0]
    occupied = torch.nonzero((target.reshape(-1) != EMPTY) & (target.reshape(-1) != 0)).reshape(-1)
    assert 0 < int(torch.isin(occupied, touched).sum()) < occupied.numel()


def test_float32_items_sort_like_the_float64_ones():
    """One integer sort (float32) and two stable sorts (float64) give the same order: by class,
    then by descending error, equal errors in item order."""
    from quadtk.losses import _class_then_error_order

    gen = torch.Generator().manual_seed(0)
    e = torch.randint(0, 50, (2000,), generator=gen).float() / 49  # many ties, 0 and 1 included
    kk = torch.randint(0, 6, (2000,), generator=gen)
    a = _class_then_error_order(e, kk)
    b = _class_then_error_order(e.double(), kk)
    assert torch.equal(a, b)
    assert torch.all(kk[a][1:] >= kk[a][:-1])
    same = kk[a][1:] == kk[a][:-1]
    assert torch.all(e[a][1:][same] <= e[a][:-1][same])
    tie = same & (e[a][1:] == e[a][:-1])
    assert torch.all(a[1:][tie] > a[:-1][tie])


def test_a_prepared_target_holds_its_mask():
    import pytest

    sq, labels = known_scene()
    out = superquadric_mixture(sq, GRID)
    target = labels.long()[None]
    mask = torch.rand(target.shape, generator=torch.Generator().manual_seed(0)) < 0.5
    prepared = LossTarget.of(target, mask)
    assert prepared.n_valid == int((mask & (target != 0)).sum())
    torch.testing.assert_close(head_loss(out, prepared), head_loss(out, target, mask))
    with pytest.raises(ValueError, match="already holds its mask"):
        fit_loss(out, prepared, mask)
