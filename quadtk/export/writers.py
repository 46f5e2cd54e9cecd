"""Atomic file writers: meshes (.ply/.obj/.glb/.gltf) and point clouds (.ply); ``quadtk export``.

Every writer writes to a temporary file in the destination folder (same extension, so Open3D
picks the right format) and moves it into place with ``os.replace``: a reader never sees a
half-written file. An existing destination is refused (``FileExistsError``) unless
``overwrite=True``.

Formats: merged meshes go through ``open3d.io.write_triangle_mesh`` for .ply and .obj. glTF
(.glb/.gltf) is written by :func:`_write_gltf` here because Open3D 0.20's own .glb output
cannot be read back (its BIN data is stored as a data URI that Assimp rejects, and the index
accessor's ``max`` is wrong). Per-primitive files keep each primitive's index and class: PLY
as integer vertex properties ``primitive`` and ``class_id``, OBJ as named objects
(``o prim00012_car``), glTF as one named node per primitive with ``extras``.
"""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np

from ..core.superquadrics import Superquadrics
from ..io.atomic import atomic_path
from ..io.scenes import load_scene_file, write_primitives_json
from .mesh import Mesh, PrimitiveMesh, primitive_meshes, scene_mesh, voxel_mesh, voxel_points

MESH_FORMATS = ("ply", "obj", "glb", "gltf")

__all__ = ["MESH_FORMATS", "write_mesh", "write_primitive_meshes", "write_point_cloud", "export_file"]


# ---------------------------------------------------------------------------------------
# Atomic writing
# ---------------------------------------------------------------------------------------


def _format_of(path, fmt: str | None) -> str:
    f = (fmt or Path(path).suffix.lstrip(".")).lower()
    if f not in MESH_FORMATS:
        raise ValueError(f"unsupported mesh format {f!r}; choose one of {', '.join(MESH_FORMATS)}")
    return f


# ---------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------


def write_mesh(mesh: Mesh, path, overwrite: bool = False, fmt: str | None = None) -> Path:
    """Write a :class:`Mesh` (vertices, triangles, vertex colours) to ``path``.

    The format comes from ``fmt`` or the suffix (.ply, .obj, .glb, .gltf). A mesh with
    ``vertex_attrs`` written as PLY keeps them as integer vertex properties.

    Returns:
        The written path.
    """
    f = _format_of(path, fmt)
    with atomic_path(path, overwrite) as tmp:
        if f in ("glb", "gltf"):
            _write_gltf([("scene", mesh, None)], tmp, binary=(f == "glb"))
        elif f == "ply" and mesh.vertex_attrs:
            _write_ply(mesh, tmp)
        else:
            _write_open3d(mesh, tmp)
    return Path(path)


def write_primitive_meshes(prims: list[PrimitiveMesh], path, overwrite: bool = False, fmt: str | None = None) -> Path:
    """Write one mesh per primitive, keeping each one's index and class (see module doc)."""
    f = _format_of(path, fmt)
    with atomic_path(path, overwrite) as tmp:
        if f in ("glb", "gltf"):
            parts = [
                (p.name, p.mesh, {"index": p.index, "class_id": p.class_id, "class_name": p.class_name})
                for p in prims
            ]
            _write_gltf(parts, tmp, binary=(f == "glb"))
        elif f == "obj":
            _write_obj_groups(prims, tmp)
        else:
            merged = Mesh.concatenate(
                [
                    Mesh(
                        p.mesh.vertices, p.mesh.triangles, p.mesh.colors,
                        {
                            "primitive": np.full(p.mesh.num_vertices, p.index, np.int64),
                            "class_id": np.full(p.mesh.num_vertices, p.class_id, np.int64),
                        },
                    )
                    for p in prims
                ]
            )
            if not prims:
                merged.vertex_attrs = {"primitive": np.zeros(0, np.int64), "class_id": np.zeros(0, np.int64)}
            _write_ply(merged, tmp)
    return Path(path)


def write_point_cloud(points: np.ndarray, colors: np.ndarray | None, path, overwrite: bool = False) -> Path:
    """Write points ``(N, 3)`` with optional colours ``(N, 3)`` in [0, 1] through Open3D (.ply/.pcd/.xyz...)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64))
    with atomic_path(path, overwrite) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pc):
            raise OSError(f"Open3D could not write {path}")
    return Path(path)


def _write_open3d(mesh: Mesh, tmp: Path) -> None:
    import open3d as o3d

    om = mesh.to_open3d()
    if mesh.num_triangles:
        om.compute_vertex_normals()
        om.triangle_normals = o3d.utility.Vector3dVector(np.zeros((0, 3)))  # OBJ cannot store them
    ok = o3d.io.write_triangle_mesh(str(tmp), om, write_ascii=False, compressed=False, write_vertex_normals=True,
                                    write_vertex_colors=mesh.colors is not None, write_triangle_uvs=False,
                                    print_progress=False)
    if not ok:
        raise OSError(f"Open3D could not write {tmp.suffix} file")


def _colors_u8(mesh: Mesh) -> np.ndarray:
    if mesh.colors is None:
        return np.full((mesh.num_vertices, 3), 200, np.uint8)
    return np.clip(np.round(np.asarray(mesh.colors) * 255.0), 0, 255).astype(np.uint8)


def _write_ply(mesh: Mesh, tmp: Path) -> None:
    """Binary little-endian PLY with float xyz, uchar rgb and int32 ``vertex_attrs``."""
    attrs = {k: np.asarray(v, dtype=np.int32) for k, v in mesh.vertex_attrs.items()}
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields += [(k, "<i4") for k in attrs]
    vert = np.empty(mesh.num_vertices, dtype=fields)
    for a, name in enumerate("xyz"):
        vert[name] = mesh.vertices[:, a]
    rgb = _colors_u8(mesh)
    for a, name in enumerate(("red", "green", "blue")):
        vert[name] = rgb[:, a]
    for k, v in attrs.items():
        vert[k] = v
    face = np.empty(mesh.num_triangles, dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = mesh.triangles
    ptype = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by quadtk",
              f"element vertex {mesh.num_vertices}"]
    header += [f"property {ptype[t]} {n}" for n, t in fields]
    header += [f"element face {mesh.num_triangles}", "property list uchar int vertex_indices", "end_header"]
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def _write_obj_groups(prims: list[PrimitiveMesh], tmp: Path) -> None:
    """OBJ with one named object per primitive and ``v x y z r g b`` vertex colours."""
    with open(tmp, "w", encoding="ascii") as fh:
        fh.write("# written by quadtk: one object per superquadric, named prim<index>_<class>\n")
        base = 1
        for p in prims:
            m = p.mesh
            fh.write(f"o {p.name}\n")
            cols = m.colors if m.colors is not None else np.full((m.num_vertices, 3), 0.8)
            vc = np.concatenate([m.vertices, cols], axis=1)
            np.savetxt(fh, vc, fmt="v %.6f %.6f %.6f %.4f %.4f %.4f")
            np.savetxt(fh, m.triangles + base, fmt="f %d %d %d")
            base += m.num_vertices


def _write_gltf(parts: list[tuple[str, Mesh, dict | None]], tmp: Path, binary: bool) -> None:
    """glTF 2.0 with one node + mesh per part (POSITION, NORMAL, COLOR_0, uint32 indices)."""
    blobs: list = []  # arrays and padding bytes, in buffer order
    offset = 0
    views, accessors, meshes, nodes = [], [], [], []

    def add(arr: np.ndarray, target: int, comp: int, typ: str, minmax: bool = False) -> int:
        nonlocal offset
        data = np.ascontiguousarray(arr)  # kept as an array: written to the file without copies
        nbytes = int(data.nbytes)
        pad = (-nbytes) % 4
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": nbytes, "target": target})
        blobs.append(data)
        if pad:
            blobs.append(b"\0" * pad)
        offset += nbytes + pad
        acc = {"bufferView": len(views) - 1, "componentType": comp, "count": int(arr.shape[0]), "type": typ}
        if minmax:
            acc["min"] = [float(v) for v in arr.min(axis=0)]
            acc["max"] = [float(v) for v in arr.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    for name, mesh, extras in parts:
        if mesh.num_vertices == 0 or mesh.num_triangles == 0:
            continue
        pos = mesh.vertices.astype(np.float32)
        attrs = {"POSITION": add(pos, 34962, 5126, "VEC3", minmax=True)}
        attrs["NORMAL"] = add(mesh.vertex_normals().astype(np.float32), 34962, 5126, "VEC3")
        if mesh.colors is not None:
            attrs["COLOR_0"] = add(np.asarray(mesh.colors, dtype=np.float32), 34962, 5126, "VEC3")
        idx = add(mesh.triangles.astype(np.uint32).reshape(-1), 34963, 5125, "SCALAR")
        accessors[idx]["max"] = [int(mesh.triangles.max())]
        accessors[idx]["min"] = [int(mesh.triangles.min())]
        m = {"name": name, "primitives": [{"attributes": attrs, "indices": idx, "mode": 4, "material": 0}]}
        node = {"name": name, "mesh": len(meshes)}
        if extras:
            node["extras"] = extras
        meshes.append(m)
        nodes.append(node)
    doc = {
        "asset": {"version": "2.0", "generator": "quadtk"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": [{"name": "vertex_color", "pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1],
                                                                       "metallicFactor": 0.0, "roughnessFactor": 0.9}}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": offset}],
    }
    if not nodes:  # glTF forbids empty arrays
        for key in ("nodes", "meshes", "accessors", "bufferViews", "buffers"):
            doc.pop(key)
        doc["scenes"] = [{}]
    if binary:
        js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
        js += b" " * ((-len(js)) % 4)
        total = 12 + 8 + len(js) + (8 + offset if offset else 0)
        with open(tmp, "wb") as fh:
            fh.write(struct.pack("<4sII", b"glTF", 2, total))
            fh.write(struct.pack("<I4s", len(js), b"JSON") + js)
            if offset:
                fh.write(struct.pack("<I4s", offset, b"BIN\0"))
                for piece in blobs:
                    fh.write(memoryview(piece).cast("B") if isinstance(piece, np.ndarray) else piece)
    else:
        if nodes:
            blob = b"".join(p.tobytes() if isinstance(p, np.ndarray) else p for p in blobs)
            doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode("ascii")
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, separators=(",", ":"))


# ---------------------------------------------------------------------------------------
# The export entry point
# ---------------------------------------------------------------------------------------


def export_file(
    src,
    out,
    fmt: str | None = None,
    per_primitive: bool = False,
    resolution: int = 24,
    min_opacity: float = 0.05,
    points: bool = False,
    overwrite: bool = False,
) -> Path:
    """Export a primitives or grid file (see :func:`quadtk.io.load_scene_file`) to ``out``.

    Args:
        fmt: ``ply``, ``obj``, ``glb``, ``gltf`` or ``json`` (default: from the suffix of ``out``).
        per_primitive: one mesh per primitive with index and class kept (superquadrics only).
        points: write a grid's voxel centres as a coloured point cloud (.ply) instead of cubes.

    Raises:
        SceneFileError, ValueError, FileExistsError: with one-line messages.
    """
    item, grid = load_scene_file(src)
    f = (fmt or Path(out).suffix.lstrip(".")).lower()
    if f == "json":
        if not isinstance(item, Superquadrics):
            raise ValueError("JSON export is for superquadrics; a voxel grid exports as ply, obj, glb or gltf")
        return write_primitives_json(item, out, grid=grid, overwrite=overwrite)
    _format_of(out, f)
    if isinstance(item, Superquadrics):
        if points:
            raise ValueError("--points is for voxel grids")
        if per_primitive:
            return write_primitive_meshes(primitive_meshes(item, resolution, min_opacity), out, overwrite, f)
        return write_mesh(scene_mesh(item, resolution, min_opacity), out, overwrite, f)
    if per_primitive:
        raise ValueError("--per-primitive is for superquadrics, not voxel grids")
    if points:
        if f != "ply":
            raise ValueError("point clouds are written as .ply")
        pts, cols = voxel_points(item.labels, item.grid)
        return write_point_cloud(pts, cols, out, overwrite)
    return write_mesh(voxel_mesh(item.labels, item.grid), out, overwrite, f)
