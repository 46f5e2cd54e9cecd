"""Local support: the oriented bound loses nothing, and the cut's error obeys its stated bound."""

import math

import torch

from quadtk import GridSpec, superquadric_mixture
from quadtk.core.random import random_superquadrics
from quadtk.core.superquadrics import world_to_local
from quadtk.ops import reference
from quadtk.ops.support import bin_tiles, cutoff_level, plan_support

GRID = GridSpec((-3.0, -3.0, -1.5), 0.25, (24, 24, 12))


def scene(P=16, seed=0):
    return random_superquadrics(P, GRID, seed=seed, dtype=torch.float64, scale_range=(0.2, 1.2),
                                eps_range=(0.1, 2.0))


def pair_values(sq, threshold):
    """q_cut for every primitive and voxel, ``(P, N)``, with no support at all."""
    c = GRID.centers(dtype=torch.float64).reshape(-1, 3)
    R = world_to_local(sq.quats)[0]
    P, N = sq.num_primitives, c.shape[0]
    d = (c[None] - sq.means[0][:, None]).reshape(-1, 3)
    rep = lambda t: t[0].repeat_interleave(N, 0)  # noqa: E731
    q = reference.pair_occupancy(d, R.repeat_interleave(N, 0), rep(sq.scales.log()), rep(sq.eps1),
                                 rep(sq.eps2), threshold)
    return q.reshape(P, N)


def test_cutoff_level():
    assert cutoff_level(0.0) == float("inf")
    assert abs(cutoff_level(0.01) - 2 * math.log(100.0)) < 1e-12
    # q = exp(-F/2) is the threshold itself
    assert abs(math.exp(-cutoff_level(0.05) / 2) - 0.05) < 1e-12


def test_support_contains_every_contributing_voxel():
    sq = scene()
    R = world_to_local(sq.quats)
    plan = plan_support(sq.means, R, sq.scales, sq.eps1, GRID, 0.01)
    q = pair_values(sq, 0.01)
    X, Y, Z = GRID.shape
    idx = torch.arange(GRID.num_voxels)
    ix, iy, iz = idx // (Y * Z), idx // Z % Y, idx % Z
    r = plan.ranges[0].long()
    inside_hull = (
        (ix >= r[:, 0:1]) & (ix <= r[:, 1:2]) & (iy >= r[:, 2:3]) & (iy <= r[:, 3:4])
        & (iz >= r[:, 4:5]) & (iz <= r[:, 5:6])
    )
    assert (q > 0).any()
    assert not ((q > 0) & ~inside_hull).any(), "a contributing voxel lies outside its primitive's hull"
    # the tiles list every primitive wherever it contributes
    tiles, start, prims = bin_tiles(plan, (4, 4, 4))
    TY, TZ = tiles[1], tiles[2]
    tile_of_voxel = ((ix // 4) * TY + iy // 4) * TZ + iz // 4
    listed = torch.zeros(sq.num_primitives, tiles[0] * TY * TZ, dtype=torch.bool)
    for t in range(listed.shape[1]):
        listed[prims[start[t] : start[t + 1]].long(), t] = True
    assert not ((q > 0) & ~listed[:, tile_of_voxel]).any(), "a contributing voxel's tile misses its primitive"
    # the bound is doing work: some hulls are much smaller than the grid
    assert plan.candidate_voxels.min() < 0.1 * GRID.num_voxels


def test_truncated_equals_dense_evaluation(backend):
    sq = scene(seed=1)
    support = superquadric_mixture(sq, GRID, backend=backend)
    dense = superquadric_mixture(sq, GRID, backend="torch", dense=True)
    torch.testing.assert_close(support.probs, dense.probs, atol=1e-12, rtol=1e-10)


def test_cut_error_is_within_the_stated_bound(backend):
    """|p_occ(tau) - p_occ(0)| <= sum_i min(q_i, tau) at every voxel (quadtk.ops.support)."""
    sq = scene(seed=2)
    for tau in (0.001, 0.01, 0.05):
        cut = superquadric_mixture(sq, GRID, threshold=tau, backend=backend).occupancy.reshape(-1)
        full = superquadric_mixture(sq, GRID, threshold=0.0, backend="torch", dense=True).occupancy.reshape(-1)
        bound = pair_values(sq, 0.0).clamp(max=tau).sum(0)
        err = (cut - full).abs()
        assert err.max() > 0, "the cut should change something"
        assert (err <= bound + 1e-12).all(), f"tau={tau}: error {err.max():.3g} exceeds bound"


def test_backward_work_items_tile_every_hull_once():
    from quadtk.ops.taichi_backend import work_items

    sq = random_superquadrics(12, GRID, seed=3, batch_size=2, dtype=torch.float64, scale_range=(0.1, 3.0))
    plan = plan_support(sq.means, world_to_local(sq.quats), sq.scales, sq.eps1, GRID, 0.01)
    for target in (1, 37, 2048):
        items = work_items(plan.ranges, target).long()
        assert items.shape[1] == 6
        owner = items[:, 0] * 12 + items[:, 1]
        assert (owner[1:] >= owner[:-1]).all()  # ordered by (b, p)
        x0, x1, y0, y1 = items[:, 2:].unbind(-1)
        r = plan.ranges.long()[items[:, 0], items[:, 1]]
        assert (x0 >= r[:, 0]).all() and (x1 <= r[:, 1]).all() and (y0 >= r[:, 2]).all() and (y1 <= r[:, 3]).all()
        # the items of a primitive cover its hull's columns exactly once
        covered = torch.zeros(24, GRID.shape[0], GRID.shape[1], dtype=torch.long)
        for o, a, b, c, d in zip(owner.tolist(), x0.tolist(), x1.tolist(), y0.tolist(), y1.tolist()):
            covered[o, a:b + 1, c:d + 1] += 1
        hull = torch.zeros_like(covered)
        for o, rr in enumerate(plan.ranges.long().reshape(-1, 6).tolist()):
            if rr[4] <= rr[5]:
                hull[o, rr[0]:rr[1] + 1, rr[2]:rr[3] + 1] = 1
        assert torch.equal(covered, hull)
        # items hold about `target` hull voxels (at least one full column)
        nz = r[:, 5] - r[:, 4] + 1
        assert ((x1 - x0 + 1) * (y1 - y0 + 1) * nz <= torch.clamp(nz, min=target)).all()
