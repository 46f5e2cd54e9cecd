"""Binary object grids shared by the benchmark scripts (coordinates in voxel units).

Voxel ``(i, j, k)`` of an ``n^3`` grid has its centre at ``(i, j, k) + 0.5``; every object is
tested at the voxel centres and holds one class (``OBJECT_CLASS``) on empty (17), on the
0.5 m grid :func:`object_grid`. :func:`build_objects` (``bench_fit``): voxelised from Open3D
meshes, each with a thin part ``THIN`` voxels thick (a torus with a disc, a capsule with a fin,
a box with a hole and a handle).
"""

from __future__ import annotations

import math

import numpy as np

from quadtk.core.classes import EMPTY
from quadtk.core.grid import GridSpec

OBJECT_CLASS = 15  # manmade
THIN = 2  # thickness of the mesh objects' thin parts, voxels
VOXEL_M = 0.5  # voxel edge of the object grids, metres


def object_grid(n: int) -> GridSpec:
    """The ``n^3`` grid of the objects: origin 0, ``VOXEL_M`` voxels."""
    return GridSpec((0.0, 0.0, 0.0), (VOXEL_M,) * 3, (n, n, n))


def labels_of(occ: np.ndarray) -> np.ndarray:
    """uint8 labels of a bool occupancy: ``OBJECT_CLASS`` where occupied, else ``EMPTY``."""
    labels = np.full(occ.shape, EMPTY, np.uint8)
    labels[occ] = OBJECT_CLASS
    return labels


def voxel_centres(n: int) -> np.ndarray:
    """Centres ``(n, n, n, 3)`` of an ``n^3`` grid in voxel units: index + 0.5."""
    idx = np.arange(n) + 0.5
    return np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), axis=-1)


def dilate(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by one voxel in its 26-neighbourhood (nothing enters from outside the grid)."""
    p = np.pad(mask, 1)
    out = np.zeros_like(mask)
    X, Y, Z = mask.shape
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                out |= p[dx:dx + X, dy:dy + Y, dz:dz + Z]
    return out


# ---------------------------------------------------------------------------------------------
# mesh objects (bench_fit)
# ---------------------------------------------------------------------------------------------
def _occupancy(mesh, centres: np.ndarray) -> np.ndarray:
    """Inside/outside of a watertight legacy Open3D mesh at ``centres`` ``(..., 3)`` (bool)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    occ = scene.compute_occupancy(o3d.core.Tensor(centres.astype(np.float32)), nthreads=0, nsamples=3)
    return occ.numpy().astype(bool)


def build_objects(n: int = 64) -> list[dict]:
    """Binary object grids ``n^3`` voxelised from Open3D meshes (coordinates in voxel units).

    Each mesh is tested on its own (overlapping meshes break the ray-parity test) and the
    occupancies are combined with boolean operations. Every object has a thin part exactly
    ``THIN`` voxels thick: its faces lie on voxel boundaries (integers), 0.5 voxel away from
    the voxel centres that are tested.
    """
    import open3d as o3d

    G = o3d.geometry.TriangleMesh
    s = n / 64.0
    c = n / 2.0
    centres = voxel_centres(n)

    def box(lo, hi):
        lo = np.round(np.asarray(lo, float))
        hi = np.round(np.asarray(hi, float))
        m = G.create_box(*(hi - lo))
        m.translate(lo)
        return m

    def cylinder(radius, height, centre, axis="z"):
        m = G.create_cylinder(radius=radius, height=height, resolution=96, split=1)
        if axis == "x":
            m.rotate(m.get_rotation_matrix_from_xyz((0.0, math.pi / 2, 0.0)), center=(0, 0, 0))
        m.translate(centre)
        return m

    def sphere(radius, centre):
        m = G.create_sphere(radius=radius, resolution=48)
        m.translate(centre)
        return m

    objs = []
    # 1. wheel: a torus tyre around z with a disc THIN voxels thick filling its hole
    R, r = 18 * s, 7 * s
    torus = G.create_torus(torus_radius=R, tube_radius=r, radial_resolution=96, tubular_resolution=48)
    torus.translate((c, c, c))
    body = _occupancy(torus, centres)
    z0 = round(c) - THIN // 2
    disc = cylinder(R, THIN, (c, c, z0 + THIN / 2))
    thin = _occupancy(disc, centres) & ~body
    objs.append({"name": "torus + disc", "body": body, "thin": thin,
                 "what": f"torus R={R:g}, r={r:g} voxels, disc radius {R:g} in its plane, {THIN} voxels thick"})
    # 2. capsule along x (cylinder + two spheres) with a fin THIN voxels thick on top
    rc, half = 8 * s, 16 * s
    zc = round(0.4 * n)
    parts = [cylinder(rc, 2 * half, (c, c, zc), axis="x"), sphere(rc, (c - half, c, zc)), sphere(rc, (c + half, c, zc))]
    body = np.zeros(centres.shape[:3], bool)
    for m in parts:
        body |= _occupancy(m, centres)
    y0 = round(c) - THIN // 2
    fin = box((c - 10 * s, y0, zc), (c + 10 * s, y0 + THIN, zc + rc + 16 * s))
    thin = _occupancy(fin, centres) & ~body
    objs.append({"name": "capsule + fin", "body": body, "thin": thin,
                 "what": f"cylinder r={rc:g}, length {2 * half:g} + two spheres r={rc:g}; fin {round(20 * s)}x{THIN} voxels"})
    # 3. box with a hole through it (box minus cylinder) and a U-shaped handle of THIN x THIN bars
    blo, bhi = np.round(np.array([12, 16, 8]) * s), np.round(np.array([44, 48, 40]) * s)
    hole_c = ((blo[0] + bhi[0]) / 2, (blo[1] + bhi[1]) / 2, (blo[2] + bhi[2]) / 2)
    body = _occupancy(box(blo, bhi), centres) & ~_occupancy(
        cylinder(9 * s, (bhi[2] - blo[2]) + 4, hole_c), centres)
    x0, x1 = bhi[0], bhi[0] + round(10 * s)
    za, zb = round(blo[2] + 8 * s), round(bhi[2] - 8 * s)
    bars = [box((x0 - 1, y0, za), (x1, y0 + THIN, za + THIN)), box((x0 - 1, y0, zb - THIN), (x1, y0 + THIN, zb)),
            box((x1 - THIN, y0, za), (x1, y0 + THIN, zb))]
    handle = np.zeros_like(body)
    for m in bars:
        handle |= _occupancy(m, centres)
    thin = handle & ~body
    objs.append({"name": "box with hole + handle", "body": body, "thin": thin,
                 "what": f"box {int(bhi[0] - blo[0])}x{int(bhi[1] - blo[1])}x{int(bhi[2] - blo[2])} minus cylinder r={9 * s:g}; "
                         f"U handle of {THIN}x{THIN} bars"})
    grid = object_grid(n)
    for o in objs:
        occ = o["body"] | o["thin"]
        o.update(labels=labels_of(occ), grid=grid, occupied=int(occ.sum()), thin_voxels=int(o["thin"].sum()),
                 thin_thickness=_thickness(o["thin"]))
        # the thin part and its 1-voxel neighbourhood outside the main body
        o["thin_region"] = dilate(o["thin"]) & ~o["body"]
    return objs


def _thickness(mask: np.ndarray) -> int:
    """Smallest extent of ``mask`` along x, y or z counted in one column (max over columns)."""
    best = None
    for a in range(3):
        cnt = int(mask.sum(axis=a).max()) if mask.any() else 0
        best = cnt if best is None else min(best, cnt)
    return best or 0
