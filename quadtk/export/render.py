"""Headless pictures: perspective renders through Open3D's offscreen renderer, and BEV maps.

Perspective renders use ``open3d.visualization.rendering.OffscreenRenderer`` (Filament). On a
machine without a GPU or display it runs on Mesa's CPU drivers (llvmpipe through Vulkan or
EGL; Debian packages libvulkan1 mesa-vulkan-drivers libegl1 libgl1): Open3D 0.20 notices that
GLFW cannot open a display and falls back to headless mode by itself; we also set
``EGL_PLATFORM=surfaceless`` (unless already set) for its EGL path. Each render runs in a fresh
Python subprocess (this file run as a script, importing only numpy and Open3D): a renderer
that cannot start, or crashes inside Filament, then becomes a one-line :class:`RenderError`
instead of killing the caller, and Filament's console chatter stays out of the caller's output.
(In-process rendering, ``isolate=False``, also works with Open3D 0.20, which allows several
renderers per process.) Filament on Mesa can hang, rarely, so each attempt has a time limit
scaled to the mesh (:func:`_attempt_timeout`, far above a normal render's time), a hung worker
is killed and the render is tried again, up to ``_ATTEMPTS`` times, and the error names the
stage it hung in (render times, and how often one hung: ``BENCHMARKS.md``, export notes). The
worker leaves with ``os._exit`` once the image is on disk, skipping Filament's teardown.
Because this file also runs as that script, the rest of quadtk is imported inside the
functions that use it.

Colours: lighting is baked into the vertex colours (Lambert with a fixed sun plus ambient,
clamped at 1) and drawn with the unlit shader and post-processing off, so faces facing the sun
(e.g. voxel tops) show the exact class colour of ``PALETTE``.

BEV maps need no renderer: the top-most drawn class of each ``(x, y)`` column, as an RGB image
with +x (forward) up and +y (left) to the left, i.e. pixel ``(row, col) = (X-1-x, Y-1-y)``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = [
    "RenderError", "Viewpoint", "default_viewpoint", "shade", "render_meshes", "render_item",
    "compose_side_by_side", "bev_map", "bev_image", "save_png", "render_to_png", "renderer_available",
    "render_file", "display_available", "view_file",
]

_SUN = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
_ATTEMPTS = 3
_STAGES = ("starting Python", "importing Open3D", "creating the renderer", "drawing", "saving the image")


class RenderError(RuntimeError):
    """The offscreen renderer could not start or failed; the message is one line saying why."""


@dataclass(frozen=True)
class Viewpoint:
    """Where a perspective render looks from: ``eye`` looks at ``center`` with ``up`` (3 each, metres,
    world frame); ``fov_deg`` is the vertical field of view in degrees."""

    eye: tuple[float, float, float]
    center: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 50.0


_VIEW_DIRECTION = (-0.75, -0.45, 0.85)


def _project(points: np.ndarray, eye: np.ndarray, fwd: np.ndarray, right: np.ndarray, up: np.ndarray,
             tan_v: float, tan_h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised image coordinates ``(x, y)`` in [-1, 1] at the frame edges, and depths, of ``points``."""
    rel = points - eye
    depth = rel @ fwd
    z = np.maximum(depth, 1e-12)
    return (rel @ right) / (z * tan_h), (rel @ up) / (z * tan_v), depth


def default_viewpoint(lower, upper, fov_deg: float = 50.0, aspect: float = 4.0 / 3.0, margin: float = 0.03) -> Viewpoint:
    """A three-quarter view from behind-right and above that fills the frame with the box ``[lower, upper]``.

    For the LiDAR/ego frame (+x forward, +z up) the eye sits behind the scene (-x), to its
    right (-y) and about 45 degrees above it. The eye is placed along that direction at the
    smallest distance where the eight corners of the box project inside the frame (vertical
    field of view ``fov_deg``, width / height ``aspect``, ``margin`` of the half-size left on
    each side), and the viewpoint is shifted parallel to the image plane so that the projected box
    is centred. (Framing the box's bounding sphere instead leaves a flat 100 m x 100 m driving
    scene in the middle third of the picture.)
    """
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    center = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    direction = np.asarray(_VIEW_DIRECTION, dtype=np.float64)
    direction /= np.linalg.norm(direction)
    world_up = np.array([0.0, 0.0, 1.0])
    fwd = -direction
    right = np.cross(fwd, world_up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    tan_v = float(np.tan(np.radians(fov_deg) / 2))
    tan_h = tan_v * float(aspect)
    limit = 1.0 - float(margin)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    target = center.copy()

    def extent(dist: float) -> float:
        x, y, depth = _project(corners, target + direction * dist, fwd, right, up, tan_v, tan_h)
        if depth.min() <= 1e-6 * radius:
            return np.inf
        return float(max(np.abs(x).max(), np.abs(y).max()))

    dist = radius / min(tan_v, tan_h) * 1.05
    for _ in range(4):  # fit the distance, then centre the projected box; repeat (converges fast)
        near, far = radius * 1.0001, radius * (2.0 + 4.0 / min(tan_v, tan_h))
        while extent(far) > limit:  # pragma: no cover - only for extreme boxes
            far *= 2.0
        for _ in range(60):
            mid = 0.5 * (near + far)
            near, far = (near, mid) if extent(mid) <= limit else (mid, far)
        dist = far
        x, y, _ = _project(corners, target + direction * dist, fwd, right, up, tan_v, tan_h)
        cx, cy = (x.max() + x.min()) / 2, (y.max() + y.min()) / 2
        if max(abs(cx), abs(cy)) < 1e-3:
            break
        target = target + right * (cx * tan_h * dist) + up * (cy * tan_v * dist)
    return Viewpoint(tuple(target + direction * dist), tuple(target), (0.0, 0.0, 1.0), fov_deg)


def shade(normals: np.ndarray, colors: np.ndarray, ambient: float = 0.5, diffuse: float = 0.6) -> np.ndarray:
    """Baked Lambert shading: ``colors * min(1, ambient + diffuse * max(0, n . sun))`` ``(V, 3)``."""
    lam = np.clip(normals @ _SUN, 0.0, None)
    return np.clip(colors * np.minimum(1.0, ambient + diffuse * lam)[:, None], 0.0, 1.0)


def _mesh_for_render(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cols = mesh.colors if mesh.colors is not None else np.full((mesh.num_vertices, 3), 0.7)
    return (
        mesh.vertices.astype(np.float32),
        mesh.triangles.astype(np.int32),
        shade(mesh.vertex_normals(), cols).astype(np.float32),
    )


def check_image_size(width: int, height: int) -> None:
    """``ValueError`` unless a picture of ``width`` x ``height`` pixels is at least 16x16."""
    if width < 16 or height < 16:
        raise ValueError(f"image size must be at least 16x16, got {width}x{height}")


def render_meshes(
    meshes: list,
    width: int = 1024,
    height: int = 768,
    viewpoint: Viewpoint | None = None,
    background=(1.0, 1.0, 1.0),
    isolate: bool = True,
) -> np.ndarray:
    """Render :class:`~quadtk.export.mesh.Mesh` objects to an RGB image ``(height, width, 3)`` uint8.

    Args:
        meshes: meshes with vertex colours (world coordinates).
        viewpoint: defaults to :func:`default_viewpoint` of the meshes' bounds.
        isolate: render in a fresh subprocess (default; see module doc).

    Raises:
        RenderError: the offscreen renderer is missing or failed (one line).
    """
    from .mesh import Mesh

    check_image_size(width, height)
    mesh = Mesh.concatenate([m for m in meshes if m.num_triangles])
    if viewpoint is None:
        if mesh.num_vertices:
            viewpoint = default_viewpoint(mesh.vertices.min(axis=0), mesh.vertices.max(axis=0), aspect=width / height)
        else:
            viewpoint = default_viewpoint((-1, -1, -1), (1, 1, 1), aspect=width / height)
    if mesh.num_triangles:
        v, t, c = _mesh_for_render(mesh)
    else:
        v, t, c = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    job = {
        "width": int(width), "height": int(height), "eye": list(viewpoint.eye), "center": list(viewpoint.center),
        "up": list(viewpoint.up), "fov": float(viewpoint.fov_deg), "background": [float(x) for x in background],
    }
    with tempfile.TemporaryDirectory(prefix="quadtk-render-") as tmp:
        np.savez(Path(tmp) / "mesh.npz", vertices=v, triangles=t, colors=c)
        (Path(tmp) / "job.json").write_text(json.dumps(job))
        if isolate:
            _run_worker(Path(tmp), _attempt_timeout(len(t), int(width) * int(height)))
        else:
            _worker_main(Path(tmp))
        return np.load(Path(tmp) / "image.npy")


def _worker_env() -> dict:
    env = dict(os.environ)
    env.setdefault("EGL_PLATFORM", "surfaceless")
    return env


def _attempt_timeout(num_triangles: int, pixels: int) -> float:
    """Seconds one render attempt may take: 60 s, plus 60 s per million triangles and per 4 Mpixel."""
    return 60.0 + 60.0 * num_triangles / 1e6 + 60.0 * pixels / 4e6


def _worker_command(job_dir: Path) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "--worker", str(job_dir)]


def _run_worker(job_dir: Path, timeout_s: float) -> None:
    """Render ``job_dir`` in a fresh subprocess; kill and retry one that hangs (see module doc)."""
    for _attempt in range(_ATTEMPTS):
        (job_dir / "stage").write_text("0")
        proc = subprocess.Popen(
            _worker_command(job_dir),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_worker_env(),
            start_new_session=True,
        )
        try:
            output, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            continue
        if proc.returncode != 0 or not (job_dir / "image.npy").exists():
            raise RenderError(_failure_line(proc.returncode, output or ""))
        return
    stage = _STAGES[min(int((job_dir / "stage").read_text() or 0), len(_STAGES) - 1)]
    raise RenderError(f"the offscreen renderer hung while {stage} ({_ATTEMPTS} attempts of {timeout_s:.0f} s each)")


def _kill_group(proc: subprocess.Popen) -> None:
    """Kill a worker and anything it started (its own session), and reap it."""
    import signal

    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.communicate()


def _failure_line(rc: int, output: str) -> str:
    lines = [ln.strip() for ln in output.splitlines() if ln.strip()]
    tagged = [ln for ln in lines if ln.startswith("RENDER-ERROR:")]
    if tagged:
        return tagged[-1].split(":", 1)[1].strip()
    hints = [ln for ln in lines if any(w in ln.lower() for w in ("egl", "vulkan", "error", "failed", "cannot"))]
    why = hints[-1] if hints else (lines[-1] if lines else "no output")
    sig = f"signal {-rc}" if rc < 0 else f"exit code {rc}"
    return (f"Open3D's offscreen renderer failed ({sig}): {why[:200]} — it needs EGL or Vulkan "
            "(e.g. Debian packages libegl1 libgl1 libvulkan1 mesa-vulkan-drivers)")


def _worker_main(job_dir: Path) -> None:
    """Render ``job_dir/mesh.npz`` with ``job_dir/job.json`` into ``job_dir/image.npy``.

    Writes the index of the stage it is in (``_STAGES``) to ``job_dir/stage`` as it goes.
    """
    stage = job_dir / "stage"
    stage.write_text("1")
    try:
        import open3d as o3d
        from open3d.visualization import rendering
    except ImportError as e:
        raise RenderError(f"Open3D is not installed or cannot be imported ({e})") from None
    job = json.loads((job_dir / "job.json").read_text())
    data = np.load(job_dir / "mesh.npz")
    stage.write_text("2")
    try:
        renderer = rendering.OffscreenRenderer(job["width"], job["height"])
    except Exception as e:  # noqa: BLE001 - Open3D raises plain RuntimeError
        raise RenderError(f"Open3D's offscreen renderer could not start: {e}") from None
    scene = renderer.scene
    scene.set_background(list(job["background"]) + [1.0])
    scene.view.set_post_processing(False)
    if len(data["triangles"]):
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(data["vertices"].astype(np.float64)),
            o3d.utility.Vector3iVector(data["triangles"].astype(np.int32)),
        )
        m.vertex_colors = o3d.utility.Vector3dVector(data["colors"].astype(np.float64))
        mat = rendering.MaterialRecord()
        mat.shader = "defaultUnlit"
        scene.add_geometry("scene", m, mat)
    renderer.setup_camera(job["fov"], job["center"], job["eye"], job["up"])
    stage.write_text("3")
    img = np.asarray(renderer.render_to_image())
    stage.write_text("4")
    part = job_dir / "image.part.npy"
    np.save(part, np.ascontiguousarray(img[..., :3]).astype(np.uint8))
    part.replace(job_dir / "image.npy")  # whole or absent: the parent reads it only after exit 0


@lru_cache(maxsize=1)
def renderer_available() -> str | None:
    """``None`` if the offscreen renderer works here, else the one-line reason (cached: the check
    renders a small picture in a worker process)."""
    from .mesh import superquadric_mesh

    try:
        img = render_meshes([superquadric_mesh(color=(1.0, 0.0, 0.0))], 64, 48)
    except RenderError as e:
        return str(e)
    if img.shape != (48, 64, 3):
        return f"the offscreen renderer returned an image of shape {img.shape}"
    return None


# ---------------------------------------------------------------------------------------
# Scenes -> pictures
# ---------------------------------------------------------------------------------------


def _item_mesh(item, resolution: int, min_opacity: float):
    from ..core.superquadrics import Superquadrics
    from ..io.grids import OccupancyGrid
    from .mesh import scene_mesh, voxel_mesh

    if isinstance(item, Superquadrics):
        # noise (class 0) is not drawn, as in voxel meshes and BEV maps: it is ignored by the
        # loss and the metric, so a fit's noise primitives are arbitrary (they showed up black)
        return scene_mesh(item, resolution=resolution, min_opacity=min_opacity, skip_noise=True)
    if isinstance(item, OccupancyGrid):
        return voxel_mesh(item.labels, item.grid)
    raise TypeError(f"cannot render a {type(item).__name__}; pass Superquadrics or OccupancyGrid")


def _item_bounds(item, mesh, grid):
    g = getattr(item, "grid", None) or grid
    if g is not None:
        return np.asarray(g.origin), np.asarray(g.upper)
    if mesh.num_vertices:
        return mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    return np.full(3, -1.0), np.full(3, 1.0)


def render_item(
    item, width: int = 1024, height: int = 768, viewpoint: Viewpoint | None = None, grid=None,
    resolution: int = 24, min_opacity: float = 0.05, isolate: bool = True,
) -> np.ndarray:
    """Perspective RGB image ``(height, width, 3)`` uint8 of a ``Superquadrics`` or an ``OccupancyGrid``.

    The default viewpoint frames ``grid`` (or the item's own grid, or its mesh bounds).
    """
    mesh = _item_mesh(item, resolution, min_opacity)
    if viewpoint is None:
        viewpoint = default_viewpoint(*_item_bounds(item, mesh, grid), aspect=width / height)
    return render_meshes([mesh], width, height, viewpoint, isolate=isolate)


def compose_side_by_side(images: list[np.ndarray], titles: list[str] | None = None, gap: int = 8) -> np.ndarray:
    """Images ``(H, W_i, 3)`` side by side on white, with optional titles above (PIL's default font)."""
    from PIL import Image, ImageDraw, ImageFont

    h = max(im.shape[0] for im in images)
    title_h = 24 if titles else 0
    w = sum(im.shape[1] for im in images) + gap * (len(images) - 1)
    canvas = Image.new("RGB", (w, h + title_h), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    try:  # Pillow >= 10.1 with FreeType: a legible 15 px font; else the bitmap default (~11 px)
        font = ImageFont.load_default(size=15)
    except (TypeError, OSError, ImportError):
        font = ImageFont.load_default()
    x = 0
    for i, im in enumerate(images):
        canvas.paste(Image.fromarray(np.ascontiguousarray(im, dtype=np.uint8)), (x, title_h))
        if titles:
            draw.text((x + 8, 4), titles[i], fill=(0, 0, 0), font=font)
        x += im.shape[1] + gap
    return np.asarray(canvas)


def bev_map(labels: np.ndarray, include_noise: bool = False) -> np.ndarray:
    """Top-most drawn class per column: ``(X, Y)`` uint8, 17 where a column is empty.

    Classes 1..16 are drawn (0 too with ``include_noise``); 17 and other values are see-through.
    """
    from ..core.classes import EMPTY, NOISE

    lab = np.asarray(labels)
    if lab.ndim != 3:
        raise ValueError(f"labels must be a 3-D (X, Y, Z) volume, got shape {lab.shape}")
    drawn = (lab >= (NOISE if include_noise else 1)) & (lab < EMPTY)
    Z = lab.shape[2]
    top = Z - 1 - np.argmax(drawn[:, :, ::-1], axis=2)  # highest drawn z per column
    out = np.take_along_axis(lab, top[:, :, None], axis=2)[:, :, 0].astype(np.uint8)
    out[~drawn.any(axis=2)] = EMPTY
    return out


def bev_image(labels: np.ndarray, include_noise: bool = False, scale: int = 1) -> np.ndarray:
    """RGB BEV image ``(X*scale, Y*scale, 3)`` uint8 of :func:`bev_map`, +x up and +y left; empty is white."""
    from .mesh import palette_colors

    top = bev_map(labels, include_noise)
    rgb = np.round(palette_colors(top) * 255).astype(np.uint8)
    rgb = rgb[::-1, ::-1]  # row = X-1-x (forward up), col = Y-1-y (left on the left)
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    return np.ascontiguousarray(rgb)


def save_png(image: np.ndarray, path, overwrite: bool = False) -> Path:
    """Write an RGB image ``(H, W, 3)`` uint8 as PNG, atomically (:func:`quadtk.io.atomic.atomic_path`)."""
    from PIL import Image

    from ..io.atomic import atomic_path

    with atomic_path(path, overwrite) as tmp:
        Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(tmp, format="PNG")
    return Path(path)


def _labels_of(item, grid, bev_method: str):
    """Label volume of an item for BEV maps."""
    from ..core.superquadrics import Superquadrics
    from ..io.grids import OccupancyGrid
    from .mesh import primitives_to_labels

    if isinstance(item, OccupancyGrid):
        return item.labels
    if not isinstance(item, Superquadrics):
        raise TypeError(f"cannot map a {type(item).__name__}")
    if grid is None:
        raise ValueError("a BEV map of superquadrics needs a grid spec (none in the primitives file)")
    if bev_method == "mixture":
        from ..ops import superquadric_mixture

        out = superquadric_mixture(item.map(lambda t: t[:1].float()), grid, semantics=True)
        return out.labels()[0].to("cpu").numpy().astype(np.uint8)
    if bev_method == "iso":
        return primitives_to_labels(item, grid)
    raise ValueError(f"unknown BEV method {bev_method!r}; use 'mixture' or 'iso'")


def render_to_png(
    item,
    out,
    compare=None,
    view: str = "perspective",
    grid=None,
    titles: tuple[str, str] = ("ground truth", "fit"),
    width: int = 960,
    height: int = 720,
    resolution: int = 24,
    min_opacity: float = 0.05,
    bev_method: str = "mixture",
    overwrite: bool = False,
) -> Path:
    """Render ``item`` (and ``compare`` beside it, same viewpoint) to the PNG ``out``.

    Args:
        item, compare: ``Superquadrics`` (shapes ``(B, P, ...)``, scene 0 drawn) or ``OccupancyGrid``.
        view: ``"perspective"`` (Open3D offscreen) or ``"bev"`` (top-most class per column,
            no renderer; superquadrics are voxelised on ``grid`` with the mixture op, or with
            ``bev_method="iso"`` by their own q >= 0.5 regions).
        grid: the grid framing the viewpoint and voxelising superquadrics; defaults to a
            ``OccupancyGrid``'s own grid.

    Raises:
        RenderError: the perspective renderer is unavailable; ``ValueError`` for bad options.
    """
    from ..io.grids import OccupancyGrid

    check_image_size(width, height)
    items = [item] if compare is None else [item, compare]
    if grid is None:
        grid = next((it.grid for it in items if isinstance(it, OccupancyGrid)), None)
    if view == "perspective":
        meshes = [_item_mesh(it, resolution, min_opacity) for it in items]
        lo = np.min([_item_bounds(it, m, grid)[0] for it, m in zip(items, meshes)], axis=0)
        hi = np.max([_item_bounds(it, m, grid)[1] for it, m in zip(items, meshes)], axis=0)
        w = width if compare is None else max(16, width // 2)
        viewpoint = default_viewpoint(lo, hi, aspect=w / height)
        images = [render_meshes([m], w, height, viewpoint) for m in meshes]
    elif view == "bev":
        scale = max(1, min(4, 800 // max(1, (grid.shape[0] if grid is not None else 200))))
        images = [bev_image(_labels_of(it, grid, bev_method), scale=scale) for it in items]
    else:
        raise ValueError(f"unknown view {view!r}; use 'perspective' or 'bev'")
    image = images[0] if compare is None else compose_side_by_side(images, list(titles))
    return save_png(image, out, overwrite=overwrite)


def render_file(src, out, compare=None, view: str = "perspective", titles=None, **kwargs) -> Path:
    """Load ``src`` (and ``compare``) with :func:`quadtk.io.load_scene_file` and :func:`render_to_png` them.

    ``titles`` default to the two paths as given; other keyword arguments go to :func:`render_to_png`.
    """
    from ..io.scenes import load_scene_file

    item, grid = load_scene_file(src)
    other = None
    if compare is not None:
        other, grid2 = load_scene_file(compare)
        grid = grid or grid2
    if titles is None:
        titles = (str(src), str(compare) if compare is not None else "")
    return render_to_png(item, out, compare=other, view=view, grid=grid, titles=tuple(titles), **kwargs)


def display_available() -> str | None:
    """``None`` if a window can be opened (DISPLAY or WAYLAND_DISPLAY set), else the reason."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    return "no display (DISPLAY / WAYLAND_DISPLAY unset); use `quadtk render` for a PNG instead"


def view_file(src, resolution: int = 24, min_opacity: float = 0.05) -> None:
    """Open an interactive Open3D window on a primitives or grid file.

    Raises:
        RenderError: no display is available (one line).
    """
    from ..io.scenes import load_scene_file

    item, _ = load_scene_file(src)
    why = display_available()
    if why:
        raise RenderError(why)
    mesh = _item_mesh(item, resolution, min_opacity)
    import open3d as o3d

    om = mesh.to_open3d()
    om.compute_vertex_normals()
    o3d.visualization.draw_geometries([om], window_name=f"quadtk: {Path(src).name}")


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--worker":
    try:
        _worker_main(Path(sys.argv[2]))
    except RenderError as err:
        print(f"RENDER-ERROR: {err}", file=sys.stderr)
        sys.exit(3)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # the image is on disk; skip Filament's teardown (see module doc)
