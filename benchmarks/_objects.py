"""Binary object grids shared by the benchmark scripts (coordinates in voxel units).

Voxel ``(i, j, k)`` of an ``n^3`` grid has its centre at ``(i, j, k) + 0.5``; every object is
tested at the voxel centres and holds one class (``OBJECT_CLASS``) on empty (17), on the
0.5 m grid :func:`object_grid`. Three families, all deterministic:

- :func:`build_objects` (``bench_fit``): voxelised from Open3D meshes, each with a thin part
  ``THIN`` voxels thick (a torus with a disc, a capsule with a fin, a box with a hole and a
  handle).
- :func:`mesh_objects` (``bench_objects``, its default): real meshes that pybullet's data package
  ships (a range scan, a modelled duck, two robot parts from CAD), voxelised by ray casting.
- :func:`shape_objects` (``bench_objects --objects insect,...``): procedural, built from implicit tests at the voxel
  centres: ``insect`` (a body with six legs and two antennae, each limb a digital line one voxel
  thick running diagonally), ``nut`` (a hexagonal prism with a cylindrical bore), ``plane`` (a
  fuselage with wings, tail and fins: plates one or two voxels thick, some tilted) and ``chair``.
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
# procedural objects (bench_objects)
# ---------------------------------------------------------------------------------------------
def digital_line(p0, p1) -> np.ndarray:
    """Voxels ``(m + 1, 3)`` of the straight segment from the voxel holding ``p0`` to the one holding
    ``p1`` (voxel units): one voxel in each slice across its dominant axis, consecutive voxels
    26-adjacent, so the line is one voxel thick."""
    a = np.floor(np.asarray(p0, float))
    b = np.floor(np.asarray(p1, float))
    m = int(np.abs(b - a).max())
    k = np.arange(m + 1)[:, None] / max(m, 1)
    return np.floor(a + (b - a) * k + 0.5).astype(np.int64)


def _mask_of(voxels: np.ndarray, n: int) -> np.ndarray:
    m = np.zeros((n, n, n), bool)
    m[tuple(voxels.T)] = True
    return m


def _ellipsoid(P: np.ndarray, centre, semi) -> np.ndarray:
    return (((P - np.asarray(centre, float)) / np.asarray(semi, float)) ** 2).sum(-1) <= 1.0


def _box(P: np.ndarray, lo, hi) -> np.ndarray:
    """Voxel centres in ``[round(lo), round(hi))``: faces on voxel boundaries."""
    lo, hi = np.round(np.asarray(lo, float)), np.round(np.asarray(hi, float))
    return np.all((P >= lo) & (P < hi), axis=-1)


def _plate(P: np.ndarray, axis: int, mid: np.ndarray, thickness: int, outline: np.ndarray) -> np.ndarray:
    """A plate over ``outline`` whose mid-surface is at coordinate ``mid`` along ``axis``: the voxel
    centres within ``thickness / 2`` of it, i.e. ``thickness`` voxels in each column along ``axis``
    (``mid`` kept off the voxel boundaries). A tilted mid-surface gives a tilted plate."""
    return outline & (np.abs(P[..., axis] - mid) < thickness / 2)


def insect(n: int) -> dict:
    """A body (abdomen, thorax, head: three ellipsoids) with six two-segment legs and two antennae,
    each limb segment a :func:`digital_line`, one voxel thick, none along a grid axis."""
    c = n / 2.0
    P = voxel_centres(n)
    zb = 0.45 * n
    head = (0.685 * n, c, zb + 0.02 * n)
    body = (_ellipsoid(P, (0.36 * n, c, zb), (0.15 * n, 0.085 * n, 0.075 * n))
            | _ellipsoid(P, (0.56 * n, c, zb), (0.075 * n, 0.065 * n, 0.06 * n))
            | _ellipsoid(P, head, (0.05 * n,) * 3))
    segments = []
    for i, dx in enumerate((-0.08, 0.0, 0.08)):  # back, middle and front legs, spreading out
        for side in (-1.0, 1.0):
            hip = np.array([(0.50 + 0.06 * i) * n, c + side * 0.03 * n, zb])
            knee = hip + np.array([dx * n, side * 0.17 * n, 0.11 * n])
            foot = knee + np.array([1.6 * dx * n, side * 0.22 * n, 0.05 * n - knee[2]])
            segments += [(hip, knee), (knee, foot)]
    for side in (-1.0, 1.0):  # antennae: forwards, outwards and up from the head
        segments.append((np.array([0.70 * n, c + side * 0.015 * n, zb + 0.03 * n]),
                         np.array([0.93 * n, c + side * 0.17 * n, zb + 0.30 * n])))
    lines = [digital_line(a, b) for a, b in segments]
    limbs = _mask_of(np.concatenate(lines), n) & ~body
    joints = np.array([digital_line(a, b)[-1] for a, b in segments[0:12:2]])  # the knees
    return {"name": "insect", "occ": body | limbs, "body": body, "thin": limbs,
            "segments": [np.asarray(b, float) - np.asarray(a, float) for a, b in segments], "lines": lines,
            "joints": joints,
            "what": "three-ellipsoid body with six two-segment legs and two antennae, every limb a digital "
                    "line one voxel thick running diagonally"}


def nut(n: int) -> dict:
    """A hexagonal prism around z (turned 15 degrees about z) with a cylindrical bore along its axis."""
    c = n / 2.0
    P = voxel_centres(n) - c
    R, h, rb = 0.40 * n, 0.36 * n, 0.17 * n
    apothem = R * math.cos(math.pi / 6)
    occ = np.abs(P[..., 2]) <= h / 2
    for k in range(3):  # the three pairs of faces
        a = math.radians(15 + 30 + 60 * k)
        occ &= np.abs(P[..., 0] * math.cos(a) + P[..., 1] * math.sin(a)) <= apothem
    occ &= P[..., 0] ** 2 + P[..., 1] ** 2 >= rb ** 2
    return {"name": "nut", "occ": occ, "body": occ, "thin": np.zeros_like(occ),
            "geometry": {"centre": c, "circumradius": R, "apothem": apothem, "height": h, "bore": rb},
            "what": f"hexagonal prism (across corners {2 * R:.1f}, height {h:.1f} voxels) with a bore of "
                    f"diameter {2 * rb:.1f} along its axis"}


def plane(n: int) -> dict:
    """A fuselage (an ellipsoid along x) with swept main wings 2 voxels thick tilted up 12 degrees
    (dihedral), flat tail planes 1 voxel thick and two fins 1 voxel thick canted out 20 degrees."""
    c = n / 2.0
    P = voxel_centres(n)
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    zc = 0.5 * n
    body = _ellipsoid(P, (0.5 * n, c, zc), (0.42 * n, 0.07 * n, 0.07 * n))
    u = np.abs(y - c)  # distance from the symmetry plane
    le, chord = 0.60 * n - 0.35 * u, 0.20 * n - 0.25 * u  # main wing: swept, tapered
    wing = _plate(P, 2, zc - 0.02 * n + 0.3 + math.tan(math.radians(12)) * u, 2,
                  (u <= 0.44 * n) & (x <= le) & (x >= le - chord))
    le, chord = 0.22 * n - 0.3 * u, 0.10 * n - 0.15 * u
    tail = _plate(P, 2, zc + 0.37, 1, (u <= 0.20 * n) & (x <= le) & (x >= le - chord))
    w = z - (zc + 0.03 * n)  # height above the fins' roots (inside the fuselage)
    le, te = 0.26 * n - 0.35 * w, 0.08 * n + 0.15 * w
    fin_outline = (w >= 0) & (w <= 0.24 * n) & (x <= le) & (x >= te)
    fins = [_plate(P, 1, c + side * (0.03 * n + 0.3 + math.tan(math.radians(20)) * w), 1, fin_outline)
            for side in (-1.0, 1.0)]
    plates = {name: {"mask": m & ~body, "thickness": t, "axis": a}
              for name, m, t, a in (("wing", wing, 2, 2), ("tail", tail, 1, 2), ("fin left", fins[0], 1, 1), ("fin right", fins[1], 1, 1))}
    thin = wing | tail | fins[0] | fins[1]
    return {"name": "plane", "occ": body | thin, "body": body, "thin": thin & ~body, "plates": plates,
            "what": "ellipsoid fuselage with swept wings 2 voxels thick tilted 12° up, flat tail planes "
                    "1 voxel thick and two fins 1 voxel thick canted 20°"}


def chair(n: int) -> dict:
    """A seat slab on four square legs with a backrest 2 voxels thick leaning back 12 degrees."""
    P = voxel_centres(n)
    lo, hi, top = 0.28 * n, 0.72 * n, 0.47 * n
    seat = _box(P, (lo, lo, 0.40 * n), (hi, hi, top))
    leg = max(2, round(0.047 * n))
    legs = np.zeros_like(seat)
    for ax in (lo, hi - leg):
        for ay in (lo, hi - leg):
            legs |= _box(P, (ax, ay, 0.06 * n), (ax + leg, ay + leg, 0.40 * n))
    z = P[..., 2]
    back = _plate(P, 0, lo + 1.3 - math.tan(math.radians(12)) * (z - top), 2,
                  (z >= top) & (z <= 0.92 * n) & (P[..., 1] >= lo + 1) & (P[..., 1] < hi - 1))
    body = seat | legs
    return {"name": "chair", "occ": body | back, "body": body, "thin": back & ~body,
            "what": f"seat slab on four {leg}x{leg}-voxel legs with a backrest 2 voxels thick leaning back 12°"}


SHAPES = {"insect": insect, "nut": nut, "plane": plane, "chair": chair}


def _known(names, known: dict) -> list[str]:
    """``names`` as a list (default all of ``known``, in its order); an unknown one is an error."""
    names = list(known) if names is None else list(names)
    unknown = [x for x in names if x not in known]
    if unknown:
        raise ValueError(f"unknown object(s) {', '.join(unknown)}; choose from {', '.join(known)}")
    return names


def shape_objects(n: int = 64, names=None) -> list[dict]:
    """The procedural objects ``names`` (default all of ``SHAPES``, in that order) on an ``n^3`` grid,
    each a dict with ``name``, ``what``, ``occ`` (bool), ``labels``, ``grid``, ``occupied`` and its
    parts (``body``, ``thin`` and builder-specific ones)."""
    out = []
    for name in _known(names, SHAPES):
        o = SHAPES[name](n)
        o.update(labels=labels_of(o["occ"]), grid=object_grid(n), occupied=int(o["occ"].sum()))
        out.append(o)
    return out


# ---------------------------------------------------------------------------------------------
# real meshes (bench_objects): modelled and scanned objects shipped by pybullet
# ---------------------------------------------------------------------------------------------
#: name -> (file in ``pybullet_data``, what it is). pybullet's data package ships these meshes
#: (``pip install pybullet``: part of quadtk's ``[dev]`` extra); nothing is downloaded at run time.
MESHES = {
    "bunny": ("bunny.obj", "the Stanford bunny (a range scan; 453 vertices)"),
    "duck": ("duck.obj", "the COLLADA sample duck (a modelled, textured mesh; 2,277 vertices)"),
    "kuka-link": ("kuka_iiwa/meshes/link_3.obj", "link 3 of the KUKA iiwa arm (a CAD model; 996 vertices)"),
    "gear": ("differential/diff_ring.stl", "the ring gear of a differential: a toothed ring with a flange (a CAD model)"),
}


def mesh_path(name: str):
    """The file of mesh ``name`` (:data:`MESHES`) in the installed ``pybullet_data``."""
    from pathlib import Path

    try:
        import pybullet_data
    except ImportError as e:  # pragma: no cover - pybullet is in the [dev] extra
        raise ImportError("the real meshes come with pybullet: pip install pybullet (quadtk's [dev] extra has it)") from e
    path = Path(pybullet_data.getDataPath()) / MESHES[name][0]
    if not path.is_file():
        raise FileNotFoundError(f"{path} is not in this pybullet_data")
    return path


def mesh_objects(n: int = 64, names=None) -> list[dict]:
    """The meshes ``names`` (default all of :data:`MESHES`) voxelised on an ``n^3`` grid: each mesh
    scaled so that its longest side spans ``n - 4`` voxels, centred, and tested at the voxel
    centres by Open3D's ray-casting occupancy (three rays per point, majority vote: the modelled
    meshes are not all watertight). Dicts as :func:`shape_objects`' (``name``, ``what``, ``occ``,
    ``labels``, ``grid``, ``occupied``)."""
    import open3d as o3d

    out = []
    for name in _known(names, MESHES):
        path = mesh_path(name)
        mesh = o3d.io.read_triangle_mesh(str(path))
        v = np.asarray(mesh.vertices)
        if not len(v) or not len(mesh.triangles):
            raise ValueError(f"{name}: {path} read as an empty mesh")
        lo, hi = v.min(0), v.max(0)
        scale = (n - 4) / float((hi - lo).max())
        mesh.vertices = o3d.utility.Vector3dVector((v - (lo + hi) / 2) * scale + n / 2)
        occ = _occupancy(mesh, voxel_centres(n))
        out.append({"name": name, "what": MESHES[name][1], "occ": occ, "labels": labels_of(occ),
                    "grid": object_grid(n), "occupied": int(occ.sum())})
    return out


def named_objects(n: int = 64, names=None) -> list[dict]:
    """Objects by name, real meshes (:data:`MESHES`) and procedural shapes (:data:`SHAPES`) alike,
    in the order given (default: the meshes)."""
    names = _known(names, {**MESHES, **SHAPES}) if names is not None else list(MESHES)
    built = {o["name"]: o for o in mesh_objects(n, [x for x in names if x in MESHES])}
    built.update({o["name"]: o for o in shape_objects(n, [x for x in names if x in SHAPES])})
    return [built[x] for x in names]


# ---------------------------------------------------------------------------------------------
# mesh objects (bench_fit)
# ---------------------------------------------------------------------------------------------
def _occupancy(mesh, centres: np.ndarray) -> np.ndarray:
    """Inside/outside of a legacy Open3D mesh at ``centres`` ``(..., 3)`` (bool): the majority of
    three rays' parities, so a mesh with small holes or seams is still read as a solid."""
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
