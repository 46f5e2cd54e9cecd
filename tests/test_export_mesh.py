"""Meshes of quadtk.export.mesh: topology, volume, iso-level, voxel meshes, and the mesh against the mixture op."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import quadtk
from quadtk.core import CLASS_NAMES, PALETTE, GridSpec, Superquadrics, quat_to_matrix, superquadric_volume, world_to_local
from quadtk.export import mesh as M

o3d = pytest.importorskip("open3d")

EPS_GRID = [0.1, 0.25, 0.5, 1.0, 1.5, 2.0]


def _scene(P=12, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return Superquadrics.create(
        means=torch.rand(P, 3, generator=g) * 20 - 10,
        scales=0.3 + 2 * torch.rand(P, 3, generator=g),
        quats=torch.randn(P, 4, generator=g),
        eps1=0.1 + 1.9 * torch.rand(P, generator=g),
        eps2=0.1 + 1.9 * torch.rand(P, generator=g),
        opacity=0.2 + 0.8 * torch.rand(P, generator=g),
        semantics=torch.arange(P) % 16 + 1,
        dtype=dtype,
    )


def _edge_check(tris: np.ndarray) -> None:
    """Every undirected edge in exactly two triangles, every directed edge once (consistent orientation)."""
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    und = np.sort(directed, axis=1)
    _, counts = np.unique(und, axis=0, return_counts=True)
    assert np.all(counts == 2), f"edges used {set(counts.tolist())} times, expected 2"
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    assert np.all(dcounts == 1), "inconsistent triangle orientation"


@pytest.mark.parametrize("eps1", EPS_GRID)
@pytest.mark.parametrize("eps2", EPS_GRID)
def test_superquadric_mesh_is_closed_manifold(eps1, eps2):
    m = M.superquadric_mesh(scale=(1.0, 2.0, 0.5), eps1=eps1, eps2=eps2)
    n = M.DEFAULT_RESOLUTION
    assert m.num_vertices == n * (n // 2 - 1) + 2
    assert m.num_triangles == 2 * n * (n // 2 - 1)
    _edge_check(m.triangles)
    edges = len(np.unique(np.sort(np.concatenate([m.triangles[:, [0, 1]], m.triangles[:, [1, 2]], m.triangles[:, [2, 0]]]), axis=1), axis=0))
    assert m.num_vertices - edges + m.num_triangles == 2  # Euler characteristic of a sphere
    # no duplicated vertices (single poles, shared seam) and no degenerate triangles
    assert len(np.unique(np.round(m.vertices, 12), axis=0)) == m.num_vertices
    v = m.vertices[m.triangles]
    assert np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).min() > 1e-9
    om = m.to_open3d()
    assert om.is_edge_manifold(allow_boundary_edges=False)
    assert om.is_vertex_manifold()
    # watertight = closed manifold (above) without self-intersections. Open3D's intersection test
    # flags coplanar triangles of one flat face (eps = 2: the faces of an octahedron) that touch
    # within rounding, on some CPUs and not on others; a fold or a crossing is never coplanar
    for a, b in np.asarray(om.get_self_intersecting_triangles()).reshape(-1, 2):
        na, nb = (np.cross(t[1] - t[0], t[2] - t[0]) for t in (m.vertices[m.triangles[a]], m.vertices[m.triangles[b]]))
        assert float(na @ nb) / (np.linalg.norm(na) * np.linalg.norm(nb)) > 1 - 1e-9, (eps1, eps2, a, b)
    assert m.signed_volume() > 0  # outward orientation


def test_resolution_validation_and_counts():
    with pytest.raises(ValueError, match="multiple of 4"):
        M.superquadric_mesh(resolution=30)
    m = M.superquadric_mesh(resolution=8)
    assert (m.num_vertices, m.num_triangles) == (8 * 3 + 2, 2 * 8 * 3)


def test_volume_matches_analytic():
    """At resolution 64 the enclosed volume is within 1 % of V(a, eps) (measured: <= 0.4 %);
    at the default 24x12 within 3 % (inscribed polygons lose volume; a sphere loses 2.8 %)."""
    scale = np.array([1.0, 2.0, 0.5])
    worst64 = worst24 = 0.0
    for e1 in EPS_GRID:
        for e2 in EPS_GRID:
            a = M.iso_semi_axes(scale, e1)
            ref = superquadric_volume(a, e1, e2)
            v64 = M.superquadric_mesh(scale=scale, eps1=e1, eps2=e2, resolution=64).signed_volume()
            v24 = M.superquadric_mesh(scale=scale, eps1=e1, eps2=e2).signed_volume()
            worst64 = max(worst64, abs(v64 / ref - 1))
            worst24 = max(worst24, abs(v24 / ref - 1))
    assert worst64 < 0.01, worst64
    assert worst24 < 0.03, worst24


def test_iso_semi_axes_level():
    s = np.array([1.3, 0.4, 2.0])
    for e1 in (0.1, 1.0, 2.0):
        a = M.iso_semi_axes(s, e1)
        for axis in range(3):
            t = np.zeros(3)
            t[axis] = a[axis]
            f = M.inside_outside(t, s, e1, 0.7)
            assert math.exp(-f / 2) == pytest.approx(0.5, rel=1e-12)


@pytest.mark.parametrize("eps1,eps2", [(0.1, 0.1), (0.1, 2.0), (2.0, 0.1), (1.0, 1.0), (0.4, 1.7), (2.0, 2.0)])
def test_mesh_points_have_half_occupancy(eps1, eps2):
    """Vertices of a rotated, translated primitive have q = exp(-f/2) = 0.5; triangle
    centroids lie just inside (0.5 <= q < 0.65 at resolution 64)."""
    mean, scale = np.array([3.0, -2.0, 1.0]), np.array([1.5, 0.7, 1.1])
    quat = np.array([0.8, 0.3, -0.4, 0.33])
    m = M.superquadric_mesh(mean, scale, quat, eps1, eps2, resolution=64)
    R = quat_to_matrix(torch.tensor(quat, dtype=torch.float64)).numpy()
    local = (m.vertices - mean) @ R  # R^T (x - m)
    q = np.exp(-M.inside_outside(local, scale, eps1, eps2) / 2)
    np.testing.assert_allclose(q, 0.5, atol=1e-9)
    cen = ((m.vertices[m.triangles].mean(axis=1)) - mean) @ R
    qc = np.exp(-M.inside_outside(cen, scale, eps1, eps2) / 2)
    assert qc.min() >= 0.5 - 1e-9 and qc.max() < 0.65


def test_quarter_angles_monotone_and_dense_in_corners():
    phi = M.unit_quarter_angles(np.array([0.1, 1.0, 2.0]), 6)
    assert np.all(np.diff(phi, axis=1) > 0)
    np.testing.assert_allclose(phi[:, [0, -1]], [[0, math.pi / 2]] * 3)
    np.testing.assert_allclose(phi[:, 3], math.pi / 4, atol=1e-9)  # diagonal (corner) always sampled
    np.testing.assert_allclose(phi[1], np.linspace(0, math.pi / 2, 7), atol=2e-3)  # eps = 1: uniform


def test_scene_mesh_colours_filter_and_ids():
    sq = _scene(P=10)
    sq.opacity[0, :3] = 0.01  # dropped by min_opacity
    m = M.scene_mesh(sq, min_opacity=0.05, with_ids=True)
    nv = M.DEFAULT_RESOLUTION * (M.DEFAULT_RESOLUTION // 2 - 1) + 2
    assert m.num_vertices == 7 * nv
    assert sorted(set(m.vertex_attrs["primitive"].tolist())) == list(range(3, 10))
    cls = sq.semantics[0].argmax(-1).numpy()
    for p in range(3, 10):
        sel = m.vertex_attrs["primitive"] == p
        assert np.all(m.vertex_attrs["class_id"][sel] == cls[p])
        np.testing.assert_allclose(m.colors[sel], np.broadcast_to(np.asarray(PALETTE[cls[p]]) / 255.0, (int(sel.sum()), 3)))
    _edge_check(m.triangles)
    prims = M.primitive_meshes(sq, min_opacity=0.05)
    assert [p.index for p in prims] == list(range(3, 10))
    assert prims[0].name == f"prim00003_{CLASS_NAMES[cls[3]]}"
    assert M.scene_mesh(sq, min_opacity=0.0).num_vertices == 10 * nv
    assert M.scene_mesh(sq, min_opacity=2.0).num_vertices == 0


def test_voxel_mesh_faces():
    grid = GridSpec((0.0, 0.0, 0.0), (0.5, 0.5, 0.5), (4, 4, 4))
    lab = np.full(grid.shape, 17, np.uint8)
    lab[1, 1, 1] = 4
    m = M.voxel_mesh(lab, grid)
    assert (m.num_vertices, m.num_triangles) == (24, 12)
    assert m.signed_volume() == pytest.approx(0.125)
    np.testing.assert_allclose(m.colors, np.asarray(PALETTE[4])[None] / 255.0 * np.ones((24, 1)))
    lab[2, 1, 1] = 11  # neighbour of another class: the shared face is hidden
    lab[0, 0, 0] = 0  # noise: skipped unless asked
    m2 = M.voxel_mesh(lab, grid)
    assert m2.num_triangles == 2 * 10 and m2.signed_volume() == pytest.approx(0.25)
    assert M.voxel_mesh(lab, grid, include_noise=True).num_triangles == 2 * 16
    pts, cols = M.voxel_points(lab, grid)
    assert len(pts) == 2 and np.allclose(sorted(pts[:, 0]), [0.75, 1.25])
    # 200 x 200 x 16 scene: ground plane plus 10 % random voxels (its time: benchmarks/bench_export.py)
    big = GridSpec.surroundocc()
    rng = np.random.default_rng(0)
    lab = np.full(big.shape, 17, np.uint8)
    lab[:, :, :2] = 11
    mask = rng.random(big.shape) < 0.1
    lab[mask] = rng.integers(1, 17, int(mask.sum()))
    vm = M.voxel_mesh(lab, big)
    assert vm.num_triangles > 0 and vm.vertices.min(axis=0)[2] >= -5.0 - 1e-9
    assert np.all(vm.vertices.min(axis=0) >= np.asarray(big.origin) - 1e-9)
    assert np.all(vm.vertices.max(axis=0) <= np.asarray(big.upper) + 1e-9)


def test_primitives_to_labels_single_primitive():
    grid = GridSpec((-2.0, -2.0, -2.0), (0.25, 0.25, 0.25), (16, 16, 16))
    sq = Superquadrics.create([[0.0, 0.0, 0.0]], [[1.0, 0.5, 0.5]], semantics=[4])
    lab = M.primitives_to_labels(sq, grid)
    centres = grid.centers().numpy()
    a = M.iso_semi_axes(np.array([1.0, 0.5, 0.5]), 1.0)
    inside = ((centres / a) ** 2).sum(-1) <= 1
    assert np.array_equal(lab == 4, inside) and set(np.unique(lab)) == {4, 17}


# ---------------------------------------------------------------------------------------
# The mesh against the mixture op (not only the closed-form f)
# ---------------------------------------------------------------------------------------

_OP_CASES = [  # (eps1, eps2): box-like, ellipsoid, pointy / pinched
    (0.3, 1.5), (1.0, 1.0), (1.7, 0.4),
]
_OP_MEAN, _OP_SCALE, _OP_QUAT = (0.4, -0.3, 0.2), (1.2, 0.6, 0.8), (0.8, 0.3, -0.4, 0.33)


def _one_primitive(eps1, eps2):
    return Superquadrics.create([_OP_MEAN], [_OP_SCALE], quats=[_OP_QUAT], eps1=[eps1], eps2=[eps2],
                                semantics=[4], dtype=torch.float64)


@pytest.mark.parametrize("eps1,eps2", _OP_CASES)
def test_mesh_vertices_have_half_occupancy_under_the_ops_pair_function(eps1, eps2):
    """``pair_occupancy`` (what both backends of the op evaluate per primitive-voxel pair) is
    0.5 at every mesh vertex: same rotation convention (quats local -> world, the op uses the
    transpose), same iso-level."""
    from quadtk.ops.reference import pair_occupancy

    sq = _one_primitive(eps1, eps2)
    m = M.scene_mesh(sq, resolution=32, min_opacity=0)
    d = torch.from_numpy(m.vertices) - sq.means[0]
    K = len(d)
    rot = world_to_local(sq.quats)[0].expand(K, 3, 3)
    q = pair_occupancy(d, rot, torch.log(sq.scales[0]).expand(K, 3), sq.eps1[0].expand(K), sq.eps2[0].expand(K), 0.0)
    np.testing.assert_allclose(q.numpy(), 0.5, atol=1e-6)
    # a mesh built with the wrong rotation convention (the transpose) would miss the level set
    wrong = M.superquadric_mesh(_OP_MEAN, _OP_SCALE, np.asarray(_OP_QUAT) * [1, -1, -1, -1], eps1, eps2, 32)
    dw = torch.from_numpy(wrong.vertices) - sq.means[0]
    qw = pair_occupancy(dw, rot, torch.log(sq.scales[0]).expand(K, 3), sq.eps1[0].expand(K), sq.eps2[0].expand(K), 0.0)
    assert float((qw - 0.5).abs().max()) > 0.1


@pytest.mark.parametrize("eps1,eps2", _OP_CASES)
def test_mesh_separates_op_occupancy_at_half(backend, eps1, eps2):
    """On a grid around one rotated primitive, ``superquadric_mixture`` (threshold 0: every
    voxel, no cut) gives occupancy >= 0.5 at voxel centres inside the exported mesh and < 0.5
    outside it; only centres within one voxel of the surface are not judged (the mesh is an
    inscribed polygon). Inside/outside and distances come from Open3D's RaycastingScene."""
    sq = _one_primitive(eps1, eps2)
    grid = GridSpec((-2.0, -2.0, -2.0), 0.125, (32, 32, 32))
    occ = quadtk.superquadric_mixture(sq, grid, threshold=0.0, semantics=False, backend=backend).occupancy[0]
    occ = occ.reshape(-1).numpy()
    mesh = M.scene_mesh(sq, resolution=48, min_opacity=0)
    assert mesh.vertices.min() > -2.0 and mesh.vertices.max() < 2.0  # the grid holds the whole primitive
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh.to_open3d()))
    centres = o3d.core.Tensor(grid.centers().reshape(-1, 3).numpy().astype(np.float32))
    inside = scene.compute_occupancy(centres).numpy().astype(bool)
    dist = scene.compute_distance(centres).numpy()
    far = dist > grid.voxel_size[0]
    assert (inside & far).sum() > 200 and (~inside & far).sum() > 10000
    assert np.all(occ[inside & far] >= 0.5), occ[inside & far].min()
    assert np.all(occ[~inside & far] < 0.5), occ[~inside & far].max()
    # and the band is really where the op crosses 0.5
    near = ~far
    assert occ[near].min() < 0.5 < occ[near].max()
