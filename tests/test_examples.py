"""Smoke tests of the numbered scripts in examples/ (each runs as a user would run it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from quadtk.data import default_scene
from quadtk.io import load_grid

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXAMPLES / script), *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_01_default_scene_gt(tmp_path):
    out = tmp_path / "gt" / "default.npy"
    res = _run("01_default_scene_gt.py", out)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f"wrote {out}")
    rows = np.load(out)
    assert rows.ndim == 2 and rows.shape[1] == 4  # SurroundOcc [x, y, z, label] rows
    labels, grid = default_scene()
    back = load_grid(out)
    assert back.grid == grid and np.array_equal(back.labels, labels)
    # an existing file is kept unless --force (in-process: same main())
    sys.path.insert(0, str(EXAMPLES))
    try:
        mod = __import__("01_default_scene_gt")
    finally:
        sys.path.remove(str(EXAMPLES))
    before = out.stat().st_mtime_ns
    assert mod.main([str(out)]) == 1 and out.stat().st_mtime_ns == before
    assert mod.main([str(tmp_path / "dense.npz")]) == 0
    dense = load_grid(tmp_path / "dense.npz")
    assert dense.grid == grid and np.array_equal(dense.labels, labels)


def test_02_fit_and_look(tmp_path):
    res = _run("02_fit_and_look.py", tmp_path / "ex02", "-p", "24", "--iters", "15")
    assert res.returncode == 0, res.stderr
    assert "IoU" in res.stdout and (tmp_path / "ex02" / "scene.ply").stat().st_size > 0
    from quadtk.io import load_primitives

    sq, grid, _ = load_primitives(tmp_path / "ex02" / "primitives.safetensors")
    assert sq.num_primitives == 24 and grid.shape == (64, 64, 16)
    assert (tmp_path / "ex02" / "compare.png").exists() or "no picture" in res.stdout


def test_03_train_and_eval_then_04_predict_and_export(tmp_path):
    res = _run("03_train_and_eval.py", tmp_path / "run", "--small", "--steps", "3", "--data", tmp_path / "data")
    assert res.returncode == 0, res.stderr
    assert "val IoU" in res.stdout and (tmp_path / "run" / "checkpoints" / "last.pt").exists()
    res = _run("04_predict_and_export.py", tmp_path / "run" / "checkpoints" / "last.pt",
               tmp_path / "data" / "synth_infos_val.pkl", tmp_path / "pred")
    assert res.returncode == 0, res.stderr
    (folder,) = (tmp_path / "pred").iterdir()
    for name in ("primitives.safetensors", "prediction.npy", "scene.glb", "bev.png"):
        assert (folder / name).stat().st_size > 0, name
