"""A Taichi ray caster that draws camera images of a semantic voxel scene.

Every pixel shoots one ray through its centre (see :mod:`quadtk.data.cameras` for the pixel
convention) and walks the voxel grid with a 3D DDA (Amanatides & Woo): it visits, in order,
every voxel the ray passes through and stops at the first one whose label is not 17 (empty).
The pixel then gets

* the class colour (:data:`quadtk.core.classes.PALETTE`; noise, whose palette entry is black,
  is drawn dark grey), times a deterministic **texture**: a per-voxel hash mixed with a finer
  hash on a 1/``texture_scale`` m lattice of the hit point, with a per-class amplitude
  (vegetation and terrain rough, roads smooth);
* **Lambertian shading** by the normal of the face the ray entered through
  (``ambient + (1 - ambient) max(0, n . sun)``);
* **distance fog**: ``colour <- mix(colour, fog, 1 - exp(-distance / fog_distance))``.

A ray that leaves the grid without a hit shows the **sky** (a gradient from the horizon
colour to the zenith colour with the ray's elevation) when it points up, and the **ground
colour** (fogged by the distance to the ground plane) when it points down. Appearance thus
carries class (colour and texture) and depth (fog, perspective) cues.

The caster can also return the class of the voxel each pixel hit and its depth along the
optical axis, which makes the camera model testable exactly.

Taichi is initialised through :func:`quadtk.ops.runtime.ensure` ("cpu"); the kernel is built
on first use and cached. Work is one independent thread per pixel, so results are
deterministic (bit-identical for identical inputs on one machine).
"""

# (no `from __future__ import annotations`: Taichi reads the annotations as objects)

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..core.classes import EMPTY, NUM_CLASSES, PALETTE
from ..core.grid import GridSpec
from .cameras import Camera

if TYPE_CHECKING:
    from ..core.views import Views

#: Rays per pixel row of the DDA are bounded by this many voxel steps beyond X + Y + Z.
_STEP_SLACK = 4

#: Texture amplitude per class (0..17) used unless :class:`RenderStyle` overrides it.
DEFAULT_TEXTURE: tuple[float, ...] = (
    0.10,  # noise
    0.12, 0.10, 0.08, 0.08, 0.10, 0.10, 0.12, 0.10, 0.10, 0.08,  # objects 1..10
    0.07,  # driveable_surface
    0.12,  # other_flat
    0.10,  # sidewalk
    0.28,  # terrain
    0.15,  # manmade
    0.35,  # vegetation
    0.0,  # empty (never drawn)
)

#: Colour used for noise voxels (class 0), whose palette entry is black.
NOISE_COLOUR: tuple[int, int, int] = (80, 80, 80)


@dataclass(frozen=True)
class RenderStyle:
    """Appearance settings of :func:`raycast` (colours are RGB in [0, 1] unless noted).

    Attributes:
        sun_direction: direction towards the light in the LiDAR frame (normalised on use).
        ambient: share of light that reaches faces turned away from the sun.
        fog_distance: metres at which fog covers 1 - 1/e of the colour.
        fog_colour: colour of the fog (defaults to the sky's horizon colour).
        sky_zenith: sky colour straight up.
        ground_colour: colour of the ground plane beyond the grid.
        texture_scale: texture lattice cells per metre.
        texture: per-class texture amplitude (18 values); 0 draws flat colours.
        noise_colour: RGB 0..255 colour of class 0.
    """

    sun_direction: tuple[float, float, float] = (0.35, 0.25, 0.9)
    ambient: float = 0.5
    fog_distance: float = 70.0
    fog_colour: tuple[float, float, float] = (0.80, 0.84, 0.88)
    sky_zenith: tuple[float, float, float] = (0.38, 0.56, 0.84)
    ground_colour: tuple[float, float, float] = (0.42, 0.41, 0.39)
    texture_scale: float = 8.0
    texture: tuple[float, ...] = field(default=DEFAULT_TEXTURE)
    noise_colour: tuple[int, int, int] = NOISE_COLOUR

    def __post_init__(self) -> None:
        if len(self.texture) != NUM_CLASSES:
            raise ValueError(f"RenderStyle.texture needs {NUM_CLASSES} values, got {len(self.texture)}")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError(f"RenderStyle.ambient must be in [0, 1], got {self.ambient}")
        if not self.fog_distance > 0:
            raise ValueError(f"RenderStyle.fog_distance must be positive, got {self.fog_distance}")
        if not self.texture_scale > 0:
            raise ValueError(f"RenderStyle.texture_scale must be positive, got {self.texture_scale}")
        if np.linalg.norm(self.sun_direction) == 0:
            raise ValueError("RenderStyle.sun_direction must not be zero")

    def class_colours(self) -> np.ndarray:
        """``float32 (18, 3)`` colours in [0, 1] of the classes as drawn."""
        pal = np.asarray(PALETTE, dtype=np.float32) / 255.0
        pal[0] = np.asarray(self.noise_colour, dtype=np.float32) / 255.0
        return pal


@dataclass
class RenderResult:
    """Images of one scene from several cameras.

    Attributes:
        images: ``uint8 (N, H, W, 3)`` RGB images, in camera order.
        classes: ``int16 (N, H, W)`` label of the voxel each pixel's ray hit, -1 where it hit
            nothing (sky or the ground plane beyond the grid).
        depth: ``float32 (N, H, W)`` depth of the hit along the optical axis (metres; the z of
            the hit point in camera coordinates), ``inf`` where nothing was hit.
        names: camera names.
    """

    images: np.ndarray
    classes: np.ndarray
    depth: np.ndarray
    names: tuple[str, ...]


@lru_cache(maxsize=None)
def _kernel():
    """Build the ray-casting kernel (after ``ti.init``)."""
    import taichi as ti

    f32 = ti.f32

    @ti.func
    def hash3(a, b, c):
        """A 32-bit integer hash of three ints -> float in [0, 1)."""
        h = ti.cast(a, ti.u32) * ti.u32(73856093)
        h ^= ti.cast(b, ti.u32) * ti.u32(19349663)
        h ^= ti.cast(c, ti.u32) * ti.u32(83492791)
        h ^= h >> ti.u32(16)
        h *= ti.u32(0x7FEB352D)
        h ^= h >> ti.u32(15)
        h *= ti.u32(0x846CA68B)
        h ^= h >> ti.u32(16)
        return ti.cast(h & ti.u32(0xFFFFFF), f32) / 16777216.0

    @ti.func
    def walk(labels: ti.template(), o, d, lo, hi, vs, visible: ti.template(), mark: ti.template()):
        """3D DDA of the ray ``o + t d`` through the grid: ``(hit, label, entry axis, t, ix, iy, iz)``
        of the first non-empty voxel; with ``mark``, ``visible`` gets 1 in every voxel visited up to
        and including it."""
        X = labels.shape[0]
        Y = labels.shape[1]
        Z = labels.shape[2]
        max_steps = X + Y + Z + _STEP_SLACK
        vx = vs[0]
        vy = vs[1]
        vz = vs[2]
        # clip the ray to the grid box (slab test)
        t0 = 0.0
        t1 = 1e30
        enter = -1
        for a in ti.static(range(3)):
            if ti.abs(d[a]) > 1e-12:
                ta = (lo[a] - o[a]) / d[a]
                tb = (hi[a] - o[a]) / d[a]
                tn = ti.min(ta, tb)
                if tn > t0:
                    t0 = tn
                    enter = a
                t1 = ti.min(t1, ti.max(ta, tb))
            elif o[a] < lo[a] or o[a] >= hi[a]:
                t1 = -1.0
        hit = 0
        lab = 0
        axis = enter
        t = t0
        ix = 0
        iy = 0
        iz = 0
        if t0 < t1:
            p = (o + t0 * d - lo) / vs
            ix = ti.min(ti.max(ti.cast(ti.floor(p[0]), ti.i32), 0), X - 1)
            iy = ti.min(ti.max(ti.cast(ti.floor(p[1]), ti.i32), 0), Y - 1)
            iz = ti.min(ti.max(ti.cast(ti.floor(p[2]), ti.i32), 0), Z - 1)
            stx = 1 if d[0] > 0 else -1
            sty = 1 if d[1] > 0 else -1
            stz = 1 if d[2] > 0 else -1
            big = 1e30
            tmx = big
            tmy = big
            tmz = big
            tdx = big
            tdy = big
            tdz = big
            if ti.abs(d[0]) > 1e-12:
                tmx = (lo[0] + (ix + (1 if d[0] > 0 else 0)) * vx - o[0]) / d[0]
                tdx = vx / ti.abs(d[0])
            if ti.abs(d[1]) > 1e-12:
                tmy = (lo[1] + (iy + (1 if d[1] > 0 else 0)) * vy - o[1]) / d[1]
                tdy = vy / ti.abs(d[1])
            if ti.abs(d[2]) > 1e-12:
                tmz = (lo[2] + (iz + (1 if d[2] > 0 else 0)) * vz - o[2]) / d[2]
                tdz = vz / ti.abs(d[2])
            for _ in range(max_steps):
                if ti.static(mark):
                    visible[ix, iy, iz] = ti.u8(1)
                lv = ti.cast(labels[ix, iy, iz], ti.i32)
                if lv != EMPTY:
                    hit = 1
                    lab = lv
                    break
                if tmx <= tmy and tmx <= tmz:
                    t = tmx
                    ix += stx
                    tmx += tdx
                    axis = 0
                elif tmy <= tmz:
                    t = tmy
                    iy += sty
                    tmy += tdy
                    axis = 1
                else:
                    t = tmz
                    iz += stz
                    tmz += tdz
                    axis = 2
                if ix < 0 or ix >= X or iy < 0 or iy >= Y or iz < 0 or iz >= Z or t > t1:
                    break
        return hit, lab, axis, t, ix, iy, iz

    @ti.kernel
    def cast(
        labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
        colours: ti.types.ndarray(dtype=f32, ndim=2),
        texture: ti.types.ndarray(dtype=f32, ndim=1),
        cams: ti.types.ndarray(dtype=f32, ndim=2),
        image: ti.types.ndarray(dtype=ti.u8, ndim=4),
        classes: ti.types.ndarray(dtype=ti.i16, ndim=3),
        depth: ti.types.ndarray(dtype=f32, ndim=3),
        ox: f32, oy: f32, oz: f32, vx: f32, vy: f32, vz: f32,
        ground_h: f32,
        sx: f32, sy: f32, sz: f32, ambient: f32,
        fog_dist: f32, fr: f32, fg: f32, fb: f32,
        zr: f32, zg: f32, zb: f32,
        gr: f32, gg: f32, gb: f32,
        tex_scale: f32,
    ):
        N = image.shape[0]
        H = image.shape[1]
        W = image.shape[2]
        X = labels.shape[0]
        Y = labels.shape[1]
        Z = labels.shape[2]
        lo = ti.Vector([ox, oy, oz])
        vs = ti.Vector([vx, vy, vz])
        hi = lo + vs * ti.Vector([X, Y, Z])
        sun = ti.Vector([sx, sy, sz])
        fog = ti.Vector([fr, fg, fb])
        for n, i, j in ti.ndrange(N, H, W):
            o = ti.Vector([cams[n, 0], cams[n, 1], cams[n, 2]])
            u = j + 0.5
            v = i + 0.5
            # ray direction with unit optical-axis component: the ray parameter is the depth
            d = ti.Vector([
                cams[n, 3] * u + cams[n, 4] * v + cams[n, 5],
                cams[n, 6] * u + cams[n, 7] * v + cams[n, 8],
                cams[n, 9] * u + cams[n, 10] * v + cams[n, 11],
            ])
            dn = d.norm()
            hit, lab, axis, t, ix, iy, iz = walk(labels, o, d, lo, hi, vs, classes, False)
            col = ti.Vector([0.0, 0.0, 0.0])
            if hit == 1:
                nrm = ti.Vector([0.0, 0.0, 1.0])  # a ray starting inside a voxel: lit from above
                if axis == 0:
                    nrm = ti.Vector([-1.0 if d[0] > 0 else 1.0, 0.0, 0.0])
                elif axis == 1:
                    nrm = ti.Vector([0.0, -1.0 if d[1] > 0 else 1.0, 0.0])
                elif axis == 2:
                    nrm = ti.Vector([0.0, 0.0, -1.0 if d[2] > 0 else 1.0])
                hp = o + t * d - 1e-3 * nrm  # just inside the hit voxel
                q = ti.floor(hp * tex_scale)
                h1 = hash3(ix, iy, iz + 7919 * lab)
                h2 = hash3(ti.cast(q[0], ti.i32), ti.cast(q[1], ti.i32), ti.cast(q[2], ti.i32))
                amp = texture[lab]
                tex = 1.0 + amp * (0.7 * (2.0 * h1 - 1.0) + 0.6 * (2.0 * h2 - 1.0))
                shade = ambient + (1.0 - ambient) * ti.max(0.0, nrm.dot(sun))
                base = ti.Vector([colours[lab, 0], colours[lab, 1], colours[lab, 2]])
                f = 1.0 - ti.exp(-t * dn / fog_dist)
                col = base * (tex * shade) * (1.0 - f) + fog * f
                classes[n, i, j] = ti.cast(lab, ti.i16)
                depth[n, i, j] = t
            else:
                elev = d[2] / dn
                if elev > 0:
                    w = ti.sqrt(elev)
                    col = fog * (1.0 - w) + ti.Vector([zr, zg, zb]) * w
                elif d[2] < 0 and o[2] > ground_h:
                    tg = (ground_h - o[2]) / d[2]
                    f = 1.0 - ti.exp(-tg * dn / fog_dist)
                    col = ti.Vector([gr, gg, gb]) * (1.0 - f) + fog * f
                else:
                    col = fog
                classes[n, i, j] = ti.cast(-1, ti.i16)
                depth[n, i, j] = -1.0
            for c in ti.static(range(3)):
                image[n, i, j, c] = ti.cast(ti.min(ti.max(col[c] * 255.0 + 0.5, 0.0), 255.0), ti.u8)

    @ti.kernel
    def trace(
        labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
        rays: ti.types.ndarray(dtype=f32, ndim=2),
        classes: ti.types.ndarray(dtype=ti.i16, ndim=1),
        depth: ti.types.ndarray(dtype=f32, ndim=1),
        visible: ti.types.ndarray(dtype=ti.u8, ndim=3),
        ox: f32, oy: f32, oz: f32, vx: f32, vy: f32, vz: f32,
        mark: ti.template(),
    ):
        lo = ti.Vector([ox, oy, oz])
        vs = ti.Vector([vx, vy, vz])
        hi = lo + vs * ti.Vector([labels.shape[0], labels.shape[1], labels.shape[2]])
        for r in range(rays.shape[0]):
            o = ti.Vector([rays[r, 0], rays[r, 1], rays[r, 2]])
            d = ti.Vector([rays[r, 3], rays[r, 4], rays[r, 5]])
            hit, lab, axis, t, ix, iy, iz = walk(labels, o, d, lo, hi, vs, visible, mark)
            classes[r] = ti.cast(lab if hit == 1 else -1, ti.i16)
            depth[r] = t if hit == 1 else -1.0

    return cast, trace


def camera_table(cameras: Sequence[Camera]) -> np.ndarray:
    """``float32 (N, 12)`` per camera: centre (3) and ``M = R K^-1`` row-major (9).

    ``M @ [u, v, 1]`` is the direction, in the LiDAR frame, of the ray through pixel
    coordinates ``(u, v)``, scaled so that its optical-axis component is 1.
    """
    rows = []
    for cam in cameras:
        M = cam.rotation @ np.linalg.inv(cam.intrinsic)
        rows.append(np.concatenate([cam.translation, M.reshape(9)]))
    return np.ascontiguousarray(np.stack(rows), dtype=np.float32)


def default_ground_height(grid: GridSpec) -> float:
    """Top of the generator's ground layer on ``grid`` (-1.5 m on SurroundOcc), else its floor."""
    from .scenes import resolve_ground

    try:
        _, k = resolve_ground(grid)
    except ValueError:
        return grid.origin[2]
    return grid.origin[2] + (k + 1) * grid.voxel_size[2]


def raycast(
    labels: np.ndarray,
    grid: GridSpec,
    cameras: Sequence[Camera],
    style: RenderStyle | None = None,
    ground_height: float | None = None,
) -> RenderResult:
    """Render the voxel scene ``labels`` from each camera.

    Args:
        labels: integer ``(X, Y, Z)`` labels 0..17 on ``grid`` (17 = empty; others are drawn).
        grid: the grid of ``labels``; cameras are posed in the same (LiDAR) frame.
        cameras: cameras of one image size (``height x width``).
        style: appearance (default :class:`RenderStyle`).
        ground_height: z (m) of the ground plane seen beyond the grid; default
            :func:`default_ground_height`.

    Returns:
        :class:`RenderResult` with ``uint8 (N, H, W, 3)`` images, ``int16 (N, H, W)`` hit
        classes and ``float32 (N, H, W)`` depths.

    Example:
        >>> from quadtk.data.cameras import nuscenes_rig          # doctest: +SKIP
        >>> from quadtk.data.scenes import build_scene
        >>> scene = build_scene(0)
        >>> out = raycast(scene.labels, scene.grid, nuscenes_rig(224, 400))
        >>> out.images.shape
        (6, 224, 400, 3)
    """
    from ..ops.runtime import ensure

    style = RenderStyle() if style is None else style
    labels = np.asarray(labels)
    if labels.shape != tuple(grid.shape):
        raise ValueError(f"labels have shape {labels.shape}, the grid {grid.shape}")
    if labels.dtype.kind not in "iu" or (labels.size and (labels.min() < 0 or labels.max() >= NUM_CLASSES)):
        raise ValueError(f"labels must be integers in 0..{NUM_CLASSES - 1}")
    cameras = list(cameras)
    if not cameras:
        raise ValueError("need at least one camera")
    H, W = cameras[0].height, cameras[0].width
    if any((c.height, c.width) != (H, W) for c in cameras):
        raise ValueError("all cameras of one raycast call must share an image size")
    gh = default_ground_height(grid) if ground_height is None else float(ground_height)

    ensure("cpu")
    kernel = _kernel()[0]
    lab = np.ascontiguousarray(labels, dtype=np.uint8)
    n = len(cameras)
    image = np.zeros((n, H, W, 3), dtype=np.uint8)
    classes = np.zeros((n, H, W), dtype=np.int16)
    depth = np.zeros((n, H, W), dtype=np.float32)
    sun = np.asarray(style.sun_direction, dtype=np.float64)
    sun = sun / np.linalg.norm(sun)
    kernel(
        lab, style.class_colours(), np.asarray(style.texture, dtype=np.float32), camera_table(cameras),
        image, classes, depth,
        *grid.origin, *grid.voxel_size, gh,
        *sun, style.ambient, style.fog_distance, *style.fog_colour, *style.sky_zenith, *style.ground_colour,
        style.texture_scale,
    )
    depth[classes < 0] = math.inf
    return RenderResult(image, classes, depth, tuple(c.name for c in cameras))


def trace_rays(labels: np.ndarray, grid: GridSpec, origins: np.ndarray, dirs: np.ndarray,
               visibility: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """First hits of arbitrary rays ``origins + t dirs`` through ``labels``, with the same exact
    DDA as :func:`raycast`.

    Args:
        labels: integer ``(X, Y, Z)`` labels 0..17 on ``grid``.
        origins, dirs: ``(R, 3)`` ray origins and directions in the grid's frame (``t`` is in
            units of ``dirs``: with directions scaled to a unit optical-axis component, the depth).
        visibility: also return the voxels some ray visits up to and including its first hit.
    Returns:
        ``classes int16 (R,)`` (-1: no hit), ``depth float32 (R,)`` (the ``t`` where the ray
        enters the hit voxel; ``inf`` for no hit) and ``visible bool (X, Y, Z)`` or None.
    """
    from ..ops.runtime import ensure

    labels = np.asarray(labels)
    if labels.shape != tuple(grid.shape):
        raise ValueError(f"labels have shape {labels.shape}, the grid {grid.shape}")
    rays = np.ascontiguousarray(np.concatenate([np.asarray(origins, np.float32).reshape(-1, 3),
                                                np.asarray(dirs, np.float32).reshape(-1, 3)], 1))
    ensure("cpu")
    trace = _kernel()[1]
    R = rays.shape[0]
    classes = np.zeros(R, dtype=np.int16)
    depth = np.zeros(R, dtype=np.float32)
    visible = np.zeros(labels.shape if visibility else (1, 1, 1), dtype=np.uint8)
    if R:
        trace(np.ascontiguousarray(labels, dtype=np.uint8), rays, classes, depth, visible, *grid.origin,
              *grid.voxel_size, visibility)
    depth[classes < 0] = math.inf
    return classes, depth, (visible.astype(bool) if visibility else None)


def camera_visibility(labels, grid: GridSpec, views: "Views", ray_hw: tuple[int, int] | None = None) -> np.ndarray:
    """``bool (B, X, Y, Z)``: voxels some camera ray reaches at or before its first hit
    (:func:`quadtk.core.rays.visibility_mask`, traced with the exact DDA of :func:`trace_rays`).

    Args:
        labels: ``(B, X, Y, Z)`` labels (array or tensor) on ``grid``.
        views: the scenes' cameras and image size (:class:`quadtk.core.views.Views`); ray_hw:
            rays per camera (default one per pixel).
    """
    import torch

    from ..core.rays import ray_grid

    lab = np.asarray(labels.cpu() if isinstance(labels, torch.Tensor) else labels)
    views = views.to("cpu")
    centres, dirs = ray_grid(views, ray_hw or views.image_hw)
    out = np.zeros(lab.shape, dtype=bool)
    for b in range(lab.shape[0]):
        o = centres[b][:, None, None, :].expand_as(dirs[b]).reshape(-1, 3).numpy()
        _, _, vis = trace_rays(lab[b], grid, o, dirs[b].reshape(-1, 3).numpy(), visibility=True)
        out[b] = vis
    return out


__all__ = ["DEFAULT_TEXTURE", "NOISE_COLOUR", "RenderResult", "RenderStyle", "camera_table", "camera_visibility",
           "default_ground_height", "raycast", "trace_rays"]
