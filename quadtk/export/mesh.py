"""Triangle meshes of superquadrics and voxel grids (numpy; Open3D is only used for I/O and pictures).

Iso-level
---------
A primitive's own occupancy is ``q = exp(-f/2)`` (docs/design.md §3.2), so its ``q = 0.5`` surface is
the level set ``f(t) = 2 ln 2``. Both terms of ``f`` are homogeneous of degree ``2/eps1`` in
``t``: for ``t = lam * t0``

    f(lam t0) = lam^(2/eps1) ( |x0/sx|^(2/eps2) + |y0/sy|^(2/eps2) )^(eps2/eps1)
                + lam^(2/eps1) |z0/sz|^(2/eps1) = lam^(2/eps1) f(t0),

so if ``t0`` lies on the unit surface ``f = 1`` then ``f(lam t0) = 2 ln 2`` exactly when
``lam = (2 ln 2)^(eps1/2)``. The q = 0.5 surface is therefore the unit superquadric with
semi-axes ``a = s * (2 ln 2)^(eps1/2)`` (:func:`iso_semi_axes`; ``1.177 s`` for ``eps1 = 1``,
the half-maximum ellipsoid of a Gaussian with sigma ``s``).

Parametric surface
------------------
With signed powers ``C(w, e) = sign(cos w) |cos w|^e`` and ``S(w, e) = sign(sin w) |sin w|^e``

    x = a1 C(eta, eps1) C(omega, eps2),  y = a2 C(eta, eps1) S(omega, eps2),  z = a3 S(eta, eps1)

for latitude ``eta`` in [-pi/2, pi/2] and longitude ``omega`` in [-pi, pi). The mesh has
``n = resolution`` segments around (``omega``) and ``n / 2`` from pole to pole (``eta``); ``n``
is a multiple of 4 so that the axis points (the sharp corners for eps near 2) and, by symmetry,
the diagonals (the corners for eps near 0.1) are always vertices.

Sampling: the angles of one quarter curve ``(cos^e phi, sin^e phi)``, phi in [0, pi/2], are chosen
so that the vertices are equally spaced in ``kappa^(1/3) ds`` (curvature to the power 1/3 times
arc length, the density that minimises the area error of an inscribed polygon). For small eps
this puts most vertices in the rounded corners and only a few on the flat faces; for eps = 1 it
is uniform. The quarter is mirrored to the full curve with exact zeros on the axes (``cos(pi/2)``
in floating point is 6e-17, and ``(6e-17)^0.1 = 0.02`` would open a visible gap). Sample
tables are computed once per resolution on a log-spaced grid of eps and interpolated.

Topology: the rings at ``eta = ±pi/2`` collapse to a single pole vertex each, the seam at
``omega = ±pi`` is shared, so each primitive has ``n (n/2 - 1) + 2`` vertices and
``2 n (n/2 - 1)`` triangles, Euler characteristic 2, every edge shared by exactly two
triangles, triangles counter-clockwise seen from outside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..core.classes import CLASS_NAMES, EMPTY, NOISE, PALETTE
from ..core.grid import GridSpec
from ..core.superquadrics import quat_to_matrix_np

#: f at the q = 0.5 iso-surface: exp(-f/2) = 1/2  <=>  f = 2 ln 2.
ISO_F = 2.0 * math.log(2.0)
DEFAULT_RESOLUTION = 24
_PALETTE01 = np.asarray(PALETTE, dtype=np.float64) / 255.0

__all__ = [
    "ISO_F", "DEFAULT_RESOLUTION", "Mesh", "PrimitiveMesh", "iso_semi_axes", "unit_quarter_angles",
    "superquadric_mesh", "superquadrics_to_arrays", "scene_mesh", "primitive_meshes", "voxel_mesh",
    "voxel_points", "inside_outside", "primitives_to_labels", "palette_colors",
]


# ---------------------------------------------------------------------------------------
# Containers
# ---------------------------------------------------------------------------------------


@dataclass
class Mesh:
    """A triangle mesh as numpy arrays.

    Attributes:
        vertices: ``(V, 3)`` float64 positions in metres (world frame).
        triangles: ``(F, 3)`` int64 vertex indices, counter-clockwise seen from outside.
        colors: ``(V, 3)`` float64 RGB in [0, 1], or ``None``.
        vertex_attrs: extra per-vertex integer attributes ``name -> (V,)`` (e.g. ``primitive``
            and ``class_id`` of a per-primitive scene), written to PLY as vertex properties.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray | None = None
    vertex_attrs: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def signed_volume(self) -> float:
        """Enclosed volume (divergence theorem); positive for outward-oriented closed meshes."""
        v = self.vertices[self.triangles]  # (F, 3, 3)
        return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)

    def face_normals(self) -> np.ndarray:
        """Unit face normals ``(F, 3)`` (zero for degenerate triangles)."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals ``(V, 3)``."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # area-weighted
        out = np.zeros_like(self.vertices)
        idx = self.triangles.reshape(-1)
        for a in range(3):
            out[:, a] = np.bincount(idx, weights=np.repeat(n[:, a], 3), minlength=len(self.vertices))
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-30)

    def to_open3d(self):
        """An ``open3d.geometry.TriangleMesh`` (imports Open3D)."""
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.ascontiguousarray(self.vertices, dtype=np.float64)),
            o3d.utility.Vector3iVector(np.ascontiguousarray(self.triangles, dtype=np.int32)),
        )
        if self.colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(np.ascontiguousarray(self.colors, dtype=np.float64))
        return m

    @staticmethod
    def concatenate(meshes: list["Mesh"]) -> "Mesh":
        """One mesh of several (colours kept only if every part has them)."""
        if not meshes:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3)))
        offsets = np.cumsum([0] + [m.num_vertices for m in meshes[:-1]])
        tris = np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)])
        cols = None
        if all(m.colors is not None for m in meshes):
            cols = np.concatenate([m.colors for m in meshes])
        keys = set.intersection(*(set(m.vertex_attrs) for m in meshes))
        attrs = {k: np.concatenate([m.vertex_attrs[k] for m in meshes]) for k in sorted(keys)}
        return Mesh(np.concatenate([m.vertices for m in meshes]), tris, cols, attrs)


@dataclass
class PrimitiveMesh:
    """The mesh of one primitive of a scene, with its index and class kept.

    Attributes:
        index: the primitive's index ``p`` in the ``Superquadrics`` (over P).
        class_id: argmax class (0..16); ``class_name`` its name from ``CLASS_NAMES``.
        mesh: its :class:`Mesh`.
    """

    index: int
    class_id: int
    class_name: str
    mesh: Mesh

    @property
    def name(self) -> str:
        return f"prim{self.index:05d}_{self.class_name}"


def palette_colors(class_ids: np.ndarray) -> np.ndarray:
    """RGB colours in [0, 1] ``(..., 3)`` of class ids ``(...)`` (0..17) from ``PALETTE``."""
    return _PALETTE01[np.asarray(class_ids, dtype=np.int64)]


# ---------------------------------------------------------------------------------------
# Superquadric geometry
# ---------------------------------------------------------------------------------------


def iso_semi_axes(scales: np.ndarray, eps1: np.ndarray, level: float = 0.5) -> np.ndarray:
    """Semi-axes ``(..., 3)`` of the surface where the primitive's own occupancy equals ``level``.

    ``q = exp(-f/2) = level`` gives ``f = -2 ln(level)`` and semi-axes
    ``s * f^(eps1/2)`` (module docstring); ``level = 0.5`` gives ``s * (2 ln 2)^(eps1/2)``.

    Args:
        scales: ``(..., 3)`` semi-axes ``s`` of the superquadrics.
        eps1: ``(...)`` north-south exponents.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"iso level must be in (0, 1), got {level}")
    f_iso = -2.0 * math.log(level)
    return np.asarray(scales, dtype=np.float64) * (f_iso ** (np.asarray(eps1, dtype=np.float64) / 2.0))[..., None]


def inside_outside(t: np.ndarray, scales: np.ndarray, eps1, eps2) -> np.ndarray:
    """The inside-outside function ``f(t)`` ``(...)`` of local points ``t`` ``(..., 3)``.

    ``f = (|tx/sx|^(2/e2) + |ty/sy|^(2/e2))^(e2/e1) + |tz/sz|^(2/e1)``, evaluated in the log
    domain (``|t|`` floored at 1e-300) so that large exponents do not overflow.
    """
    t = np.asarray(t, dtype=np.float64)
    s = np.asarray(scales, dtype=np.float64)
    e1 = np.asarray(eps1, dtype=np.float64)
    e2 = np.asarray(eps2, dtype=np.float64)
    lr = np.log(np.maximum(np.abs(t / s), 1e-300))
    lxy = np.logaddexp(2.0 / e2 * lr[..., 0], 2.0 / e2 * lr[..., 1])
    return np.exp(e2 / e1 * lxy) + np.exp(2.0 / e1 * lr[..., 2])


_EPS_TABLE = np.exp(np.linspace(math.log(0.02), math.log(8.0), 385))


def _quarter_angles_exact(eps: float, k: int, dense: int = 4096) -> np.ndarray:
    """``k + 1`` angles in [0, pi/2] equally spaced in ``kappa^(1/3) ds`` along ``(cos^e, sin^e)``."""
    phi = np.linspace(0.0, math.pi / 2, dense + 1)
    c, s = np.cos(phi), np.sin(phi)
    c[-1], s[0] = 0.0, 0.0
    x, y = c**eps, s**eps
    dx, dy = np.diff(x), np.diff(y)
    ds = np.hypot(dx, dy)
    turn = np.abs(np.diff(np.unwrap(np.arctan2(dy, dx))))  # turning angle at interior samples
    dtheta = np.concatenate([[turn[0] / 2], (turn[1:] + turn[:-1]) / 2, [turn[-1] / 2]])
    w = np.cbrt(dtheta) * ds ** (2.0 / 3.0)  # kappa^(1/3) ds with kappa = dtheta/ds
    cum = np.concatenate([[0.0], np.cumsum(w)])
    if not cum[-1] > 0:
        return np.linspace(0.0, math.pi / 2, k + 1)
    out = np.interp(np.linspace(0.0, 1.0, k + 1), cum / cum[-1], phi)
    out[0], out[-1] = 0.0, math.pi / 2
    return out


@lru_cache(maxsize=16)
def _angle_table(k: int) -> np.ndarray:
    """``(len(_EPS_TABLE), k + 1)`` quarter angles for the tabulated exponents."""
    return np.stack([_quarter_angles_exact(float(e), k) for e in _EPS_TABLE])


def unit_quarter_angles(eps: np.ndarray, k: int) -> np.ndarray:
    """Quarter-curve parameter angles ``(N, k + 1)`` in [0, pi/2] for exponents ``eps`` ``(N,)``.

    Linear interpolation (in log eps) of a cached table; rows are increasing with exact end
    points 0 and pi/2. Exponents outside [0.02, 8] use the nearest table row.
    """
    table = _angle_table(int(k))
    le = np.log(np.clip(np.asarray(eps, dtype=np.float64).reshape(-1), _EPS_TABLE[0], _EPS_TABLE[-1]))
    pos = (le - math.log(_EPS_TABLE[0])) / (math.log(_EPS_TABLE[-1]) - math.log(_EPS_TABLE[0])) * (len(_EPS_TABLE) - 1)
    i0 = np.clip(np.floor(pos).astype(np.int64), 0, len(_EPS_TABLE) - 2)
    w = (pos - i0)[:, None]
    return table[i0] * (1.0 - w) + table[i0 + 1] * w


def _quarter_cs(eps: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Powered quarter curve ``(cos^e, sin^e)`` ``(N, k + 1)`` each, exact 0/1 at the ends."""
    phi = unit_quarter_angles(eps, k)
    c, s = np.cos(phi), np.sin(phi)
    c[:, -1], s[:, 0] = 0.0, 0.0
    c[:, 0], s[:, -1] = 1.0, 1.0
    e = np.asarray(eps, dtype=np.float64).reshape(-1, 1)
    return c**e, s**e


@lru_cache(maxsize=16)
def _template_triangles(resolution: int) -> np.ndarray:
    """Triangles ``(2 n (n/2 - 1), 3)`` of one primitive for ``n = resolution`` (see module doc)."""
    n = resolution
    rings = n // 2 - 1
    south, north = rings * n, rings * n + 1
    i = np.arange(n)
    j = (i + 1) % n
    tris = []
    tris.append(np.stack([np.full(n, south), j, i], axis=1))  # south cap
    for r in range(rings - 1):
        a, b = r * n + i, r * n + j
        c, d = (r + 1) * n + j, (r + 1) * n + i
        tris.append(np.stack([a, b, c], axis=1))
        tris.append(np.stack([a, c, d], axis=1))
    top = (rings - 1) * n
    tris.append(np.stack([top + i, top + j, np.full(n, north)], axis=1))  # north cap
    return np.concatenate(tris).astype(np.int64)


def check_resolution(resolution: int) -> int:
    """``resolution`` as an int; ``ValueError`` unless it is a multiple of 4 and at least 8."""
    resolution = int(resolution)
    if resolution < 8 or resolution % 4:
        raise ValueError(f"resolution must be a multiple of 4 and at least 8, got {resolution}")
    return resolution


def _local_vertices(semi_axes: np.ndarray, eps1: np.ndarray, eps2: np.ndarray, resolution: int) -> np.ndarray:
    """Local-frame vertices ``(N, V, 3)`` of ``N`` superquadrics with semi-axes ``(N, 3)``."""
    n = resolution
    k = n // 4
    # Longitude: full superellipse with eps2 from four rotated copies of the quarter.
    c2, s2 = _quarter_cs(eps2, k)  # (N, k + 1)
    cq, sq = c2[:, :k], s2[:, :k]
    lon_x = np.concatenate([cq, -sq, -cq, sq], axis=1)  # (N, n), omega = 0 .. 2pi
    lon_y = np.concatenate([sq, cq, -sq, -cq], axis=1)
    # Latitude: interior rings eta from south to north (k - 1 below the equator, the equator,
    # k - 1 above), powered with eps1; poles separately.
    c1, s1 = _quarter_cs(eps1, k)
    lat_c = np.concatenate([c1[:, k - 1:0:-1], c1[:, : k]], axis=1)  # (N, 2k - 1)
    lat_s = np.concatenate([-s1[:, k - 1:0:-1], s1[:, : k]], axis=1)
    a = semi_axes
    x = a[:, 0, None, None] * lat_c[:, :, None] * lon_x[:, None, :]
    y = a[:, 1, None, None] * lat_c[:, :, None] * lon_y[:, None, :]
    z = np.broadcast_to(a[:, 2, None, None] * lat_s[:, :, None], x.shape)
    ring = np.stack([x, y, z], axis=-1).reshape(len(a), -1, 3)
    zero = np.zeros(len(a))
    poles = np.stack(
        [np.stack([zero, zero, -a[:, 2]], axis=1), np.stack([zero, zero, a[:, 2]], axis=1)], axis=1
    )
    return np.concatenate([ring, poles], axis=1)


def superquadric_mesh(
    mean=(0.0, 0.0, 0.0),
    scale=(1.0, 1.0, 1.0),
    quat=(1.0, 0.0, 0.0, 0.0),
    eps1: float = 1.0,
    eps2: float = 1.0,
    resolution: int = DEFAULT_RESOLUTION,
    level: float = 0.5,
    color=None,
) -> Mesh:
    """Closed mesh of one superquadric's ``q = level`` surface (default 0.5, ``f = 2 ln 2``).

    Args:
        mean: ``(3,)`` centre; scale: ``(3,)`` scales ``s``; quat: ``(4,)`` w, x, y, z (local -> world).
        eps1, eps2: exponents (tested over [0.1, 2]).
        resolution: segments around; a multiple of 4 (``resolution / 2`` from pole to pole).
        color: optional RGB in [0, 1] for every vertex.

    Returns:
        A :class:`Mesh` with ``resolution * (resolution/2 - 1) + 2`` vertices.

    Example:
        >>> m = superquadric_mesh(scale=(1, 2, 0.5), eps1=0.3, eps2=1.5)
        >>> m.num_vertices, m.num_triangles
        (266, 528)
    """
    arrays = dict(
        means=np.asarray(mean, dtype=np.float64).reshape(1, 3),
        scales=np.asarray(scale, dtype=np.float64).reshape(1, 3),
        quats=np.asarray(quat, dtype=np.float64).reshape(1, 4),
        eps1=np.asarray([eps1], dtype=np.float64),
        eps2=np.asarray([eps2], dtype=np.float64),
    )
    verts, tris = _mesh_arrays(**arrays, resolution=resolution, level=level)
    cols = None if color is None else np.tile(np.asarray(color, dtype=np.float64).reshape(1, 3), (verts.shape[1], 1))
    return Mesh(verts[0], tris, cols)


def _mesh_arrays(means, scales, quats, eps1, eps2, resolution, level=0.5, chunk: int = 2048):
    """World vertices ``(N, V, 3)`` and the shared template triangles ``(F, 3)``."""
    resolution = check_resolution(resolution)
    if np.any(scales <= 0) or np.any(eps1 <= 0) or np.any(eps2 <= 0):
        raise ValueError("scales and exponents must be positive")
    n = len(means)
    nv = resolution * (resolution // 2 - 1) + 2
    out = np.empty((n, nv, 3), dtype=np.float64)
    for lo in range(0, n, chunk):
        sl = slice(lo, min(n, lo + chunk))
        a = iso_semi_axes(scales[sl], eps1[sl], level)
        local = _local_vertices(a, eps1[sl], eps2[sl], resolution)
        rot = quat_to_matrix_np(quats[sl])
        out[sl] = np.einsum("nij,nvj->nvi", rot, local) + means[sl, None, :]
    return out, _template_triangles(resolution)


def superquadrics_to_arrays(sq, batch_index: int = 0) -> dict[str, np.ndarray]:
    """Numpy float64 copies of scene ``batch_index`` of a ``Superquadrics``.

    Returns a dict with means ``(P, 3)``, scales ``(P, 3)``, quats ``(P, 4)``, eps1 ``(P,)``,
    eps2 ``(P,)``, opacity ``(P,)``, semantics ``(P, C)``.
    """
    if not 0 <= batch_index < sq.batch_size:
        raise ValueError(f"batch index {batch_index} out of range for {sq.batch_size} scene(s)")
    return {
        k: v[batch_index].detach().cpu().double().numpy()
        for k, v in sq.tensors().items()
    }


def _select(sq, batch_index: int, min_opacity: float, skip_noise: bool):
    arr = superquadrics_to_arrays(sq, batch_index)
    cls = arr["semantics"].argmax(axis=1) if arr["semantics"].shape[1] else np.zeros(len(arr["means"]), int)
    keep = arr["opacity"] >= min_opacity
    if skip_noise:
        keep &= cls != NOISE
    idx = np.nonzero(keep)[0]
    return arr, cls, idx


def _selected_meshes(sq, batch_index: int, min_opacity: float, skip_noise: bool, resolution: int, level: float):
    """Classes ``(P,)``, kept indices ``(K,)``, their world vertices ``(K, V, 3)`` and the template triangles."""
    arr, cls, idx = _select(sq, batch_index, min_opacity, skip_noise)
    verts, tris = _mesh_arrays(
        arr["means"][idx], arr["scales"][idx], arr["quats"][idx], arr["eps1"][idx], arr["eps2"][idx],
        resolution, level,
    )
    return cls, idx, verts, tris


def scene_mesh(
    sq,
    resolution: int = DEFAULT_RESOLUTION,
    min_opacity: float = 0.05,
    batch_index: int = 0,
    skip_noise: bool = False,
    level: float = 0.5,
    with_ids: bool = False,
) -> Mesh:
    """One mesh of all primitives of scene ``batch_index``, coloured by argmax class (``PALETTE``).

    Primitives with opacity below ``min_opacity`` are dropped (opacity only weighs semantics
    in the mixture, so pass 0 to keep every primitive's geometry); ``skip_noise`` also drops
    primitives whose argmax class is 0 (noise). With ``with_ids`` the mesh carries integer
    vertex attributes ``primitive`` (index over P) and ``class_id``.

    Args:
        sq: a ``Superquadrics`` with shapes ``(B, P, ...)``.

    Returns:
        A :class:`Mesh` with ``K * (n (n/2 - 1) + 2)`` vertices for ``K`` kept primitives.
    """
    cls, idx, verts, tris = _selected_meshes(sq, batch_index, min_opacity, skip_noise, resolution, level)
    k, nv = verts.shape[:2]
    all_tris = (tris[None, :, :] + (np.arange(k) * nv)[:, None, None]).reshape(-1, 3)
    colors = np.repeat(palette_colors(cls[idx]), nv, axis=0)
    attrs = {}
    if with_ids:
        attrs = {
            "primitive": np.repeat(idx.astype(np.int64), nv),
            "class_id": np.repeat(cls[idx].astype(np.int64), nv),
        }
    return Mesh(verts.reshape(-1, 3), all_tris, colors, attrs)


def primitive_meshes(
    sq,
    resolution: int = DEFAULT_RESOLUTION,
    min_opacity: float = 0.05,
    batch_index: int = 0,
    skip_noise: bool = False,
    level: float = 0.5,
) -> list[PrimitiveMesh]:
    """One :class:`PrimitiveMesh` per kept primitive (same selection as :func:`scene_mesh`)."""
    cls, idx, verts, tris = _selected_meshes(sq, batch_index, min_opacity, skip_noise, resolution, level)
    out = []
    for row, p in enumerate(idx):
        c = int(cls[p])
        col = np.tile(palette_colors(c), (verts.shape[1], 1))
        out.append(PrimitiveMesh(int(p), c, CLASS_NAMES[c], Mesh(verts[row], tris, col)))
    return out


# ---------------------------------------------------------------------------------------
# Voxel grids
# ---------------------------------------------------------------------------------------


def _drawn_mask(labels: np.ndarray, include_noise: bool) -> np.ndarray:
    lab = np.asarray(labels)
    if lab.ndim != 3:
        raise ValueError(f"labels must be a 3-D (X, Y, Z) volume, got shape {lab.shape}")
    lo = NOISE if include_noise else 1
    return (lab >= lo) & (lab < EMPTY)


# For each of the 6 face directions: (axis, sign, the 4 corner offsets in CCW order seen from outside).
_FACES = []
for _axis in range(3):
    _u, _v = (_axis + 1) % 3, (_axis + 2) % 3
    for _sign in (-1, 1):
        _base = np.zeros(3)
        _base[_axis] = 1.0 if _sign > 0 else 0.0
        _eu, _ev = np.eye(3)[_u], np.eye(3)[_v]
        _corners = np.stack([_base, _base + _eu, _base + _eu + _ev, _base + _ev])
        if _sign < 0:
            _corners = _corners[::-1]
        _FACES.append((_axis, _sign, _corners))


def voxel_mesh(labels: np.ndarray, grid: GridSpec, include_noise: bool = False) -> Mesh:
    """Coloured cube mesh of a label volume: only faces between a drawn and an undrawn voxel.

    Classes 1..16 are drawn (and 0 with ``include_noise``); 17 (empty) and any other value are
    skipped. Each exposed face has its own four vertices (flat colour and normal), two triangles
    counter-clockwise from outside. Vectorised numpy (timings: ``BENCHMARKS.md``, bench_export).

    Args:
        labels: ``(X, Y, Z)`` integer labels (uint8) on ``grid``.
        grid: the :class:`GridSpec` of ``labels`` (shape must match).

    Returns:
        A :class:`Mesh` with ``4 F`` vertices and ``2 F`` triangles for ``F`` exposed faces.
    """
    lab = np.asarray(labels)
    if tuple(lab.shape) != tuple(grid.shape):
        raise ValueError(f"labels of shape {lab.shape} do not match grid shape {grid.shape}")
    drawn = _drawn_mask(lab, include_noise)
    padded = np.pad(drawn, 1, constant_values=False)
    origin = np.asarray(grid.origin)
    vs = np.asarray(grid.voxel_size)
    verts, cols = [], []
    for axis, sign, corners in _FACES:
        shifted = np.roll(padded, -sign, axis=axis)[1:-1, 1:-1, 1:-1]
        exposed = drawn & ~shifted
        ijk = np.argwhere(exposed)
        if not len(ijk):
            continue
        v = (ijk[:, None, :] + corners[None, :, :]) * vs + origin  # (F, 4, 3)
        verts.append(v.reshape(-1, 3))
        cols.append(np.repeat(palette_colors(lab[exposed]), 4, axis=0))
    if not verts:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3)))
    vertices = np.concatenate(verts)
    nf = len(vertices) // 4
    base = (np.arange(nf) * 4)[:, None]
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
    return Mesh(vertices, tris.astype(np.int64), np.concatenate(cols))


def voxel_points(labels: np.ndarray, grid: GridSpec, include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(N, 3)`` and colours ``(N, 3)`` in [0, 1] of the drawn voxels (see :func:`voxel_mesh`)."""
    lab = np.asarray(labels)
    if tuple(lab.shape) != tuple(grid.shape):
        raise ValueError(f"labels of shape {lab.shape} do not match grid shape {grid.shape}")
    drawn = _drawn_mask(lab, include_noise)
    ijk = np.argwhere(drawn)
    pts = np.asarray(grid.origin) + (ijk + 0.5) * np.asarray(grid.voxel_size)
    return pts, palette_colors(lab[drawn])


def primitives_to_labels(
    sq,
    grid: GridSpec,
    min_opacity: float = 0.05,
    batch_index: int = 0,
    level: float = 0.5,
) -> np.ndarray:
    """Label volume ``(X, Y, Z)`` uint8 of the primitives' own ``q >= level`` regions.

    The picture-level counterpart of the meshes (not the mixture of docs/design.md §3.3, which lives in
    ``quadtk.ops``): a voxel centre inside at least one kept primitive's iso-surface gets the
    argmax class of the primitive with the largest ``opacity * q`` there, all others are 17
    (empty). Each primitive is evaluated only on the voxels of the axis-aligned box around its
    rotated iso-surface box.
    """
    arr, cls, idx = _select(sq, batch_index, min_opacity, False)
    origin = np.asarray(grid.origin)
    vs = np.asarray(grid.voxel_size)
    best = np.zeros(grid.shape, dtype=np.float64)
    labels = np.full(grid.shape, EMPTY, dtype=np.uint8)
    if not len(idx):
        return labels
    a = iso_semi_axes(arr["scales"][idx], arr["eps1"][idx], level)
    rot = quat_to_matrix_np(arr["quats"][idx])
    half = np.abs(rot) @ a[:, :, None]  # (K, 3, 1): world half-extent of the rotated box
    half = half[:, :, 0]
    means = arr["means"][idx]
    lo = np.floor((means - half - origin) / vs - 0.5).astype(np.int64)
    hi = np.ceil((means + half - origin) / vs - 0.5).astype(np.int64)
    lo = np.clip(lo, 0, np.asarray(grid.shape) - 1)
    hi = np.clip(hi, 0, np.asarray(grid.shape) - 1)
    f_iso = -2.0 * math.log(level)
    for r, p in enumerate(idx):
        if np.any(hi[r] < lo[r]):
            continue
        ii, jj, kk = (np.arange(lo[r][d], hi[r][d] + 1) for d in range(3))
        if not (len(ii) and len(jj) and len(kk)):
            continue
        centres = np.stack(np.meshgrid(ii, jj, kk, indexing="ij"), -1) * vs + origin + 0.5 * vs
        t = (centres - means[r]) @ rot[r]  # R^T (x - m) as row vectors
        f = inside_outside(t, arr["scales"][p], arr["eps1"][p], arr["eps2"][p])
        w = arr["opacity"][p] * np.exp(-0.5 * f)
        inside = f <= f_iso
        sl = (slice(lo[r][0], hi[r][0] + 1), slice(lo[r][1], hi[r][1] + 1), slice(lo[r][2], hi[r][2] + 1))
        cur = best[sl]
        take = inside & (w > cur)
        cur[take] = w[take]
        labels[sl][take] = cls[p]
    return labels
