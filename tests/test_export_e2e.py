"""End to end: `quadtk fit` outputs and ground-truth grid files through `quadtk export` and `quadtk render`.

Everything goes through the real `quadtk` command (``quadtk_cli.main.app``) with CliRunner; meshes are
read back with Open3D and compared with the meshes the library builds from the same files.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from quadtk.core import GridSpec
from quadtk.export import mesh as M
from quadtk.io import OccupancyGrid, load_grid, load_primitives, read_primitives_json, save_grid

o3d = pytest.importorskip("open3d")

MESH_SUFFIXES = ("ply", "obj", "glb")


def _quadtk(*args: str):
    from quadtk_cli.main import app

    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, f"quadtk {' '.join(map(str, args))}: {res.output}"
    return res


def _small_scene() -> OccupancyGrid:
    """32 x 32 x 8 voxels of 0.5 m: road, a car on it, a tree."""
    grid = GridSpec((-8.0, -8.0, -2.0), 0.5, (32, 32, 8))
    lab = np.full(grid.shape, 17, np.uint8)
    lab[:, :, 0] = 11
    lab[:, 20:, 0] = 14
    lab[8:16, 6:10, 1:4] = 4
    lab[20:26, 22:28, 1:7] = 16
    return OccupancyGrid(labels=lab, grid=grid)


def _counts(path) -> tuple[int, int]:
    back = o3d.io.read_triangle_mesh(str(path))
    assert back.has_vertex_colors(), path
    return len(back.vertices), len(back.triangles)


def _glb_position_count(path) -> int:
    """Vertex count stored in a .glb (its POSITION accessors), without Open3D."""
    raw = Path(path).read_bytes()
    assert raw[:4] == b"glTF"
    (n,) = struct.unpack("<I", raw[12:16])
    doc = json.loads(raw[20:20 + n])
    return sum(doc["accessors"][p["attributes"]["POSITION"]]["count"]
               for mesh in doc["meshes"] for p in mesh["primitives"])


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """`quadtk fit` of a small dense .npz grid: (grid file, output folder)."""
    tmp = tmp_path_factory.mktemp("fit")
    src = save_grid(tmp / "scene.npz", _small_scene())
    out = tmp / "fit"
    _quadtk("fit", src, "-p", 8, "--iters", 10, "--out", out, "--quiet")
    assert (out / "primitives.safetensors").exists() and (out / "metrics.json").exists()
    return src, out


def test_export_of_fit_output_all_formats(fitted, tmp_path):
    src, out = fitted
    prims = out / "primitives.safetensors"
    sq, grid, meta = load_primitives(prims)
    assert sq.num_primitives == 8 and grid == load_grid(src).grid
    expect = M.scene_mesh(sq)  # the CLI's defaults: resolution 24, min opacity 0.05
    assert expect.num_triangles > 0
    for suffix in MESH_SUFFIXES:
        path = tmp_path / f"fit.{suffix}"
        res = _quadtk("export", prims, "--out", path)
        assert res.output.strip() == f"wrote {path}"
        assert _counts(path) == (expect.num_vertices, expect.num_triangles), suffix
    per = tmp_path / "per.glb"
    _quadtk("export", prims, "--out", per, "--per-primitive", "--resolution", 16)
    doc_nodes = len(M.primitive_meshes(sq))
    assert _counts(per) == (doc_nodes * (16 * 7 + 2), doc_nodes * 2 * 16 * 7)
    # JSON keeps every primitive and the grid; it reads back to the same parameters
    _quadtk("export", prims, "--out", tmp_path / "fit.json")
    back, g2, _ = read_primitives_json(tmp_path / "fit.json")
    assert g2 == grid
    for k, v in sq.tensors().items():
        np.testing.assert_allclose(getattr(back, k).numpy(), v.numpy(), rtol=1e-6, atol=1e-6)
    assert json.loads((tmp_path / "fit.json").read_text())["primitives"][0]["class_name"]
    # the ground truth grid it was fitted to exports as a voxel mesh
    vm = M.voxel_mesh(load_grid(src).labels, grid)
    _quadtk("export", src, "--out", tmp_path / "gt.ply")
    assert _counts(tmp_path / "gt.ply") == (vm.num_vertices, vm.num_triangles)


def test_render_of_fit_output(fitted, renderer, tmp_path):
    src, out = fitted
    prims = out / "primitives.safetensors"
    _quadtk("render", src, "--compare", prims, "--out", tmp_path / "cmp.png", "--width", 320, "--height", 120)
    with Image.open(tmp_path / "cmp.png") as im:
        assert im.size == (160 + 8 + 160, 120 + 24)
        arr = np.asarray(im.convert("RGB"))
    drawn = (arr[24:] != 255).any(axis=-1)  # below the titles, on the white background
    assert drawn[:, :160].mean() > 0.05 and drawn[:, 168:].mean() > 0.01  # GT voxels | fitted primitives
    _quadtk("render", src, "--compare", prims, "--view", "bev", "--out", tmp_path / "bev.png")
    with Image.open(tmp_path / "bev.png") as im:  # 32 x 32 columns at 4 px, side by side
        assert im.size == (128 + 8 + 128, 128 + 24)


def test_export_and_render_of_surroundocc_default_scene(renderer, tmp_path):
    from quadtk.data import default_scene

    labels, grid = default_scene()
    src = save_grid(tmp_path / "gt.npy", OccupancyGrid(labels=labels, grid=grid, format="surroundocc"),
                    format="surroundocc")
    assert np.load(src).shape[1] == 4  # SurroundOcc rows [x, y, z, label]
    vm = M.voxel_mesh(labels, grid)
    _quadtk("export", src, "--out", tmp_path / "gt.ply")
    assert _counts(tmp_path / "gt.ply") == (vm.num_vertices, vm.num_triangles)
    # Open3D's glTF reader (assimp) joins vertices with equal position, normal and colour; the
    # voxel mesh gives each face its own four corners, so compare the file's own counts, and
    # what Open3D reads with the distinct (position, face normal, colour) corners
    _quadtk("export", src, "--out", tmp_path / "gt.glb")
    assert _glb_position_count(tmp_path / "gt.glb") == vm.num_vertices
    normals = np.repeat(vm.face_normals()[::2], 4, axis=0)  # two triangles per face, four corners
    distinct = len(np.unique(np.concatenate([vm.vertices, normals, np.round(vm.colors * 255)], 1), axis=0))
    assert _counts(tmp_path / "gt.glb") == (distinct, vm.num_triangles)
    _quadtk("render", src, "--out", tmp_path / "gt.png", "--width", 200, "--height", 150)
    with Image.open(tmp_path / "gt.png") as im:
        assert im.size == (200, 150)
        arr = np.asarray(im.convert("RGB"))
    # the default viewpoint fills the frame with the 100 m x 100 m scene: drawn pixels reach
    # within a few pixels of both side edges
    drawn = (arr != 255).any(axis=-1)
    cols = np.nonzero(drawn.any(axis=0))[0]
    assert cols.min() <= 10 and cols.max() >= 200 - 11, (cols.min(), cols.max())
    _quadtk("render", src, "--view", "bev", "--out", tmp_path / "bev.png")
    with Image.open(tmp_path / "bev.png") as im:
        assert im.size == (800, 800)  # 200 x 200 columns at 4 px
