"""Mesh and point-cloud files of quadtk.export.writers: round trips through Open3D, per-primitive
metadata (PLY vertex properties, OBJ objects, glTF nodes), atomic writes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from quadtk.core import GridSpec
from quadtk.core.random import random_superquadrics
from quadtk.export import mesh as M
from quadtk.export import writers as W

o3d = pytest.importorskip("open3d")


def _scene(P: int):
    return random_superquadrics(P, GridSpec((-10.0, -10.0, -10.0), 0.5, (40, 40, 40)), seed=P)


@pytest.mark.parametrize("fmt", W.MESH_FORMATS)
def test_mesh_files_round_trip(tmp_path, fmt):
    sq = _scene(6)
    mesh = M.scene_mesh(sq, min_opacity=0)
    out = W.write_mesh(mesh, tmp_path / f"scene.{fmt}")
    back = o3d.io.read_triangle_mesh(str(out))
    assert (len(back.vertices), len(back.triangles)) == (mesh.num_vertices, mesh.num_triangles)
    assert back.has_vertex_colors()
    prims = M.primitive_meshes(sq, min_opacity=0)
    out2 = W.write_primitive_meshes(prims, tmp_path / f"prims.{fmt}")
    back2 = o3d.io.read_triangle_mesh(str(out2))
    assert (len(back2.vertices), len(back2.triangles)) == (mesh.num_vertices, mesh.num_triangles)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"prims.{fmt}", f"scene.{fmt}"]  # no temp files left
    with pytest.raises(FileExistsError):
        W.write_mesh(mesh, out)
    W.write_mesh(M.scene_mesh(sq.select(slice(0, 2)), min_opacity=0), out, overwrite=True)
    assert len(o3d.io.read_triangle_mesh(str(out)).triangles) == 2 * mesh.num_triangles // 6


def test_per_primitive_metadata_kept(tmp_path):
    sq = _scene(4)
    prims = M.primitive_meshes(sq, min_opacity=0)
    W.write_primitive_meshes(prims, tmp_path / "p.ply")
    raw = (tmp_path / "p.ply").read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    assert b"property int primitive" in header and b"property int class_id" in header
    nv = prims[0].mesh.num_vertices
    types = {b"float": "<f4", b"uchar": "u1", b"int": "<i4"}
    props = [ln.split() for ln in header.split(b"element face")[0].splitlines() if ln.startswith(b"property")]
    dt = np.dtype([(p[2].decode(), types[p[1]]) for p in props])
    vert = np.frombuffer(body[: dt.itemsize * 4 * nv], dtype=dt)
    assert np.array_equal(vert["primitive"], np.repeat(np.arange(4), nv))
    assert np.array_equal(vert["class_id"], np.repeat([p.class_id for p in prims], nv))
    W.write_primitive_meshes(prims, tmp_path / "p.obj")
    names = [ln.split()[1] for ln in (tmp_path / "p.obj").read_text().splitlines() if ln.startswith("o ")]
    assert names == [p.name for p in prims]
    W.write_primitive_meshes(prims, tmp_path / "p.gltf")
    doc = json.loads((tmp_path / "p.gltf").read_text())
    assert [n["name"] for n in doc["nodes"]] == [p.name for p in prims]
    assert doc["nodes"][2]["extras"] == {"index": 2, "class_id": prims[2].class_id, "class_name": prims[2].class_name}


def test_point_cloud_writer(tmp_path):
    pts = np.random.default_rng(0).random((50, 3))
    W.write_point_cloud(pts, np.ones((50, 3)) * 0.5, tmp_path / "pc.ply")
    back = o3d.io.read_point_cloud(str(tmp_path / "pc.ply"))
    assert len(back.points) == 50 and back.has_colors()
