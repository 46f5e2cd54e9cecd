"""Scene files of quadtk.io.scenes: the primitives JSON format, and load_scene_file telling
primitives from grids by suffix, with one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from quadtk.core import CLASS_NAMES, GridSpec, Superquadrics
from quadtk.core.random import random_superquadrics
from quadtk.io import OccupancyGrid, save_grid, save_primitives
from quadtk.io import scenes as S

GRID = GridSpec.surroundocc()


def test_primitives_json_round_trip(tmp_path):
    sq = random_superquadrics(5, GRID, seed=0, dtype=torch.float64)
    grid = GridSpec.surroundocc()
    path = S.write_primitives_json(sq, tmp_path / "p.json", grid=grid, metadata={"source": "test"})
    doc = json.loads(path.read_text())
    p0 = doc["primitives"][0]
    assert set(p0) == {"index", "mean", "scale", "quat", "eps1", "eps2", "opacity", "class_id", "class_name", "probs"}
    assert p0["class_name"] == CLASS_NAMES[p0["class_id"]] and len(p0["probs"]) == 17
    back, g2, meta = S.read_primitives_json(path)
    assert g2 == grid and meta == {"source": "test"}
    for k, v in sq.tensors().items():
        torch.testing.assert_close(getattr(back, k), v)
    with pytest.raises(FileExistsError):
        S.write_primitives_json(sq, path)


def test_read_primitives_json_rejects_bad_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(S.SceneFileError, match="not valid JSON"):
        S.read_primitives_json(bad)
    bad.write_text(json.dumps({"format": "other"}))
    with pytest.raises(S.SceneFileError, match="not a quadtk"):
        S.read_primitives_json(bad)
    bad.write_text(json.dumps({"format": S.JSON_FORMAT, "primitives": [{"mean": [0, 0]}]}))
    with pytest.raises(S.SceneFileError, match="malformed"):
        S.read_primitives_json(bad)


def test_json_of_one_scene_of_a_batch(tmp_path):
    sq = random_superquadrics(3, GRID, batch_size=2, seed=1, dtype=torch.float64)
    S.write_primitives_json(sq, tmp_path / "b1.json", batch_index=1)
    back, grid, meta = S.read_primitives_json(tmp_path / "b1.json")
    assert grid is None and meta == {}
    torch.testing.assert_close(back.means[0], sq.means[1])
    with pytest.raises(ValueError, match="batch index 2 out of range"):
        S.write_primitives_json(sq, tmp_path / "b2.json", batch_index=2)
    assert not (tmp_path / "b2.json").exists()


def test_load_scene_file_by_suffix(tmp_path):
    sq = random_superquadrics(4, GRID, seed=0)
    S.write_primitives_json(sq, tmp_path / "p.json", grid=GRID)
    save_primitives(tmp_path / "p.safetensors", sq, GRID)
    small = GridSpec((0.0, 0.0, 0.0), 0.5, (4, 5, 3))
    lab = np.full(small.shape, 17, np.uint8)
    lab[1, 2, 0] = 4
    save_grid(tmp_path / "g.npz", OccupancyGrid(lab, small), format="dense")
    for name in ("p.json", "p.safetensors"):
        item, grid = S.load_scene_file(tmp_path / name)
        assert isinstance(item, Superquadrics) and item.num_primitives == 4 and grid == GRID, name
        torch.testing.assert_close(item.means.float(), sq.means)
    item, grid = S.load_scene_file(tmp_path / "g.npz")
    assert isinstance(item, OccupancyGrid) and grid == small == item.grid
    assert item.labels.dtype == np.uint8 and np.array_equal(item.labels, lab)


def test_load_scene_file_errors_are_one_line_naming_the_file_once(tmp_path):
    (tmp_path / "bad.json").write_text("{oops")
    (tmp_path / "bad.safetensors").write_bytes(b"not safetensors")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    np.save(tmp_path / "flat.npy", np.zeros((4, 5), np.float32))
    (tmp_path / "folder.json").mkdir()
    cases = {
        "missing.json": "does not exist",
        "folder.json": "is not a file",
        "bad.json": "is not valid JSON",
        "bad.safetensors": "not a readable primitives file",
        "bad.npy": "unreadable or corrupt .npy",
        "flat.npy": "3-D",
    }
    for name, needle in cases.items():
        with pytest.raises(S.SceneFileError) as info:
            S.load_scene_file(tmp_path / name)
        msg = str(info.value)
        assert needle in msg and "\n" not in msg, (name, msg)
        assert msg.count(str(tmp_path / name)) == 1, msg
