"""benchmarks/bench_objects.py: a tiny run without MPS, the object builders, the superquadric voxeliser
and the MPS driver's input conventions (with a stand-in MPS.py, where an MPS interpreter is configured)."""

import json
import math
import os

import numpy as np
import pytest

from benchmarks import bench_objects
from benchmarks._objects import MESHES, dilate, mesh_objects, named_objects, shape_objects
from quadtk.core import superquadric_volume


def test_bench_objects_quick_without_mps(tmp_path):
    out, js = tmp_path / "B.md", tmp_path / "r.json"
    res = bench_objects.main(["--quick", "--no-write", "--mps", str(tmp_path / "missing"), "--output", str(out),
                              "--json", str(js)])
    r = res["results"]
    assert r["mps_skipped"].startswith("MPS skipped") and r["mps"] == {}
    names = [row["object"] for row in r["rows"]]
    assert names == list(MESHES)  # the real meshes by default
    assert [row["P"] for row in r["rows"]] == [bench_objects.FALLBACK_P] * len(MESHES)
    for row in r["rows"]:
        assert 0.0 <= row["iou"] <= 1.0 and row["seconds"] > 0 and 1 <= row["iterations"] <= 4
        assert row["iou"] == pytest.approx(row["fit_iou"], abs=1e-6)  # one class: the fit's IoU is the binary IoU
    hdr, rows = res["table"]
    assert len(rows) == len(MESHES) and rows[0][2] == "skipped" and len(hdr) == len(rows[0])
    md = res["markdown"]
    assert md.startswith(bench_objects.MARK_START) and md.endswith(bench_objects.MARK_END)
    assert "MPS skipped: no MPS.py in" in md and "1 BLAS thread" in md
    assert not out.exists() and not js.exists()
    json.dumps(bench_objects.raw(r, res["meta"]))  # the raw results are JSON


def test_bench_objects_quick_procedural_objects_and_the_thin_one_at_its_own_budget(tmp_path):
    res = bench_objects.main(["--quick", "--no-write", "--mps", str(tmp_path / "missing"), "--objects", "insect,nut"])
    rows = res["results"]["rows"]
    assert [row["object"] for row in rows] == ["insect", "insect", "nut"]  # the thin-limbed one also at P = 16
    assert [row["P"] for row in rows] == [bench_objects.FALLBACK_P, 16, bench_objects.FALLBACK_P]
    assert res["table"][1][1][2] == ""  # its second row repeats no MPS cells


def test_real_meshes_voxelise_as_solids_inside_their_margin():
    """Each mesh of pybullet's data is scaled so that its longest side spans n - 4 voxels: a solid
    with nothing in the two-voxel margin (rays leaking through a hole would fill voxels up to the
    border), filling its own box partly, the same voxels every time."""
    n = 32
    objs = mesh_objects(n)
    assert [o["name"] for o in objs] == list(MESHES)
    for o in objs:
        occ = o["occ"]
        assert occ.shape == (n, n, n) and o["occupied"] == int(occ.sum()) > 0
        ijk = np.argwhere(occ)
        assert ijk.min() >= 1 and ijk.max() <= n - 2, o["name"]  # inside the margin (one voxel of slack)
        span = ijk.max(0) - ijk.min(0) + 1
        assert span.max() >= n - 6, o["name"]  # the longest side fills the grid
        assert 0.05 < occ.sum() / np.prod(span) < 0.95, o["name"]  # a solid, not its box and not a shell
    again = named_objects(n, ["duck", "insect"])
    assert np.array_equal(again[0]["occ"], objs[1]["occ"]) and again[1]["name"] == "insect"
    with pytest.raises(ValueError, match="unknown object"):
        named_objects(n, ["teapot"])


def test_bad_options_are_one_line_errors(tmp_path, capsys):
    (tmp_path / "MPS.py").write_text("")
    for argv, msg in ((["--mps", str(tmp_path), "--mps-python", str(tmp_path / "nope")], "not an executable file"),
                      (["--objects", "insect,teapot"], "unknown teapot"),
                      (["--size", "8"], "at least 16")):
        with pytest.raises(SystemExit) as e:
            bench_objects.main(["--no-write", *argv])
        assert e.value.code == 2 and msg in capsys.readouterr().err


def _neighbours26(mask):
    n = mask.shape
    p = np.pad(mask, 1).astype(int)
    cnt = sum(p[dx:dx + n[0], dy:dy + n[1], dz:dz + n[2]] for dx in range(3) for dy in range(3) for dz in range(3))
    return cnt - mask


@pytest.mark.parametrize("n", [32, 64])
def test_insect_limbs_are_one_voxel_thick_and_diagonal(n):
    o = shape_objects(n, ["insect"])[0]
    assert len(o["lines"]) == 14  # six legs of two segments, two antennae
    for line, d in zip(o["lines"], o["segments"]):
        dom = int(np.argmax(np.abs(d)))
        steps = np.diff(line, axis=0)
        assert np.all(np.abs(steps) <= 1) and np.all(np.abs(steps[:, dom]) == 1)  # 26-path, one voxel per slice
        assert np.sum(np.abs(d) >= 0.25 * np.linalg.norm(d)) >= 2  # diagonal: not along a grid axis
    limbs = o["thin"]
    assert limbs.sum() > 4 * n and not (limbs & o["body"]).any()
    knees = np.zeros_like(limbs)
    knees[tuple(o["joints"].T)] = True
    free = limbs & ~dilate(o["body"]) & ~dilate(dilate(knees))
    assert free.sum() > 0.7 * limbs.sum()
    # one voxel thick: off the body and the knees, a limb voxel has at most two limb voxels around it
    assert _neighbours26(limbs)[free].max() <= 2
    # and never a 6-neighbour on both sides across the limb (the two axes but its dominant one)
    for line, d in zip(o["lines"], o["segments"]):
        v = line[free[tuple(line.T)]]
        for axis in set(range(3)) - {int(np.argmax(np.abs(d)))}:
            e = np.eye(3, dtype=int)[axis]
            assert not (limbs[tuple((v + e).T)] & limbs[tuple((v - e).T)]).any()


def test_nut_has_a_bore():
    n = 64
    o = shape_objects(n, ["nut"])[0]
    g, occ = o["geometry"], o["occ"]
    c = n // 2
    zs = np.arange(n)[np.abs(np.arange(n) + 0.5 - c) < g["height"] / 2]
    assert len(zs) > 10
    assert not occ[c - 1:c + 1, c - 1:c + 1, :].any()  # the bore's centre column is empty ...
    r = 0.5 * (g["bore"] + g["apothem"])  # ... and the ring around it full
    for a in np.linspace(0, 2 * math.pi, 24, endpoint=False):
        i, j = int(c + r * math.cos(a)), int(c + r * math.sin(a))
        assert occ[i, j, zs].all()
        i, j = int(c + 0.7 * g["bore"] * math.cos(a)), int(c + 0.7 * g["bore"] * math.sin(a))
        assert not occ[i, j, :].any()


def test_plates_and_objects_are_deterministic():
    a, b = shape_objects(32), shape_objects(32)
    assert [o["name"] for o in a] == list(bench_objects.SHAPES)
    assert all(np.array_equal(x["occ"], y["occ"]) and x["occupied"] > 0 for x, y in zip(a, b))
    plane = a[2]
    for name, p in plane["plates"].items():  # 1 or 2 voxels in each column across the plate
        assert p["mask"].any() and p["mask"].sum(axis=p["axis"]).max() == p["thickness"], name


def _row(eps, semi, euler, t):
    return [eps, eps, *semi, *euler, *t]


def test_voxeliser_box_like_superquadric():
    semi = (6.0, 4.0, 3.0)
    # axis-aligned, faces on voxel boundaries: exactly the 12 x 8 x 6 box
    occ = bench_objects.superquadric_voxels([_row(0.1, semi, (0, 0, 0), (16, 16, 16))], (32, 32, 32))
    assert occ.sum() == 12 * 8 * 6 and occ[10:22, 12:20, 13:19].all()
    # rotated: the analytic volume within a few %
    occ = bench_objects.superquadric_voxels([_row(0.1, semi, (0.5, 0.3, 0.2), (15.3, 16.2, 16.7))], (32, 32, 32))
    assert occ.sum() == pytest.approx(superquadric_volume(semi, 0.1, 0.1), rel=0.04)


def test_voxeliser_ellipsoid_and_euler_order():
    semi = (10.0, 7.0, 5.0)
    occ = bench_objects.superquadric_voxels([_row(1.0, semi, (0.4, -0.3, 0.9), (20.2, 19.7, 20.4))], (40, 40, 40))
    assert occ.sum() == pytest.approx(4 / 3 * math.pi * 350, rel=0.03)
    # Euler angles (Z, Y, X): a turn about z by 90 degrees puts the long axis along y
    occ = bench_objects.superquadric_voxels([_row(0.1, (8.0, 2.0, 2.0), (math.pi / 2, 0, 0), (16, 16, 16))], (32, 32, 32))
    assert occ.any(axis=(0, 2)).sum() == 16 and occ.any(axis=(1, 2)).sum() == 4
    R = bench_objects.euler_zyx((0.3, 0.2, 0.1))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    # two primitives: the union; one outside the grid adds nothing
    two = bench_objects.superquadric_voxels([_row(1.0, (3, 3, 3), (0, 0, 0), (8, 8, 8)),
                                             _row(1.0, (3, 3, 3), (0, 0, 0), (24, 24, 24)),
                                             _row(1.0, (3, 3, 3), (0, 0, 0), (90, 8, 8))], (32, 32, 32))
    one = bench_objects.superquadric_voxels([_row(1.0, (3, 3, 3), (0, 0, 0), (8, 8, 8))], (32, 32, 32))
    assert two.sum() == 2 * one.sum()


STAND_IN_MPS = '''
import numpy as np

def mps(sdf, voxel_grid, **kwargs):
    """Stand-in for MPS: checks the input and returns one primitive at the centroid of the deepest points."""
    n = int(voxel_grid["size"][0])
    assert voxel_grid["points"].shape == (3, n ** 3) and sdf.shape == (n ** 3,)
    assert np.isclose(voxel_grid["truncation"], 1.2 * voxel_grid["interval"])
    assert np.isclose(sdf.min(), -voxel_grid["truncation"]) and np.isclose(sdf.max(), voxel_grid["truncation"])
    t = voxel_grid["points"][:, sdf <= sdf.min() + 1e-12].mean(axis=1)
    h = voxel_grid["interval"]
    return [np.array([0.5, 1.0, h, 2 * h, 3 * h, 0.1, 0.2, 0.3, *t])]
'''


def test_mps_driver_conventions(tmp_path):
    """The driver's SDF, point order and unit conversion, with a stand-in MPS.py (needs an interpreter
    with numpy, scipy and scikit-image: ``QUADTK_MPS_PYTHON``; skipped without one)."""
    python = os.environ.get("QUADTK_MPS_PYTHON")
    if not python or bench_objects.check_mps_python(python):
        pytest.skip("no MPS interpreter (set QUADTK_MPS_PYTHON to one with numpy, scipy and scikit-image)")
    (tmp_path / "MPS.py").write_text(STAND_IN_MPS)
    occ = np.zeros((16, 16, 16), bool)
    occ[2:9, 5:10, 9:14] = True  # 7 x 5 x 5 voxels: those 2 or more deep (SDF clipped) centre on voxel (5, 7, 11)
    res = bench_objects.run_mps(occ, tmp_path, python, timeout=120)
    assert "error" not in res, res
    assert res["P"] == 1 and res["threads"]["OPENBLAS_NUM_THREADS"] == "1"
    row = np.array(res["primitives"][0])
    assert np.allclose(row[:8], [0.5, 1.0, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3]) and np.allclose(row[8:], [5.5, 7.5, 11.5])
    # an MPS.py that fails is reported in one line
    (tmp_path / "MPS.py").write_text("def mps(sdf, grid):\n    raise RuntimeError('no luck')\n")
    assert bench_objects.run_mps(occ, tmp_path, python, timeout=120)["error"].endswith("RuntimeError: no luck")


def test_mps_python_check(tmp_path):
    script = tmp_path / "py"
    script.write_text("#!/bin/sh\nexit 3\n")
    assert "not an executable file" in bench_objects.check_mps_python(str(script))
    script.chmod(0o755)
    assert "cannot import MPS's dependencies" in bench_objects.check_mps_python(str(script))
