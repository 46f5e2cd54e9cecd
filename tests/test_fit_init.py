"""The initialisation (quadtk.fit.init): budgets, objects, thin parts and their planes."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from quadtk import GridSpec
from quadtk.fit import initialize
from quadtk.fit.init import allocate

from .known_scene import GRID, known_scene


def test_allocation():
    counts = torch.tensor([0, 500, 3, 0, 10000, 1])
    a = allocate(counts, 40)
    assert int(a.sum()) == 40 and (a[counts > 0] >= 1).all() and (a[counts == 0] == 0).all()
    assert a[4] > a[1] > a[2]
    assert int(allocate(counts, 2).sum()) == 2
    assert (allocate(torch.tensor([0, 2, 1]), 10) <= torch.tensor([0, 2, 1])).all()
    # minimums (objects per class) are honoured when they fit in half the budget ...
    counts = torch.tensor([10000, 13, 76])
    a = allocate(counts, 100, minimum=torch.tensor([1, 13, 16]))
    assert int(a.sum()) == 100 and a[1] == 13 and a[2] >= 16
    assert allocate(counts, 100)[1] < 13  # (the count rule alone gives the 13 cones fewer)
    # ... and otherwise served round-robin, largest class first, within half of it
    a = allocate(counts, 20, minimum=torch.tensor([1, 13, 16]))
    assert int(a.sum()) == 20 and (a >= 1).all() and a[1] + a[2] <= 10 + 2


def test_initialisation_gives_every_object_a_primitive():
    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (24, 24, 4))
    labels = torch.full(grid.shape, 17, dtype=torch.uint8)
    labels[:, :, 0] = 11  # road
    cones = [(2, 3), (5, 18), (9, 9), (14, 2), (20, 20), (17, 11), (3, 12)]
    for x, y in cones:
        labels[x, y, 1] = 8  # one-voxel traffic cones
    init = initialize(labels, grid, 16, seed=0)  # half of it covers the 1 + 7 objects
    cls = init.semantics[0].argmax(-1)
    assert int((cls == 8).sum()) == len(cones)
    # one primitive on each cone
    centres = init.means[0, cls == 8]
    cone_xyz = grid.centers()[tuple(torch.tensor(cones).T)][:, 1]
    assert torch.cdist(cone_xyz, centres).min(1).values.max() < 0.01


def test_initialisation_covers_every_class():
    _, labels = known_scene()
    init = initialize(labels, GRID, 12, seed=0)
    assert init.num_primitives == 12
    assert set(init.semantics[0].argmax(-1).tolist()) == {4, 10, 15, 16}
    init.validate()


def test_thin_parts_of_an_object_get_their_own_primitive():
    from quadtk.fit.init import THIN_PART_VOXELS, voxel_objects

    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (32, 24, 12))
    labels = torch.full(grid.shape, 17, dtype=torch.uint8)
    labels[2:14, 2:14, 1:9] = 15  # a block, 12 x 12 x 8
    labels[14:30, 7:9, 4:6] = 15  # a 2 x 2 bar sticking out of it, 16 long (64 voxels)
    labels[20:23, 20:23, 0:2] = 15  # a separate small piece
    objects, is_thin = voxel_objects(labels == 15)
    assert int(objects.max()) + 1 == 3 and is_thin.tolist().count(True) == 1
    idx = torch.nonzero(labels == 15)
    bar = (idx[:, 0] >= 14) & (idx[:, 1] < 10)
    assert objects[bar].unique().numel() == 1 and not (objects[~bar] == objects[bar][0]).any()
    assert is_thin[objects[bar][0]]
    assert int(bar.sum()) >= THIN_PART_VOXELS
    # the bar gets a primitive of its own even though k-means over the block would not spend one
    # (with 4 primitives, k-means over the whole block + bar gives the bar none)
    init = initialize(labels, grid, 4, seed=0)
    x, y = init.means[0, :, 0], init.means[0, :, 1]
    on_bar = (x > 7.0) & (x < 15.0) & (y > 3.5) & (y < 4.5)  # centred on the bar (x 7..15 m, y 3.5..4.5 m)
    thin = init.scales[0].sort(-1).values[:, :2].max(-1).values < 1.0  # and as thin as it (1 m)
    assert (on_bar & thin).any()


def test_hollow_shell_is_a_thin_object_covered_by_slabs():
    """A building as LiDAR ground truth has it (one-voxel facades and a roof, empty inside) is
    thin through and through: it is a thin object, and its primitives start as slabs on its
    faces, not as one blob over the empty inside. A solid block of the same size is not thin."""
    from quadtk.fit.init import split_pieces, voxel_objects

    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (24, 20, 10))
    labels = torch.full(grid.shape, 17, dtype=torch.uint8)
    labels[2:20, 2:16, 0:8] = 15
    solid = labels == 15
    labels[3:19, 3:15, 0:7] = 17  # hollow: facades and a roof, one voxel thick
    objects, is_thin = voxel_objects(labels == 15)
    assert int(objects.max()) + 1 == 1 and is_thin.tolist() == [True]
    assert voxel_objects(solid)[1].tolist() == [False]
    pts = torch.nonzero(labels == 15).double() * 0.5
    faces = split_pieces(pts, 0.5, torch.Generator().manual_seed(0))
    # roof 18 x 14, two facades 18 x 7, two 12 x 7 (corners go to the face found first)
    assert sorted(torch.bincount(faces).tolist(), reverse=True) == [252, 126, 126, 84, 84]
    for P in (3, 5, 9):  # fewer than its faces (the largest get one each), one per face, more
        init = initialize(labels, grid, P, seed=0)
        assert init.num_primitives == P and (init.opacity[0] > 0.5).all()  # all placed, none spare
        thickness = init.scales[0].min(-1).values  # semi-axis across the slab, metres
        assert (thickness < 0.5).all(), (P, thickness)  # every primitive is a slab (under 2 voxels)
    assert (initialize(labels, grid, 3, seed=0).means[0, :, 2] > 3.0).any()  # the roof, at z = 3.75 m


def test_thin_parts_are_cut_into_straight_pieces():
    from quadtk.fit.init import box_fill, pieces

    def centres(mask):
        return torch.nonzero(mask).double() * 0.5

    u = torch.zeros(16, 4, 24, dtype=torch.bool)
    u[0:12, 0:2, 0:2] = u[0:12, 0:2, 22:24] = u[10:12, 0:2, 0:24] = True  # a U of three 2x2 bars
    plate = torch.zeros(16, 4, 24, dtype=torch.bool)
    plate[0:12, 0:2, 0:20] = True
    assert box_fill(centres(plate), 0.5) == pytest.approx(1.0)
    assert box_fill(centres(u), 0.5) < 0.4
    gen = torch.Generator().manual_seed(0)
    assert pieces(centres(plate), 0.5, gen) == 1
    assert 3 <= pieces(centres(u), 0.5, gen) <= 5  # three bars (k-means cuts at the corners)


def _line(a, b) -> torch.Tensor:
    """Voxels of a digital line one voxel thick from voxel ``a`` to voxel ``b`` (the benchmark objects' limbs)."""
    from benchmarks._objects import digital_line

    return torch.from_numpy(digital_line(a, b))


def test_bars_one_voxel_thick_are_straight_pieces_cut_at_their_bends():
    from quadtk.fit.init import THIN_FILL, _bar_pieces, box_fill, is_straight_piece, pieces

    gen = torch.Generator().manual_seed(0)
    line = (_line((0, 0, 0), (30, 17, 9)).double() + 0.5) * 0.5  # diagonal: fills a quarter of any box
    assert box_fill(line, 0.5) < THIN_FILL and is_straight_piece(line, 0.5)
    assert pieces(line, 0.5, gen) == 1
    first, second = _line((0, 0, 0), (20, 12, 6)), _line((20, 12, 6), (34, 4, 16))[1:]
    bent = (torch.cat([first, second]).double() + 0.5) * 0.5  # a leg with its knee
    assert not is_straight_piece(bent, 0.5)
    labels = _bar_pieces(bent, 0.5, 8)
    assert labels is not None and int(labels.max()) == 1
    own = labels[: len(first) - 1]  # every voxel but the knee lies in the segment it belongs to
    assert own.unique().numel() == 1 and (labels[len(first):] != own[0]).all()
    assert pieces(bent, 0.5, gen) == 2
    ring = torch.tensor([[8 + 6 * math.cos(t), 8 + 6 * math.sin(t), 0.0] for t in torch.linspace(0, 6.0, 40).tolist()])
    assert _bar_pieces((torch.floor(ring) + 0.5) * 0.5, 0.5, 2) is None  # a ring is no bar of two pieces


def test_a_leg_one_voxel_thick_is_an_object_of_its_own():
    from quadtk.fit.init import THIN_BAR_VOXELS, voxel_objects

    n = 64
    ijk = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), dim=-1).double() + 0.5
    body = ((ijk - torch.tensor([12.0, 32.0, 32.0])) / torch.tensor([7.0, 6.0, 6.0])).pow(2).sum(-1) <= 1
    occ = body.clone()
    leg = torch.cat([_line((16, 32, 32), (36, 46, 42)), _line((36, 46, 42), (58, 54, 28))[1:]])
    stub = _line((8, 32, 32), (2, 22, 42))  # a short one: under THIN_BAR_VOXELS outside the body
    for v in (leg, stub):
        occ[tuple(v.T)] = True
    fin = torch.zeros_like(occ)
    fin[9:15, 32:34, 37:41] = True  # a fin two voxels thick on top, 40 voxels outside the body: no bar
    occ |= fin
    objects, is_thin = voxel_objects(occ)
    idx = torch.nonzero(occ)
    outside = ~body[tuple(idx.T)]
    on_leg = outside & (idx[:, 0] >= 16)
    on_fin = outside & fin[tuple(idx.T)]
    assert int(on_leg.sum()) >= THIN_BAR_VOXELS and int(on_fin.sum()) >= THIN_BAR_VOXELS
    assert int((outside & ~on_leg & ~on_fin).sum()) < THIN_BAR_VOXELS
    assert int(objects.max()) + 1 == 2 and is_thin.tolist().count(True) == 1
    assert objects[on_leg].unique().numel() == 1 and is_thin[objects[on_leg][0]]
    assert (objects[outside & ~on_leg] == objects[~outside][0]).all()  # the stub and the fin stay with the body


def test_ransac_finds_the_faces_of_a_shell_the_same_way_every_time():
    """The planes of a hollow box (facades and a roof, one voxel thick) are its five faces; the
    seeded sampling gives the same planes on every call (it runs in numpy, on one thread)."""
    from quadtk.fit.init import _planes, ransac_plane

    shell = torch.zeros(12, 10, 6, dtype=torch.bool)
    shell[1:11, 1:9, 0:5] = True
    shell[2:10, 2:8, 0:4] = False
    pts = torch.nonzero(shell).double() * 0.5
    planes = _planes(pts, 0.5, seed=3)
    assert int(planes.max()) + 1 == 5  # the roof and four facades
    assert torch.equal(planes, _planes(pts, 0.5, seed=3))
    rng = np.random.default_rng(0)
    xy = rng.uniform(-5, 5, size=(400, 2))
    noisy = np.c_[xy, 0.3 * xy[:, 0] - 0.1 * xy[:, 1] + 2.0 + rng.normal(0, 0.01, 400)]
    outliers = rng.uniform(-5, 5, size=(100, 3))
    normal, offset, inliers = ransac_plane(np.r_[noisy, outliers], 0.1, rng)
    expect = np.array([0.3, -0.1, -1.0]) / np.linalg.norm([0.3, -0.1, -1.0])
    assert abs(abs(float(normal @ expect)) - 1.0) < 1e-3
    assert set(range(400)) <= set(inliers.tolist()) and len(inliers) < 430


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_components_number_as_a_dbscan_in_point_order(seed):
    """26-connected components, numbered by first point: Open3D's DBSCAN (radius 1.75, one point
    per cluster) gives the same labels on scattered voxels, long thin chains and a full block."""
    o3d = pytest.importorskip("open3d")
    from quadtk.fit.init import components

    g = torch.Generator().manual_seed(seed)
    vol = torch.rand(30, 24, 8, generator=g) < 0.25
    vol[0:30, 5, 3] = True  # a long chain
    vol[3:12, 10:20, 0:4] = True  # a block
    for x in range(20):  # a diagonal chain: only corner neighbours
        vol[x, min(x, 23), x % 8] = True
    pts = torch.nonzero(vol)
    pts = pts[torch.randperm(pts.shape[0], generator=g)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.double().numpy()))
    ref = np.asarray(pc.cluster_dbscan(eps=1.75, min_points=1, print_progress=False))
    assert components(pts).tolist() == ref.tolist()


def test_a_fit_does_not_load_open3d(tmp_path):
    """Open3D is for export and pictures: a fit (initialisation included) runs without it."""
    code = ("import sys, torch; sys.path.insert(0, %r)\n"
            "from quadtk import GridSpec\nfrom quadtk.fit import fit, FitConfig\n"
            "lab = torch.full((16, 16, 8), 17, dtype=torch.uint8); lab[2:6, 2:12, 0:3] = 4; lab[8:14, 1:2, 0:6] = 15\n"
            "lab[8:14, 1:9, 5:6] = 15\n"
            "fit(lab, GridSpec((0.0, 0.0, 0.0), 0.5, (16, 16, 8)), FitConfig(primitives=6, optim={'iters': 2}))\n"
            "print('open3d' in sys.modules)\n") % str(Path(__file__).resolve().parents[1])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_opening_on_the_bounding_box_equals_the_whole_grid():
    from quadtk.fit.init import opening

    gen = torch.Generator().manual_seed(0)
    for shape, lo, hi in (((20, 18, 9), (3, 4, 1), (12, 15, 7)), ((16, 16, 8), (0, 0, 0), (16, 5, 8))):
        mask = torch.zeros(shape, dtype=torch.bool)
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        mask[box] = torch.rand(mask[box].shape, generator=gen) < 0.7  # touches the border in the 2nd case
        mask[lo[0]: lo[0] + 4, lo[1]: lo[1] + 4, lo[2]: lo[2] + 4] = True  # something survives the opening
        x = mask[None, None].float()
        eroded = -torch.nn.functional.max_pool3d(-x, 3, stride=1, padding=1)
        whole = torch.nn.functional.max_pool3d(eroded, 3, stride=1, padding=1)[0, 0] > 0.5
        assert torch.equal(opening(mask), whole) and whole.any()
    assert not opening(torch.zeros(4, 4, 4, dtype=torch.bool)).any()


def test_cluster_primitives_are_each_clusters_principal_box():
    from quadtk.core import ParamRanges
    from quadtk.fit.init import cluster_primitives, kmeans

    gen = torch.Generator().manual_seed(3)
    pts = torch.rand(400, 3, generator=gen, dtype=torch.float64) * torch.tensor([8.0, 3.0, 1.0], dtype=torch.float64)
    assign = kmeans(pts, 6, gen)
    assign[:2] = 7  # a cluster of two points (world axes), cluster 6 empty, some points in no cluster
    assign[2:9] = -1
    ranges = ParamRanges(scale_min=0.01, scale_max=50.0)
    means, scales, rots = cluster_primitives(pts, assign, 0.5, 0.5, ranges)
    level = (2.0 * math.log(2.0)) ** 0.25
    assert means.shape == (7, 3) and scales.shape == (7, 3) and rots.shape == (7, 3, 3)
    for row, j in enumerate([0, 1, 2, 3, 4, 5, 7]):
        sel = pts[assign == j]
        assert torch.allclose(means[row], sel.mean(0), atol=1e-12)
        if sel.shape[0] < 3:
            assert torch.equal(rots[row], torch.eye(3, dtype=torch.float64))
            assert torch.allclose(scales[row], torch.full((3,), 0.25 / level, dtype=torch.float64))
            continue
        evals, evecs = torch.linalg.eigh(torch.cov(sel.T))
        assert torch.allclose(scales[row], (torch.sqrt(3.0 * evals) + 0.25) / level, atol=1e-9)
        # the same axes (up to sign), a proper rotation
        assert torch.allclose((rots[row].T @ evecs).abs(), torch.eye(3, dtype=torch.float64), atol=1e-6)
        assert torch.linalg.det(rots[row]) > 0
    none = cluster_primitives(pts, torch.full((400,), -1), 0.5, 0.5, ranges)
    assert [t.shape[0] for t in none] == [0, 0, 0]


def test_kmeans_is_reproducible_and_stops_when_settled():
    from quadtk.fit.init import kmeans

    gen = torch.Generator().manual_seed(0)
    blobs = torch.cat([torch.randn(300, 3, generator=gen, dtype=torch.float64) * 0.3 + torch.tensor(c, dtype=torch.float64)
                       for c in ([0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 1.0])])
    a = kmeans(blobs, 3, torch.Generator().manual_seed(1))
    b = kmeans(blobs, 3, torch.Generator().manual_seed(1), iters=50)  # settled long before: the same
    assert torch.equal(a, b)
    # the three blobs are the three clusters
    for k in range(3):
        assert torch.unique(a[300 * k: 300 * (k + 1)]).numel() == 1
    assert torch.unique(a).numel() == 3
