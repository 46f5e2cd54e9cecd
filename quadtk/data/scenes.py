"""Seeded procedural driving scenes: nuScenes-like semantic occupancy grids without a dataset.

:func:`generate_scene` lays out a street scene around the ego vehicle and rasterises it into a
dense ``uint8`` label volume of shape ``grid.shape`` = ``(X, Y, Z)``, indexed ``[x, y, z]``, in
the quadtk class table (0 noise, 1..16 semantic classes, 17 empty; :mod:`quadtk.core.classes`).

Layout (all sizes in metres, so any :class:`~quadtk.core.grid.GridSpec` works):

* **Frame and ground.** The ego vehicle is at the origin, facing along the main road. The ground
  plane is at ``z = -1.84 m`` when the grid's z range contains it (the LiDAR frame of SurroundOcc:
  the nuScenes top LiDAR is mounted about 1.84 m above the road), otherwise at ``z = 0`` (the ego
  frame of Occ3D); :attr:`SceneConfig.ground_z` overrides both. The *ground layer* is the voxel
  layer containing that plane: index ``floor((ground_z - z_min) / vz)``, i.e. **6** on the
  SurroundOcc grid (z in [-2.0, -1.5) m) and 2 on the Occ3D grid. The ground slab is
  :attr:`SceneConfig.ground_layers` voxels thick ending at that layer; objects start on the layer
  above it.
* **Roads.** A main road through the ego position (1-2 lanes per direction, optional median
  of other_flat or terrain) and, usually, a crossing road (a four-way or T junction). Roads are
  driveable_surface, flat; lane markings are not a class. Sidewalk strips line every road and
  are raised by :attr:`SceneConfig.kerb_layers` voxels (the kerb).
* **Blocks.** Everything else starts as terrain; parking lots (other_flat) sit behind the
  sidewalks; buildings (manmade, rectangular or L-shaped footprints, varied heights, clipped at
  the grid top) and walls stand on terrain; poles, street lights with signs and traffic lights
  with arms over the road stand on the sidewalk.
* **Vegetation.** Street trees (1-voxel trunk + irregular ellipsoidal crown) on the sidewalks,
  clusters of park trees and bushes on terrain, hedges along the sidewalks.
* **Traffic.** Cars, trucks, buses, truck + trailer combinations, motorcycles and bicycles in the
  lanes with headings along the lane (rounded boxes of realistic size; cars have a narrower
  cabin); cars parked at the kerb and in the parking lots; a road-works zone with a
  construction vehicle, a line of traffic cones and a barrier; rows of barriers along road
  edges; pedestrians on the sidewalks.
* **Noise.** A small fraction (:attr:`SceneConfig.noise_fraction`, default 0.1 % of the
  occupied voxels) of static-surface voxels is relabelled 0 (noise), like the mislabelled
  LiDAR returns of real ground truth.

Named layouts (:data:`LAYOUTS`, :func:`layout`): ``default`` is the busy street above, the one
every synthetic training split uses; ``boulevard`` is a layout the default never makes — a wide
avenue (3-4 lanes per direction, always a median and a crossing road, 5-7 m sidewalks) with
busier traffic (more cars and pedestrians), fewer park trees and the buildings further from the
ego (the road takes their room) — for scoring a network trained on
the default on streets laid out otherwise (the layout-shift split, ``quadtk synth --layout``).

Object counts in :class:`SceneConfig` are for the 100 m x 100 m SurroundOcc area and scale
with the grid's ground area. Everything is drawn from ``numpy.random.default_rng(seed)``, so the
same seed gives the same volume bit for bit (for a given numpy version). Generation times:
``BENCHMARKS.md`` (bench_synth).

Example:
    >>> from quadtk.core import GridSpec
    >>> from quadtk.data.scenes import generate_scene
    >>> from quadtk.io import OccupancyGrid
    >>> labels = generate_scene(0)
    >>> labels.shape, labels.dtype
    ((200, 200, 16), dtype('uint8'))
    >>> OccupancyGrid(labels, GridSpec.surroundocc()).to_sparse().shape[1]  # SurroundOcc rows
    4
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from functools import partial
from typing import Callable

import numpy as np

from ..core.classes import CLASS_NAMES, EMPTY, NOISE
from ..core.grid import GridSpec

_C = {name: i for i, name in enumerate(CLASS_NAMES)}
BARRIER = _C["barrier"]
BICYCLE = _C["bicycle"]
BUS = _C["bus"]
CAR = _C["car"]
CONSTRUCTION_VEHICLE = _C["construction_vehicle"]
MOTORCYCLE = _C["motorcycle"]
PEDESTRIAN = _C["pedestrian"]
TRAFFIC_CONE = _C["traffic_cone"]
TRAILER = _C["trailer"]
TRUCK = _C["truck"]
DRIVEABLE = _C["driveable_surface"]
OTHER_FLAT = _C["other_flat"]
SIDEWALK = _C["sidewalk"]
TERRAIN = _C["terrain"]
MANMADE = _C["manmade"]
VEGETATION = _C["vegetation"]

#: Classes that form the ground slab.
GROUND_CLASSES: tuple[int, ...] = (DRIVEABLE, OTHER_FLAT, SIDEWALK, TERRAIN)
#: Classes of movable objects that drive on roads.
VEHICLE_CLASSES: tuple[int, ...] = (BICYCLE, BUS, CAR, CONSTRUCTION_VEHICLE, MOTORCYCLE, TRAILER, TRUCK)

#: Ground height (m) in the LiDAR frame of SurroundOcc / nuScenes (LiDAR about 1.84 m up).
LIDAR_FRAME_GROUND_Z = -1.84
#: Ground height (m) in the ego frame of Occ3D.
EGO_FRAME_GROUND_Z = 0.0

_REFERENCE_AREA_M2 = 100.0 * 100.0  # counts in SceneConfig are per SurroundOcc-sized area


# (length, width, height) ranges in metres of the vehicles the generator places
VEHICLE_SIZES = {
    CAR: ((4.1, 5.0), (1.75, 2.0), (1.45, 1.9)),
    TRUCK: ((6.5, 10.0), (2.3, 2.6), (2.8, 3.6)),
    BUS: ((11.0, 13.0), (2.5, 2.7), (3.0, 3.4)),
    TRAILER: ((10.0, 13.0), (2.4, 2.6), (3.4, 4.0)),
    CONSTRUCTION_VEHICLE: ((5.5, 7.0), (2.5, 3.0), (2.8, 3.4)),
    MOTORCYCLE: ((1.9, 2.3), (0.7, 0.9), (1.3, 1.6)),
    BICYCLE: ((1.6, 1.8), (0.55, 0.7), (1.1, 1.3)),
}

# attempts the generator makes at each object before it gives up on it (pick a spot, check it is
# free, place); for the kinds placed in groups (one attempt may place several), attempts per
# wanted object, shared by the whole group budget
PLACEMENT_TRIES = {
    "parking_lot": 40,
    "building": 40,
    "wall": 30,
    "street_furniture": 30,
    "truck_trailer": 60,
    "vehicle": 40,
    "parked_car": 30,
    "roadworks": 40,
    "barrier_row": 30,
    "street_tree": 20,
    "hedge": 30,
    # in groups
    "cones": 20,
    "park_trees": 30,
    "bushes": 20,
    "pedestrians": 20,
}


# ---------------------------------------------------------------------------------------------
# configuration and results
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneConfig:
    """Knobs of the procedural scene generator; the defaults give a busy urban street.

    Counts are for a 100 m x 100 m area (the SurroundOcc grid) and scale linearly with the
    grid's ground area (a positive count never rounds below 1). Lengths are in metres.

    Attributes:
        ground_z: height of the ground plane; ``None`` picks -1.84 m (LiDAR frame) if the grid's
            z range contains it with room above, else 0.0 m (ego frame, Occ3D).
        ground_layers: thickness of the ground slab in voxels (1 or 2 is realistic).
        kerb_layers: how many voxels the sidewalks are raised above the road.
        lane_width: width of one lane.
        lanes_per_direction: inclusive range of lanes per direction on the main road.
        median_probability: chance that the main road has a median strip.
        crossing_road_probability: chance of a crossing road (a four-way or T junction).
        sidewalk_width: range of sidewalk widths.
        hollow_buildings: buildings are one-voxel facades plus a roof, with unobserved (empty)
            insides, like LiDAR-reconstructed ground truth; False fills them solid.
        noise_fraction: fraction of occupied voxels relabelled noise (class 0).
        Others: numbers of each kind of object (see the module docstring).
    """

    ground_z: float | None = None
    ground_layers: int = 1
    kerb_layers: int = 1
    lane_width: float = 3.5
    lanes_per_direction: tuple[int, int] = (1, 2)
    median_probability: float = 0.4
    crossing_road_probability: float = 0.8
    sidewalk_width: tuple[float, float] = (2.5, 4.5)
    buildings: int = 18
    hollow_buildings: bool = True
    parking_lots: int = 2
    walls: int = 4
    street_lights: int = 10
    signs: int = 5
    street_trees: int = 24
    park_trees: int = 30
    hedges: int = 8
    bushes: int = 14
    cars: int = 16
    parked_cars: int = 8
    trucks: int = 2
    buses: int = 1
    trailers: int = 1
    construction_vehicles: int = 1
    motorcycles: int = 2
    bicycles: int = 3
    pedestrians: int = 18
    traffic_cones: int = 6
    barrier_rows: int = 2
    noise_fraction: float = 0.001

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int) and not isinstance(v, bool) and v < 0:
                raise ValueError(f"SceneConfig.{f.name} must be >= 0, got {v}")
        if self.ground_layers < 1:
            raise ValueError(f"SceneConfig.ground_layers must be >= 1, got {self.ground_layers}")
        if not (0.0 <= self.noise_fraction < 0.5):
            raise ValueError(f"SceneConfig.noise_fraction must be in [0, 0.5), got {self.noise_fraction}")
        for name in ("median_probability", "crossing_road_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SceneConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        lo, hi = self.lanes_per_direction
        if not 1 <= lo <= hi:
            raise ValueError(f"SceneConfig.lanes_per_direction must be 1 <= lo <= hi, got {(lo, hi)}")
        if not (self.lane_width > 0 and 0 < self.sidewalk_width[0] <= self.sidewalk_width[1]):
            raise ValueError("SceneConfig.lane_width and sidewalk_width must be positive ranges")


# Named generator settings (module docstring). "boulevard" differs from "default" where the
# default's ranges never reach: lanes (3-4 per direction against 1-2), sidewalks (5-7 m against
# 2.5-4.5), a median and a crossing road every time, and what stands beside the road.
LAYOUTS: dict[str, SceneConfig] = {
    "default": SceneConfig(),
    "boulevard": SceneConfig(lanes_per_direction=(3, 4), median_probability=1.0, crossing_road_probability=1.0,
                             sidewalk_width=(5.0, 7.0), buildings=28, street_trees=36, park_trees=8, hedges=4,
                             bushes=6, cars=28, parked_cars=14, pedestrians=30),
}


def layout(name: str) -> SceneConfig:
    """The generator settings of the named layout (:data:`LAYOUTS`).

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    if name not in LAYOUTS:
        raise ValueError(f"unknown scene layout {name!r}; known: {', '.join(LAYOUTS)}")
    return LAYOUTS[name]


@dataclass(frozen=True)
class Road:
    """A straight road: centre line through ``point`` with heading ``theta`` (rad from +x).

    ``perp`` is the signed distance to the left of the centre line, ``along`` the coordinate
    along it; the road covers ``|perp| <= half_width`` for ``along`` in ``[s_min, s_max]``.
    Lanes with ``perp < 0`` drive along ``theta``, the others along ``theta + pi``.
    """

    point: tuple[float, float]
    theta: float
    lanes_per_direction: int
    lane_width: float
    median_half_width: float
    sidewalk_width: float
    s_min: float = -math.inf
    s_max: float = math.inf

    @property
    def half_width(self) -> float:
        return self.median_half_width + self.lanes_per_direction * self.lane_width

    def perp(self, x, y):
        return -(x - self.point[0]) * math.sin(self.theta) + (y - self.point[1]) * math.cos(self.theta)

    def along(self, x, y):
        return (x - self.point[0]) * math.cos(self.theta) + (y - self.point[1]) * math.sin(self.theta)

    def at(self, s: float, d: float) -> tuple[float, float]:
        """World (x, y) of along-coordinate ``s`` and signed offset ``d``."""
        c, si = math.cos(self.theta), math.sin(self.theta)
        return self.point[0] + s * c - d * si, self.point[1] + s * si + d * c

    def lanes(self) -> list[tuple[float, float]]:
        """``(offset, heading)`` of every lane centre."""
        out = []
        for i in range(self.lanes_per_direction):
            off = self.median_half_width + (i + 0.5) * self.lane_width
            out.append((-off, self.theta))
            out.append((off, self.theta + math.pi))
        return out


@dataclass(frozen=True)
class SceneObject:
    """One placed object: class ``label``, footprint centre ``(x, y)`` (m), ``size`` =
    (length along ``yaw``, width, height) in metres, ``yaw`` in radians from +x, and the z index
    of its lowest voxel ``base_layer``."""

    label: int
    center: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float
    base_layer: int


@dataclass
class Scene:
    """A generated scene: the label volume and how it was laid out.

    Attributes:
        labels: ``uint8 (X, Y, Z)`` labels in 0..17.
        grid: the grid the labels live on.
        ground_z: height of the ground plane (m).
        ground_layer: z index of the top layer of the ground slab (the layer containing
            ``ground_z``); objects on the road start at ``ground_layer + 1``.
        roads: the road network (the main road first).
        objects: every placed object except ground, trees, hedges and bushes.
    """

    labels: np.ndarray
    grid: GridSpec
    ground_z: float
    ground_layer: int
    roads: list[Road] = field(default_factory=list)
    objects: list[SceneObject] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
def build_scene(seed: int, grid: GridSpec | None = None, config: SceneConfig | None = None) -> Scene:
    """Generate a scene with its layout (roads, object list); see :func:`generate_scene`."""
    grid = GridSpec.surroundocc() if grid is None else grid
    config = SceneConfig() if config is None else config
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return _Builder(int(seed), grid, config).build()


def generate_scene(seed: int, grid: GridSpec | None = None, config: SceneConfig | None = None) -> np.ndarray:
    """A seeded nuScenes-like semantic occupancy volume.

    Args:
        seed: non-negative integer; the same seed (and grid, config) gives an identical array.
        grid: the voxel grid (default :meth:`GridSpec.surroundocc`, 200x200x16 at 0.5 m).
        config: generator settings (default :class:`SceneConfig`).

    Returns:
        ``np.uint8`` array of shape ``grid.shape`` (X, Y, Z), indexed ``[x, y, z]``, with labels
        0 (noise), 1..16 (classes) and 17 (empty).
    """
    return build_scene(seed, grid, config).labels


def default_scene() -> tuple[np.ndarray, GridSpec]:
    """The built-in scene ``quadtk fit`` uses without input: seed 0 on the SurroundOcc grid.

    Returns:
        ``(labels, grid)`` with ``labels`` ``uint8 (200, 200, 16)``.
    """
    grid = GridSpec.surroundocc()
    return generate_scene(0, grid), grid


def resolve_ground(grid: GridSpec, ground_z: float | None = None) -> tuple[float, int]:
    """Ground height and the z index of the layer containing it for ``grid``.

    ``ground_z=None`` picks the LiDAR-frame height -1.84 m if the grid has it with at least one
    layer above, else the ego-frame height 0 m. Raises ``ValueError`` if neither fits.
    """
    z0, vz, nz = grid.origin[2], grid.voxel_size[2], grid.shape[2]
    candidates = [LIDAR_FRAME_GROUND_Z, EGO_FRAME_GROUND_Z] if ground_z is None else [float(ground_z)]
    for g in candidates:
        k = math.floor((g - z0) / vz)
        if 0 <= k and (k < nz - 1 or (ground_z is not None and k < nz)):
            return g, k
    raise ValueError(
        f"grid z range [{z0}, {grid.upper[2]}] m has no room for the ground at {candidates} m; "
        "pass SceneConfig(ground_z=...)"
    )


# ---------------------------------------------------------------------------------------------
# the builder
# ---------------------------------------------------------------------------------------------
@dataclass
class _Patch:
    """A footprint: index window ``[si, sj]`` and a bool mask over it."""

    si: slice
    sj: slice
    mask: np.ndarray


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class _Builder:
    def __init__(self, seed: int, grid: GridSpec, cfg: SceneConfig):
        self.rng = np.random.default_rng(seed)
        self.grid, self.cfg = grid, cfg
        self.X, self.Y, self.Z = grid.shape
        (self.ox, self.oy, self.oz), (self.vx, self.vy, self.vz) = grid.origin, grid.voxel_size
        self.vmin = min(self.vx, self.vy)
        self.xs = self.ox + (np.arange(self.X) + 0.5) * self.vx
        self.ys = self.oy + (np.arange(self.Y) + 0.5) * self.vy
        self.zs = self.oz + (np.arange(self.Z) + 0.5) * self.vz
        self.ground_z, self.kg = resolve_ground(grid, cfg.ground_z)
        self.labels = np.full(grid.shape, EMPTY, dtype=np.uint8)
        self.ground = np.full((self.X, self.Y), TERRAIN, dtype=np.uint8)
        self.reserved = np.zeros((self.X, self.Y), dtype=bool)
        self.top = np.zeros((self.X, self.Y), dtype=np.int64)  # first free layer per column
        self.area_scale = (self.X * self.vx * self.Y * self.vy) / _REFERENCE_AREA_M2
        self.half_diag = 0.5 * math.hypot(self.X * self.vx, self.Y * self.vy)
        self.cx0 = self.ox + 0.5 * self.X * self.vx
        self.cy0 = self.oy + 0.5 * self.Y * self.vy
        self.roads: list[Road] = []
        self.objects: list[SceneObject] = []
        self.lots: list[tuple[Road, float, float, float, float]] = []

    # -- small helpers ------------------------------------------------------------------------
    def count(self, n: int) -> int:
        """A config count scaled to this grid's ground area (positive counts stay >= 1)."""
        return 0 if n <= 0 else max(1, int(round(n * self.area_scale)))

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def layers(self, metres: float) -> int:
        return max(1, int(round(metres / self.vz)))

    def inside(self, x: float, y: float) -> bool:
        return self.ox <= x < self.ox + self.X * self.vx and self.oy <= y < self.oy + self.Y * self.vy

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        if not self.inside(x, y):
            return None
        return int((x - self.ox) // self.vx), int((y - self.oy) // self.vy)

    def footprint(self, cx, cy, hl, hw, yaw, power=None, min_half=True) -> _Patch | None:
        """Cells whose centres lie in the (rounded) rectangle; never empty if the centre is in."""
        if min_half:  # thin objects still cover a connected line of voxels
            hl, hw = max(hl, 0.5 * self.vmin), max(hw, 0.5 * self.vmin)
        r = math.hypot(hl, hw) + self.vmin
        i0 = max(0, math.floor((cx - r - self.ox) / self.vx))
        i1 = min(self.X, math.ceil((cx + r - self.ox) / self.vx) + 1)
        j0 = max(0, math.floor((cy - r - self.oy) / self.vy))
        j1 = min(self.Y, math.ceil((cy + r - self.oy) / self.vy) + 1)
        if i0 >= i1 or j0 >= j1:
            return None
        dx = self.xs[i0:i1, None] - cx
        dy = self.ys[None, j0:j1] - cy
        c, s = math.cos(yaw), math.sin(yaw)
        u = np.abs(c * dx + s * dy)
        v = np.abs(c * dy - s * dx)
        if power is None:
            m = (u <= hl) & (v <= hw)
        else:
            m = (u / hl) ** power + (v / hw) ** power <= 1.0
        if not m.any():
            ij = self.cell(cx, cy)
            if ij is None:
                return None
            m[ij[0] - i0, ij[1] - j0] = True
        return _Patch(slice(i0, i1), slice(j0, j1), m)

    def cell_patch(self, x, y) -> _Patch | None:
        ij = self.cell(x, y)
        if ij is None:
            return None
        return _Patch(slice(ij[0], ij[0] + 1), slice(ij[1], ij[1] + 1), np.ones((1, 1), bool))

    def is_free(self, p: _Patch | None, allowed, clear: _Patch | None = None) -> bool:
        """All footprint cells are on ``allowed`` ground and the clearance footprint is unreserved."""
        if p is None:
            return False
        if not np.isin(self.ground[p.si, p.sj][p.mask], allowed).all():
            return False
        q = p if clear is None else clear
        return not self.reserved[q.si, q.sj][q.mask].any()

    def reserve(self, p: _Patch | None) -> None:
        if p is not None:
            self.reserved[p.si, p.sj] |= p.mask

    def fill(self, p: _Patch, k0: int, n: int, label: int, only_empty: bool = False) -> None:
        """Set ``label`` in layers ``k0 .. k0 + n - 1`` of the footprint (clipped to the grid)."""
        k1 = min(self.Z, k0 + n)
        k0 = max(0, k0)
        if k1 <= k0:
            return
        sub = self.labels[p.si, p.sj, k0:k1]
        m = np.broadcast_to(p.mask[:, :, None], sub.shape)
        if only_empty:
            m = m & (sub == EMPTY)
        sub[m] = label

    def base(self, p: _Patch) -> int:
        return int(self.top[p.si, p.sj][p.mask].max())

    def ellipsoid(self, cx, cy, cz, rx, ry, rz, label, k_min: int = 0) -> None:
        """Fill empty voxels at layers >= ``k_min`` whose centres lie in an axis-aligned ellipsoid."""
        i0, i1 = max(0, math.floor((cx - rx - self.ox) / self.vx)), min(self.X, math.ceil((cx + rx - self.ox) / self.vx) + 1)
        j0, j1 = max(0, math.floor((cy - ry - self.oy) / self.vy)), min(self.Y, math.ceil((cy + ry - self.oy) / self.vy) + 1)
        k0, k1 = max(k_min, math.floor((cz - rz - self.oz) / self.vz)), min(self.Z, math.ceil((cz + rz - self.oz) / self.vz) + 1)
        if i0 >= i1 or j0 >= j1 or k0 >= k1:
            return
        f = (
            ((self.xs[i0:i1] - cx) / rx)[:, None, None] ** 2
            + ((self.ys[j0:j1] - cy) / ry)[None, :, None] ** 2
            + ((self.zs[k0:k1] - cz) / rz)[None, None, :] ** 2
        )
        sub = self.labels[i0:i1, j0:j1, k0:k1]
        sub[(f <= 1.0) & (sub == EMPTY)] = label

    def add(self, label, cx, cy, size, yaw, base) -> None:
        self.objects.append(SceneObject(int(label), (float(cx), float(cy)), tuple(float(s) for s in size), float(_wrap(yaw)), int(base)))

    def random_road_point(self, road: Road, d: float, margin: float = 0.0) -> tuple[float, float, float] | None:
        """A uniform point ``(s, x, y)`` at offset ``d`` along ``road`` inside the grid, or None."""
        xs = (self.ox, self.ox + self.X * self.vx)
        ys = (self.oy, self.oy + self.Y * self.vy)
        along = [road.along(x, y) for x in xs for y in ys]
        lo = max(road.s_min + margin, min(along))
        hi = min(road.s_max - margin, max(along))
        if lo >= hi:
            return None
        s = self.uniform(lo, hi)
        x, y = road.at(s, d)
        return (s, x, y) if self.inside(x, y) else None

    def place_each(self, n: int, kind: str, attempt: Callable[[], bool]) -> None:
        """Place ``n`` objects one by one: ``attempt()`` (True once placed) up to
        ``PLACEMENT_TRIES[kind]`` times each."""
        for _ in range(n):
            for _try in range(PLACEMENT_TRIES[kind]):
                if attempt():
                    break

    def place_groups(self, n: int, kind: str, attempt: Callable[[int], int]) -> None:
        """Place ``n`` objects in groups: ``attempt(wanted)`` returns how many it placed, until
        ``n`` are placed or ``PLACEMENT_TRIES[kind] * max(n, 1)`` attempts are spent."""
        placed = 0
        for _try in range(PLACEMENT_TRIES[kind] * max(n, 1)):
            if placed >= n:
                break
            placed += attempt(n - placed)

    def side(self) -> float:
        """Left (+1) or right (-1) of a road, at random."""
        return float(self.rng.choice([-1.0, 1.0]))

    def random_point(self) -> tuple[float, float]:
        """A uniform ``(x, y)`` over the grid's ground area."""
        return (self.cx0 + self.uniform(-0.5, 0.5) * self.X * self.vx,
                self.cy0 + self.uniform(-0.5, 0.5) * self.Y * self.vy)

    def random_lane(self, road: Road) -> tuple[float, float]:
        """``(offset, heading)`` of one of ``road``'s lanes, at random."""
        return road.lanes()[int(self.rng.integers(0, 2 * road.lanes_per_direction))]

    def free_strip(self, road: Road, d: float, length: float, width: float, clear: tuple[float, float],
                   allowed, margin: float = 0.0) -> tuple[float, float, _Patch, _Patch] | None:
        """A strip ``length x width`` along ``road`` at offset ``d`` and a random point of it
        (:meth:`random_road_point`): ``(x, y, footprint, clearance)`` (clearance half-extents
        ``clear``) if the footprint is on ``allowed`` ground and the clearance unreserved, else None."""
        pt = self.random_road_point(road, d, margin)
        if pt is None:
            return None
        _, x, y = pt
        p = self.footprint(x, y, length / 2, width / 2, road.theta)
        c = self.footprint(x, y, *clear, road.theta)
        return (x, y, p, c) if self.is_free(p, allowed, c) else None

    def pick_road(self) -> Road:
        if len(self.roads) == 1 or self.rng.random() < 0.65:
            return self.roads[0]
        return self.roads[int(self.rng.integers(1, len(self.roads)))]

    # -- the layout ---------------------------------------------------------------------------
    def build(self) -> Scene:
        self.make_roads()
        self.make_ground()
        self.make_parking_lots()
        self.lay_ground()
        self.reserve_ego()
        self.place_buildings()
        self.place_walls()
        self.place_roadworks()
        self.place_barrier_rows()
        self.place_traffic()
        self.place_parked_cars()
        self.place_street_furniture()
        self.place_vegetation()
        self.place_pedestrians()
        self.place_cones()
        self.add_noise()
        return Scene(self.labels, self.grid, self.ground_z, self.kg, self.roads, self.objects)

    def make_roads(self) -> None:
        cfg, rng = self.cfg, self.rng
        theta = float(rng.choice([0.0, math.pi / 2])) + self.uniform(-0.15, 0.15)
        n = int(rng.integers(cfg.lanes_per_direction[0], cfg.lanes_per_direction[1] + 1))
        median = self.uniform(0.75, 1.5) if rng.random() < cfg.median_probability else 0.0
        sw = self.uniform(*cfg.sidewalk_width)
        ego_lane = int(rng.integers(0, n))
        d_ego = -(median + (ego_lane + 0.5) * cfg.lane_width)  # ego drives along theta
        px, py = d_ego * math.sin(theta), -d_ego * math.cos(theta)  # so that perp(0, 0) = d_ego
        main = Road((px, py), theta, n, cfg.lane_width, median, sw)
        self.roads.append(main)
        if rng.random() < cfg.crossing_road_probability:
            far = 0.38 * self.X * self.vx  # on grids narrower than ~37 m the crossing sits at this distance
            s_c = self.side() * self.uniform(min(14.0, far), far)
            theta2 = theta + math.pi / 2 + self.uniform(-0.2, 0.2)
            n2 = int(rng.integers(1, 3))
            cx, cy = main.at(s_c, 0.0)
            s_min, s_max = -math.inf, math.inf
            if rng.random() < 0.3:  # T junction: the crossing road ends at the main road
                if rng.random() < 0.5:
                    s_min = -main.half_width
                else:
                    s_max = main.half_width
            self.roads.append(Road((cx, cy), theta2, n2, cfg.lane_width, 0.0, self.uniform(*cfg.sidewalk_width), s_min, s_max))

    def make_ground(self) -> None:
        X2, Y2 = self.xs[:, None], self.ys[None, :]
        road_m = np.zeros((self.X, self.Y), bool)
        side_m = np.zeros_like(road_m)
        median_m = np.zeros_like(road_m)
        near = []
        for r in self.roads:
            d = np.abs(r.perp(X2, Y2))
            s = r.along(X2, Y2)
            span = (s >= r.s_min) & (s <= r.s_max)
            road_m |= (d <= r.half_width) & span
            side_span = (s >= r.s_min - r.sidewalk_width) & (s <= r.s_max + r.sidewalk_width)
            side_m |= (d > r.half_width) & (d <= r.half_width + r.sidewalk_width) & side_span
            near.append((d <= r.half_width + r.sidewalk_width) & side_span)
            if r.median_half_width > 0:
                median_m |= (d <= r.median_half_width) & span
        for i, r in enumerate(self.roads):  # medians stop at junctions
            if r.median_half_width > 0:
                for j, other in enumerate(near):
                    if j != i:
                        median_m &= ~other
        self.ground[side_m & ~road_m] = SIDEWALK
        self.ground[road_m] = DRIVEABLE
        self.ground[median_m] = OTHER_FLAT if self.rng.random() < 0.5 else TERRAIN

    def make_parking_lots(self) -> None:
        def attempt() -> bool:
            road = self.pick_road()
            side = self.side()
            front, depth = self.uniform(18.0, 36.0), self.uniform(13.0, 18.0)
            d = side * (road.half_width + road.sidewalk_width + 0.01 + depth / 2)
            pt = self.random_road_point(road, d)
            if pt is None:
                return False
            s, x, y = pt
            p = self.footprint(x, y, front / 2, depth / 2, road.theta)
            g = self.ground[p.si, p.sj][p.mask]
            if p.mask.sum() < 0.6 * front * depth / (self.vx * self.vy) or (g == TERRAIN).mean() < 0.95:
                return False
            sub = self.ground[p.si, p.sj]
            sub[p.mask & (sub == TERRAIN)] = OTHER_FLAT
            self.lots.append((road, s, d, front, depth))
            return True

        self.place_each(self.count(self.cfg.parking_lots), "parking_lot", attempt)

    def lay_ground(self) -> None:
        kg, cfg = self.kg, self.cfg
        k0 = max(0, kg - cfg.ground_layers + 1)
        self.labels[:, :, k0 : kg + 1] = self.ground[:, :, None]
        self.top[:] = kg + 1
        kerb = self.ground == SIDEWALK
        if cfg.kerb_layers > 0 and kg + 1 < self.Z:
            k1 = min(self.Z, kg + 1 + cfg.kerb_layers)
            self.labels[kerb, kg + 1 : k1] = SIDEWALK
            self.top[kerb] = kg + 1 + cfg.kerb_layers

    def reserve_ego(self) -> None:
        self.reserve(self.footprint(0.0, 0.0, 3.5, 1.6, self.roads[0].theta))

    # -- static structures ----------------------------------------------------------------------
    def place_buildings(self) -> None:
        rng = self.rng
        slab = max(0, self.kg - self.cfg.ground_layers + 1)

        def attempt() -> bool:
            road = self.pick_road()
            side = self.side()
            front, depth = self.uniform(8.0, 30.0), self.uniform(8.0, 22.0)
            setback = self.uniform(0.5, 5.0) if rng.random() < 0.7 else self.uniform(5.0, 30.0)
            d = side * (road.half_width + road.sidewalk_width + setback + depth / 2)
            yaw = road.theta + (0.0 if rng.random() < 0.8 else self.uniform(-0.3, 0.3))
            pt = self.random_road_point(road, d)
            if pt is None:
                return False
            _, x, y = pt
            p = self.footprint(x, y, front / 2, depth / 2, yaw)
            clear = self.footprint(x, y, front / 2 + 1.5, depth / 2 + 1.5, yaw)
            if not self.is_free(p, (TERRAIN,), clear):
                return False
            h = self.uniform(4.0, 9.0) if rng.random() < 0.5 else self.uniform(9.0, 30.0)
            n = self.layers(h) + (self.kg - slab) + 1
            self.building(p, slab, n)
            self.add(MANMADE, x, y, (front, depth, h), yaw, slab)
            if rng.random() < 0.4:  # a lower wing behind it: L-shaped footprint, stepped height
                c, s = math.cos(yaw), math.sin(yaw)
                wl, wd = self.uniform(0.3, 0.7) * front, self.uniform(4.0, 10.0)
                off_u = self.side() * (front - wl) / 2
                off_v = side * (depth / 2 + wd / 2 - 0.25)  # away from the street
                wx, wy = x + off_u * c - off_v * s, y + off_u * s + off_v * c
                q = self.footprint(wx, wy, wl / 2, wd / 2, yaw)
                qc = self.footprint(wx, wy, wl / 2 + 1.0, wd / 2 + 1.0, yaw)
                if q is not None and self.is_free(q, (TERRAIN,), qc):
                    hw = min(h, self.uniform(3.0, 7.0))
                    self.building(q, slab, self.layers(hw) + (self.kg - slab) + 1)
                    self.reserve(qc)
                    self.add(MANMADE, wx, wy, (wl, wd, hw), yaw, slab)
            self.reserve(clear)
            return True

        self.place_each(self.count(self.cfg.buildings), "building", attempt)

    def building(self, p: _Patch, k0: int, n: int) -> None:
        """A building on footprint ``p`` from layer ``k0``, ``n`` layers high.

        Hollow (the default, like LiDAR-reconstructed ground truth, which only sees facades):
        one-voxel facades plus a roof if it is inside the grid; the ground inside is unobserved
        (empty). Solid with ``SceneConfig.hollow_buildings=False``.
        """
        if not self.cfg.hollow_buildings:
            self.fill(p, k0, n, MANMADE)
            return
        m = p.mask
        pad = np.pad(m, 1, mode="edge")  # a footprint cut by the grid edge gets no wall there
        inner = m & pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
        self.fill(_Patch(p.si, p.sj, m & ~inner), k0, n, MANMADE)
        self.fill(_Patch(p.si, p.sj, inner), k0, self.kg + 1 - k0, EMPTY)
        if k0 + n <= self.Z:
            self.fill(_Patch(p.si, p.sj, inner), k0 + n - 1, 1, MANMADE)

    def place_walls(self) -> None:
        def attempt() -> bool:
            road = self.pick_road()
            side = self.side()
            length = self.uniform(8.0, 25.0)
            d = side * (road.half_width + road.sidewalk_width + self.uniform(0.5, 2.0))
            strip = self.free_strip(road, d, length, 0.5, (length / 2 + 0.5, 0.75), (TERRAIN,))
            if strip is None:
                return False
            x, y, p, clear = strip
            h = self.uniform(1.2, 3.0)
            b = self.base(p)
            self.fill(p, b, self.layers(h), MANMADE)
            self.reserve(clear)
            self.add(MANMADE, x, y, (length, 0.5, h), road.theta, b)
            return True

        self.place_each(self.count(self.cfg.walls), "wall", attempt)

    def place_street_furniture(self) -> None:
        """Street lights (some carry a sign plate) and traffic lights with an arm at junctions."""
        def attempt(kind: str) -> bool:
            road = self.pick_road()
            d = self.side() * (road.half_width + 0.4)
            pt = self.random_road_point(road, d)
            if pt is None:
                return False
            _, x, y = pt
            p = self.cell_patch(x, y)
            if not self.is_free(p, (SIDEWALK,)):
                return False
            b = self.base(p)
            h = self.uniform(5.0, 9.0) if kind == "light" else self.uniform(2.5, 3.5)
            nl = self.layers(h)
            self.fill(p, b, nl, MANMADE)
            self.reserve(self.footprint(x, y, 0.75, 0.75, 0.0))
            if kind == "sign":  # a plate across the top of the pole, facing the road
                plate = self.footprint(x, y, 0.5, 0.25, road.theta + math.pi / 2)
                self.fill(plate, b + nl, 2, MANMADE)
            self.add(MANMADE, x, y, (0.3, 0.3, h), 0.0, b)
            return True

        for kind, n in (("light", self.count(self.cfg.street_lights)), ("sign", self.count(self.cfg.signs))):
            self.place_each(n, "street_furniture", partial(attempt, kind))
        if len(self.roads) > 1:  # traffic lights on two corners of the junction
            main, cross = self.roads[0], self.roads[1]
            s_c = main.along(*cross.point)
            for sm, sc in ((1.0, 1.0), (-1.0, -1.0)):
                d = sm * (main.half_width + 0.4)
                s = s_c + sc * (cross.half_width + 0.6)
                x, y = main.at(s, d)
                p = self.cell_patch(x, y)
                if not self.is_free(p, (SIDEWALK,)):
                    continue
                b = self.base(p)
                nl = self.layers(self.uniform(5.0, 6.0))
                self.fill(p, b, nl, MANMADE)
                self.reserve(self.footprint(x, y, 0.75, 0.75, 0.0))
                arm_len = min(main.half_width, 6.0)
                ax, ay = main.at(s, d - sm * arm_len / 2)
                arm = self.footprint(ax, ay, 0.25, arm_len / 2, main.theta)
                self.fill(arm, min(b + nl, self.Z) - 1, 1, MANMADE, only_empty=True)
                self.add(MANMADE, x, y, (0.3, 0.3, nl * self.vz), 0.0, b)

    # -- traffic --------------------------------------------------------------------------------
    def vehicle(self, label, x, y, yaw, size, allowed=(DRIVEABLE,), clearance=0.8) -> bool:
        """Place one vehicle if its footprint is free; True on success."""
        L, W, H = size
        power = 4 if label == CAR else (8 if label == BUS else None)
        p = self.footprint(x, y, L / 2, W / 2, yaw, power)
        clear = self.footprint(x, y, L / 2 + clearance, W / 2 + clearance * 0.6, yaw)
        if not self.is_free(p, allowed, clear):
            return False
        b = self.base(p)
        c, s = math.cos(yaw), math.sin(yaw)

        def part(u0, u1, w_frac, z0, z1, pw=None):
            u = 0.5 * (u0 + u1)
            q = self.footprint(x + u * c, y + u * s, 0.5 * (u1 - u0), 0.5 * W * w_frac, yaw, pw)
            if q is not None:
                l0 = int(round(z0 / self.vz))
                l1 = max(l0 + 1, int(round(z1 / self.vz)))
                self.fill(q, b + l0, l1 - l0, label)

        h = L / 2
        if label == CAR:
            part(-h, h, 1.0, 0.0, 0.55 * H, 4)
            part(-0.33 * L, 0.22 * L, 0.9, 0.55 * H, H, 4)
        elif label == TRUCK and L < 7.0:  # tractor unit: cab + low chassis
            part(h - 2.4, h, 1.0, 0.0, H)
            part(-h, h - 2.4, 0.9, 0.0, 1.2)
        elif label == TRUCK:
            part(h - 2.2, h, 0.95, 0.0, 0.9 * H)
            part(-h, h - 2.4, 1.0, 0.0, H)
        elif label == CONSTRUCTION_VEHICLE:
            part(-h, h, 1.0, 0.0, 0.4 * H)
            part(-0.45 * L, 0.15 * L, 0.9, 0.4 * H, H)
        else:
            part(-h, h, 1.0, 0.0, H, power)
        self.reserve(clear)
        self.add(label, x, y, size, yaw, b)
        return True

    def jitter_size(self, label) -> tuple[float, float, float]:
        """A random (length, width, height) in metres from ``VEHICLE_SIZES[label]``."""
        try:
            ranges = VEHICLE_SIZES[label]
        except KeyError:
            raise ValueError(label) from None
        return tuple(self.uniform(lo, hi) for lo, hi in ranges)

    def place_traffic(self) -> None:
        cfg = self.cfg

        def truck_trailer() -> bool:
            road = self.pick_road()
            d, heading = self.random_lane(road)
            pt = self.random_road_point(road, d, margin=10.0)
            if pt is None:
                return False
            _, x, y = pt
            yaw = heading + self.uniform(-0.03, 0.03)
            tl, tw, th = self.jitter_size(TRAILER)
            cab = (self.uniform(5.5, 6.5), tw, self.uniform(3.0, 3.4))
            c, s = math.cos(yaw), math.sin(yaw)
            off = 0.5 * (tl + cab[0]) - 1.5  # the tractor's chassis runs under the trailer front
            cx, cy = x + off * c, y + off * s
            mx, my, half = x + 0.5 * off * c, y + 0.5 * off * s, 0.5 * (tl + cab[0])
            body = self.footprint(mx, my, half, tw / 2, yaw)
            span = self.footprint(mx, my, half + 1.0, tw / 2 + 0.5, yaw)
            if not self.is_free(body, (DRIVEABLE,), span):
                return False
            self.vehicle(TRUCK, cx, cy, yaw, cab, clearance=0.0)
            self.reserved[span.si, span.sj] &= ~span.mask  # let the trailer abut its tractor
            self.vehicle(TRAILER, x, y, yaw, (tl, tw, th), clearance=0.0)
            self.reserve(span)
            return True

        def in_lane(label: int) -> bool:
            road = self.pick_road()
            d, heading = self.random_lane(road)
            if label == BICYCLE:  # ride near the kerb
                d = math.copysign(road.half_width - 0.6, d)
            elif label == MOTORCYCLE:
                d += self.uniform(-0.8, 0.8)
            pt = self.random_road_point(road, d, margin=3.0)
            if pt is None:
                return False
            _, x, y = pt
            yaw = heading + self.uniform(-0.05, 0.05)
            return self.vehicle(label, x, y, yaw, self.jitter_size(label))

        # truck + trailer combinations first (longest), then buses, trucks, cars, two-wheelers.
        self.place_each(self.count(cfg.trailers), "truck_trailer", truck_trailer)
        for label, n in ((BUS, cfg.buses), (TRUCK, cfg.trucks), (CAR, cfg.cars),
                         (MOTORCYCLE, cfg.motorcycles), (BICYCLE, cfg.bicycles)):
            self.place_each(self.count(n), "vehicle", partial(in_lane, label))

    def place_parked_cars(self) -> None:
        rng = self.rng

        def at_kerb() -> bool:  # in the outer lane
            road = self.pick_road()
            side = self.side()
            size = self.jitter_size(CAR)
            d = side * (road.half_width - size[1] / 2 - 0.3)
            pt = self.random_road_point(road, d, margin=3.0)
            if pt is None:
                return False
            _, x, y = pt
            heading = road.theta if side < 0 else road.theta + math.pi
            return self.vehicle(CAR, x, y, heading + self.uniform(-0.04, 0.04), size, clearance=0.5)

        self.place_each(self.count(self.cfg.parked_cars), "parked_car", at_kerb)
        for road, s, d, front, depth in self.lots:  # rows of perpendicular bays in each lot
            for row in (-1.0, 1.0):
                dd = d + row * (depth / 2 - 3.0)
                n_bays = int((front - 2.0) // 2.7)
                for b in range(n_bays):
                    if rng.random() > 0.5:
                        continue
                    ss = s - front / 2 + 1.0 + (b + 0.5) * 2.7
                    x, y = road.at(ss, dd)
                    if not self.inside(x, y):
                        continue
                    yaw = road.theta + math.pi / 2 + (0.0 if rng.random() < 0.5 else math.pi) + self.uniform(-0.06, 0.06)
                    self.vehicle(CAR, x, y, yaw, self.jitter_size(CAR), allowed=(OTHER_FLAT,), clearance=0.15)

    def place_roadworks(self) -> None:
        """A closed stretch of an outer lane: construction vehicle, cones, a barrier across."""
        def attempt() -> bool:
            road = self.pick_road()
            d, heading = road.lanes()[-2 + int(self.rng.integers(0, 2))]  # an outermost lane
            length = self.uniform(16.0, 24.0)
            pt = self.random_road_point(road, d, margin=length / 2)
            if pt is None:
                return False
            s, x, y = pt
            zone = self.footprint(x, y, length / 2, road.lane_width / 2, road.theta)
            if not self.is_free(zone, (DRIVEABLE,)) or self.reserved[zone.si, zone.sj][zone.mask].any():
                return False
            yaw = heading + self.uniform(-0.4, 0.4)
            if not self.vehicle(CONSTRUCTION_VEHICLE, x, y, yaw, self.jitter_size(CONSTRUCTION_VEHICLE), clearance=0.3):
                return False
            inner = d - math.copysign(road.lane_width / 2 - 0.2, d)  # cones on the lane line
            for t in np.arange(-length / 2, length / 2 + 1e-6, 2.5):
                cx, cy = road.at(s + float(t), inner)
                p = self.cell_patch(cx, cy)
                if p is not None and self.is_free(p, (DRIVEABLE,)):
                    self.fill(p, self.base(p), self.layers(0.7), TRAFFIC_CONE)
                    self.add(TRAFFIC_CONE, cx, cy, (0.4, 0.4, 0.7), 0.0, self.base(p))
                    self.reserve(p)
            end = s - math.cos(heading - road.theta) * (length / 2 + 0.5)  # barrier facing traffic
            bx, by = road.at(end, d)
            p = self.footprint(bx, by, 0.3, road.lane_width / 2 - 0.3, road.theta)
            if p is not None and self.is_free(p, (DRIVEABLE,)):
                self.fill(p, self.base(p), self.layers(1.0), BARRIER)
                self.reserve(p)
                self.add(BARRIER, bx, by, (0.6, road.lane_width - 0.6, 1.0), road.theta, self.base(p))
            self.reserve(zone)
            return True

        self.place_each(self.count(self.cfg.construction_vehicles), "roadworks", attempt)

    def place_barrier_rows(self) -> None:
        def attempt() -> bool:
            road = self.pick_road()
            side = self.side()
            length = self.uniform(8.0, 30.0)
            d = side * (road.half_width - 0.3)
            strip = self.free_strip(road, d, length, 0.6, (length / 2 + 1.0, 0.8), (DRIVEABLE,), margin=length / 2)
            if strip is None:
                return False
            x, y, p, clear = strip
            b = self.base(p)
            self.fill(p, b, self.layers(1.0), BARRIER)
            self.reserve(clear)
            self.add(BARRIER, x, y, (length, 0.6, 1.0), road.theta, b)
            return True

        self.place_each(self.count(self.cfg.barrier_rows), "barrier_row", attempt)

    def place_cones(self) -> None:
        """Small groups of cones at the road edge."""
        def group(wanted: int) -> int:  # a group of 1-3 may overshoot what is wanted
            road = self.pick_road()
            side = self.side()
            pt = self.random_road_point(road, side * (road.half_width - 0.5), margin=2.0)
            if pt is None:
                return 0
            s0, placed = pt[0], 0
            for k in range(int(self.rng.integers(1, 4))):
                x, y = road.at(s0 + 1.5 * k, side * (road.half_width - 0.5))
                p = self.cell_patch(x, y)
                if p is not None and self.is_free(p, (DRIVEABLE,), self.footprint(x, y, 0.5, 0.5, 0.0)):
                    b = self.base(p)
                    self.fill(p, b, self.layers(0.7), TRAFFIC_CONE)
                    self.reserve(p)
                    self.add(TRAFFIC_CONE, x, y, (0.4, 0.4, 0.7), 0.0, b)
                    placed += 1
            return placed

        self.place_groups(self.count(self.cfg.traffic_cones), "cones", group)

    # -- vegetation and people ------------------------------------------------------------------
    def tree(self, x, y, allowed, small=False) -> bool:
        p = self.cell_patch(x, y)
        if not self.is_free(p, allowed, self.footprint(x, y, 0.6, 0.6, 0.0)):
            return False
        b = self.base(p)
        trunk = self.uniform(1.5, 2.5) if small else self.uniform(2.0, 3.5)
        nt = self.layers(trunk)
        self.fill(p, b, nt, VEGETATION)
        self.reserve(self.footprint(x, y, 1.0, 1.0, 0.0))
        r = self.uniform(1.2, 2.2) if small else self.uniform(1.8, 3.2)
        rz = self.uniform(1.2, 2.2)
        zc = self.zs[min(b + nt, self.Z - 1)] + 0.6 * rz
        for _ in range(int(self.rng.integers(1, 4))):  # lumpy crown: a few overlapping ellipsoids
            jx, jy, jz = (self.uniform(-0.35, 0.35) * r for _ in range(3))
            self.ellipsoid(x + jx, y + jy, zc + 0.5 * jz, r * self.uniform(0.75, 1.0), r * self.uniform(0.75, 1.0), rz, VEGETATION, b)
        return True

    def place_vegetation(self) -> None:
        rng, cfg = self.rng, self.cfg

        def street_tree() -> bool:
            road = self.pick_road()
            pt = self.random_road_point(road, self.side() * (road.half_width + 0.7 * road.sidewalk_width))
            return pt is not None and self.tree(pt[1], pt[2], (SIDEWALK,))

        def park_trees(wanted: int) -> int:  # a tree and a cluster of up to 3 smaller ones
            x, y = self.random_point()
            if not self.tree(x, y, (TERRAIN,)):
                return 0
            placed = 1
            for _ in range(int(rng.integers(0, 4))):
                if placed < wanted and self.tree(x + self.uniform(-6, 6), y + self.uniform(-6, 6), (TERRAIN,), small=True):
                    placed += 1
            return placed

        def hedge() -> bool:
            road = self.pick_road()
            side = self.side()
            length, width = self.uniform(5.0, 20.0), self.uniform(0.8, 1.3)
            d = side * (road.half_width + road.sidewalk_width + 0.8)
            strip = self.free_strip(road, d, length, width, (length / 2 + 0.5, width / 2 + 0.3), (TERRAIN,),
                                    margin=length / 2)
            if strip is None:
                return False
            _, _, p, clear = strip
            self.fill(p, self.base(p), self.layers(self.uniform(1.0, 1.6)), VEGETATION)
            self.reserve(clear)
            return True

        def bush(wanted: int) -> int:
            x, y = self.random_point()
            r = self.uniform(0.6, 1.3)
            p = self.footprint(x, y, r, r, 0.0, power=2)
            if not self.is_free(p, (TERRAIN,)):
                return 0
            b = self.base(p)
            # centred on the ground surface: only the part above it is drawn, resting on it
            self.ellipsoid(x, y, self.zs[b] - 0.5 * self.vz, r, r, self.uniform(0.8, 1.4) * r + 0.5 * self.vz, VEGETATION, b)
            self.reserve(p)
            return 1

        self.place_each(self.count(cfg.street_trees), "street_tree", street_tree)
        self.place_groups(self.count(cfg.park_trees), "park_trees", park_trees)
        self.place_each(self.count(cfg.hedges), "hedge", hedge)
        self.place_groups(self.count(cfg.bushes), "bushes", bush)

    def place_pedestrians(self) -> None:
        rng = self.rng
        free = np.flatnonzero((self.ground == SIDEWALK).ravel() & ~self.reserved.ravel())
        if free.size == 0:
            return

        def group(wanted: int) -> int:  # one, or a group of 2-3 side by side
            i, j = np.unravel_index(int(free[int(rng.integers(0, free.size))]), (self.X, self.Y))
            x = float(self.xs[i]) + self.uniform(-0.45, 0.45) * self.vx
            y = float(self.ys[j]) + self.uniform(-0.45, 0.45) * self.vy
            size = 1 if rng.random() < 0.6 else int(rng.integers(2, 4))
            yaw = self.uniform(-math.pi, math.pi)
            placed = 0
            for g in range(size):
                px, py = x + 0.8 * g * math.cos(yaw + 1.3), y + 0.8 * g * math.sin(yaw + 1.3)
                p = self.footprint(px, py, 0.3, 0.3, yaw)
                if placed < wanted and self.is_free(p, (SIDEWALK,)):
                    b = self.base(p)
                    h = self.uniform(1.55, 1.9)
                    self.fill(p, b, self.layers(h), PEDESTRIAN)
                    self.reserve(p)
                    self.add(PEDESTRIAN, px, py, (0.6, 0.6, h), yaw, b)
                    placed += 1
            return placed

        self.place_groups(self.count(self.cfg.pedestrians), "pedestrians", group)

    def add_noise(self) -> None:
        """Relabel a few static-surface voxels as noise (class 0)."""
        if self.cfg.noise_fraction <= 0:
            return
        occupied = int((self.labels != EMPTY).sum())
        cand = np.flatnonzero(np.isin(self.labels.ravel(), (DRIVEABLE, SIDEWALK, TERRAIN, MANMADE, VEGETATION)))
        n = min(cand.size, max(1, int(round(self.cfg.noise_fraction * occupied))))
        if n:
            self.labels.ravel()[self.rng.choice(cand, size=n, replace=False)] = NOISE
