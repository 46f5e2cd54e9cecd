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
