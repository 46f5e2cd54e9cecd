"""Tests of ground-truth grid I/O (quadtk.io.grids): formats, round trips, errors, atomic writes."""

from __future__ import annotations

import os

import numpy as np
import pytest

from quadtk.core.classes import EMPTY, NOISE
from quadtk.core.grid import GridSpec
from quadtk.data.scenes import generate_scene
from quadtk.io import grids as grids_mod
from quadtk.io.grids import DEFAULT_OCCUPIED_CLASS, GridFormatError, OccupancyGrid, load_grid, save_grid

LIDAR_NAME = "n015-2018-07-18-11-07-57+0800__LIDAR_TOP__1531883530449377.pcd.bin.npy"


@pytest.fixture(scope="module")
def scene():
    return generate_scene(5)


def rows_of(labels) -> np.ndarray:
    """SurroundOcc rows of a volume on the SurroundOcc grid."""
    return OccupancyGrid(labels, GridSpec.surroundocc()).to_sparse()


def occ3d_volume(seed=3):
    """An Occ3D-like frame: semantics on the Occ3D grid, with 'others' (0) voxels."""
    sem = generate_scene(seed, GridSpec.occ3d())
    rng = np.random.default_rng(seed)
    cam = rng.random(sem.shape) < 0.7
    lidar = rng.random(sem.shape) < 0.5
    return sem, lidar.astype(np.uint8), cam.astype(np.uint8)


def write_occ3d(root, sem, lidar, cam, **extra):
    path = root / "gts" / "scene-0061" / "e93e98b63d3b40209056d129dc53ceee" / "labels.npz"
    path.parent.mkdir(parents=True)
    np.savez_compressed(path, semantics=sem, mask_lidar=lidar, mask_camera=cam, **extra)
    return path


# -- SurroundOcc ------------------------------------------------------------------------------
def test_surroundocc_real_layout_round_trip(tmp_path, scene):
    path = tmp_path / "nuscenes_occ" / "samples" / LIDAR_NAME
    path.parent.mkdir(parents=True)
    rows = rows_of(scene)
    np.save(path, rows)
    occ = load_grid(path)
    assert occ.format == "surroundocc" and occ.grid == GridSpec.surroundocc()
    assert occ.labels.dtype == np.uint8 and np.array_equal(occ.labels, scene)
    assert occ.mask is None and occ.source == str(path) and not occ.binary
    out = save_grid(tmp_path / "copy.npy", occ)
    assert np.array_equal(np.load(out), rows)
    assert np.array_equal(load_grid(out).labels, scene)


def test_sparse_rows_round_trip():
    L = generate_scene(2)
    pts = rows_of(L)
    assert pts.ndim == 2 and pts.shape[1] == 4 and pts.dtype == np.int64
    assert pts.shape[0] == int((L != EMPTY).sum())
    assert not (pts[:, 3] == EMPTY).any()
    back = OccupancyGrid.from_sparse(pts)
    assert back.grid == GridSpec.surroundocc() and np.array_equal(back.labels, L) and back.source == ""
    # float rows with integer values are accepted, the later duplicate wins
    rows = np.array([[0, 0, 0, 4], [1, 2, 3, 0], [0, 0, 0, 5]], dtype=np.float32)
    d = OccupancyGrid.from_sparse(rows, GridSpec((0.0, 0.0, 0.0), 1.0, (2, 3, 4))).labels
    assert d[0, 0, 0] == 5 and d[1, 2, 3] == 0 and (d == EMPTY).sum() == 2 * 3 * 4 - 2


@pytest.mark.parametrize(
    "rows, match",
    [
        (np.zeros((3, 3), np.int64), "shape"),
        (np.array([[0, 0, 0, 1.5]]), "non-integer"),
        (np.array([[0, 9, 0, 1]]), "y indices"),
        (np.array([[0, 0, 0, 18]]), "labels"),
        (np.array([[-1, 0, 0, 1]]), "x indices"),
    ],
)
def test_sparse_rows_are_checked(rows, match):
    with pytest.raises(ValueError, match=f"^frame.npy: .*{match}"):
        OccupancyGrid.from_sparse(rows, GridSpec((0.0, 0.0, 0.0), 1.0, (4, 4, 4)), source="frame.npy")


def test_surroundocc_float_rows_and_other_grid(tmp_path, scene):
    path = tmp_path / "gt.npy"
    rows = rows_of(scene).astype(np.float32)  # some tools save float32 rows
    np.save(path, rows[::-1])  # order does not matter
    assert np.array_equal(load_grid(path).labels, scene)
    crop = GridSpec((0.0, 0.0, -5.0), 0.5, (200, 200, 16))
    assert load_grid(path, grid=crop).grid == crop
    small = GridSpec((0.0, 0.0, 0.0), 0.5, (100, 100, 16))
    with pytest.raises(GridFormatError, match="outside the grid"):
        load_grid(path, grid=small)


def test_surroundocc_save_warns_about_lost_grid(tmp_path):
    g = GridSpec((0, 0, 0), 0.4, (4, 4, 4))
    labels = np.full(g.shape, EMPTY, np.uint8)
    labels[1, 2, 3] = 4
    with pytest.warns(UserWarning, match="do not store the grid"):
        save_grid(tmp_path / "g.npy", OccupancyGrid(labels, g))
    back = load_grid(tmp_path / "g.npy", grid=g)
    assert np.array_equal(back.labels, labels)


# -- Occ3D ------------------------------------------------------------------------------------
def test_occ3d_real_layout_and_masks(tmp_path):
    sem, lidar, cam = occ3d_volume()
    path = write_occ3d(tmp_path, sem, lidar, cam)
    occ = load_grid(path)
    assert occ.format == "occ3d" and occ.grid == GridSpec.occ3d()
    # Occ3D's classes are numbered like quadtk's: 0 others -> noise, 17 free -> empty
    assert np.array_equal(occ.labels, sem)
    assert (occ.labels == NOISE).any() and (occ.labels == EMPTY).any()
    assert occ.mask.dtype == bool and np.array_equal(occ.mask, cam.astype(bool))
    assert np.array_equal(load_grid(path, mask="lidar").mask, lidar.astype(bool))
    assert load_grid(path, mask="none").mask is None
    with pytest.raises(ValueError, match="mask"):
        load_grid(path, mask="radar")


def test_occ3d_save_round_trip(tmp_path):
    sem, _, cam = occ3d_volume(4)
    occ = OccupancyGrid(sem, GridSpec.occ3d(), cam.astype(bool), format="occ3d")
    path = save_grid(tmp_path / "labels.npz", occ, format="occ3d")
    with np.load(path) as z:
        assert set(z.files) == {"semantics", "mask_lidar", "mask_camera"}
        assert z["semantics"].dtype == np.uint8
    back = load_grid(path)
    assert back.format == "occ3d" and np.array_equal(back.labels, sem) and np.array_equal(back.mask, occ.mask)


# -- dense ------------------------------------------------------------------------------------
def test_dense_npz_round_trip_keeps_grid_and_mask(tmp_path):
    g = GridSpec((-12.8, -6.4, -2.0), (0.4, 0.4, 0.25), (64, 32, 24))
    labels = generate_scene(9, g)
    mask = np.zeros(g.shape, bool)
    mask[:40] = True
    occ = OccupancyGrid(labels, g, mask)
    path = save_grid(tmp_path / "frames" / "f000.npz", occ)
    back = load_grid(path)
    assert back.format == "dense" and back.grid == g and not back.binary
    assert np.array_equal(back.labels, labels) and np.array_equal(back.mask, mask)
    # arguments win over the stored metadata
    assert load_grid(path, origin=(0, 0, 0)).grid.origin == (0.0, 0.0, 0.0)
    assert load_grid(path, voxel_size=0.1).grid.voxel_size == (0.1, 0.1, 0.1)


def test_dense_npy_with_user_grid(tmp_path, scene):
    path = tmp_path / "vol.npy"
    np.save(path, scene.astype(np.int32))
    occ = load_grid(path)
    assert occ.format == "dense" and occ.grid == GridSpec.surroundocc()  # defaults for 200x200x16
    assert np.array_equal(occ.labels, scene)
    occ = load_grid(path, origin=(-40, -40, -1), voxel_size=0.4)
    assert occ.grid == GridSpec.occ3d()
    np.save(path, scene[:50, :60, :])
    g = load_grid(path).grid
    assert g.shape == (50, 60, 16) and g.origin == (-12.5, -15.0, -5.0) and g.voxel_size == (0.5,) * 3
    with pytest.raises(GridFormatError, match="does not match"):
        load_grid(path, grid=GridSpec.surroundocc())


def test_binary_occupancy(tmp_path):
    occ_bool = np.zeros((8, 9, 10), bool)
    occ_bool[2:5, 3:6, 0:4] = True
    np.save(tmp_path / "b.npy", occ_bool)
    occ = load_grid(tmp_path / "b.npy", voxel_size=0.1)
    assert occ.binary and occ.format == "dense"
    assert np.array_equal(occ.labels == DEFAULT_OCCUPIED_CLASS, occ_bool)
    assert np.array_equal(occ.labels == EMPTY, ~occ_bool)
    np.save(tmp_path / "i.npy", occ_bool.astype(np.float64))  # 0/1 floats are binary too
    occ2 = load_grid(tmp_path / "i.npy", occupied_class=4)
    assert occ2.binary and np.array_equal(occ2.labels == 4, occ_bool)
    # forced semantic reading: 0 is noise, 1 barrier
    sem = load_grid(tmp_path / "i.npy", binary=False)
    assert not sem.binary and np.array_equal(sem.labels == 1, occ_bool) and (sem.labels == NOISE).any()
    # the binary flag survives a save
    path = save_grid(tmp_path / "b.npz", occ)
    assert load_grid(path).binary
    with pytest.raises(ValueError, match="occupied_class"):
        load_grid(tmp_path / "b.npy", occupied_class=17)


def test_content_not_extension_decides(tmp_path, scene):
    path = tmp_path / "frame.bin"
    np.save(open(path, "wb"), rows_of(scene))
    assert load_grid(path).format == "surroundocc"
    np.savez(open(path, "wb"), scene)  # stored as arr_0
    assert load_grid(path).format == "dense"


# -- errors -----------------------------------------------------------------------------------
def _npy(arr):
    def make(path):
        np.save(path, arr)
    return make


def _npz(**arrays):
    def make(path):
        with open(path, "wb") as f:  # keep the exact name (np.savez would append .npz)
            np.savez(f, **arrays)
    make.suffix = ".npz"
    return make


def _raw(data: bytes):
    def make(path):
        path.write_bytes(data)
    return make


def _truncated(make_full, keep=0.5):
    def make(path):
        make_full(path)
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * keep)])
    make.suffix = getattr(make_full, "suffix", ".npy")
    return make


_VOL = np.full((6, 6, 4), EMPTY, np.uint8)
_VOL[1, 1, 1] = 4
_ROWS = np.array([[1, 2, 3, 4], [5, 6, 7, 11]])
_SEM = np.full((200, 200, 16), 17, np.uint8)
_SEM[0, 0, 0] = 4
_M = np.ones((200, 200, 16), np.uint8)

BAD_INPUTS = {
    "empty file": (_raw(b""), "file is empty"),
    "text file": (_raw(b"x,y,z,label\n1,2,3,4\n"), "not a NumPy"),
    "truncated npy": (_truncated(_npy(np.zeros((5000, 4), np.int64))), "corrupt"),
    "truncated npz": (_truncated(_npz(semantics=_SEM, mask_lidar=_M, mask_camera=_M)), "corrupt"),
    "pickled object array": (_npy(np.array([{"a": 1}, None], dtype=object)), "corrupt"),
    "float labels": (_npy(np.where(_VOL == 4, 4.5, 17.0)), "non-integer"),
    "float rows": (_npy(_ROWS + 0.25), "non-integer"),
    "string dtype": (_npy(np.full((4, 4, 4), "a")), "unsupported dtype"),
    "rank 2": (_npy(np.zeros((10, 3), np.int64)), "3-D"),
    "rank 4": (_npy(np.zeros((2, 3, 4, 5), np.uint8)), "4-D"),
    "rows outside grid": (_npy(np.array([[1, 2, 3, 4], [200, 0, 0, 4]])), "x indices span 1..200"),
    "negative index": (_npy(np.array([[1, -2, 3, 4]])), "y indices"),
    "rows label 17": (_npy(np.array([[1, 2, 3, 17]])), "labels span 17..17, expected 0..16"),
    "dense label 18": (_npy(np.where(_VOL == 4, 18, 17).astype(np.uint8)), "expected 0..17"),
    "occ3d label 25": (_npz(semantics=np.where(_SEM == 4, 25, 17).astype(np.uint8), mask_camera=_M), "expected 0..17"),
    "nan rows": (_npy(np.array([[1.0, 2.0, np.nan, 4.0]])), "NaN"),
    "nan volume": (_npy(np.where(_VOL == 4, np.nan, 17.0)), "NaN"),
    "no rows": (_npy(np.zeros((0, 4), np.int64)), "empty grid"),
    "all empty": (_npy(np.full((5, 5, 5), EMPTY, np.uint8)), "empty grid"),
    "all false": (_npy(np.zeros((5, 5, 5), bool)), "empty grid"),
    "occ3d without mask_camera": (_npz(semantics=_SEM, mask_lidar=_M), "missing key 'mask_camera'"),
    "npz without labels": (_npz(origin=np.zeros(3), voxel_size=np.ones(3)), "missing key 'labels'"),
    "occ3d wrong shape": (_npz(semantics=np.full((100, 100, 8), 17, np.uint8), mask_camera=np.ones((100, 100, 8))), "shape"),
    "occ3d mask shape": (_npz(semantics=_SEM, mask_camera=np.ones((200, 200, 8), np.uint8)), "'mask_camera' has shape"),
    "occ3d mask values": (_npz(semantics=_SEM, mask_camera=_M * 3), "'mask_camera' values"),
    "bad stored origin": (_npz(labels=_VOL, origin=np.zeros(2)), "origin"),
    "bad stored voxel": (_npz(labels=_VOL, voxel_size=np.array([0.5, -1.0, 0.5])), "voxel_size"),
    "dense mask shape": (_npz(labels=_VOL, mask=np.ones((6, 6, 3), bool)), "'mask' has shape"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_raises_one_line_naming_the_file(tmp_path, case):
    make, match = BAD_INPUTS[case]
    path = tmp_path / f"bad_{case.replace(' ', '_')}{getattr(make, 'suffix', '.npy')}"
    make(path)
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(GridFormatError, match=match) as err:
        load_grid(path)
    msg = str(err.value)
    assert path.name in msg and "\n" not in msg, msg
    assert isinstance(err.value, ValueError)
    assert sorted(os.listdir(tmp_path)) == before  # nothing written


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(GridFormatError, match="no such file") as err:
        load_grid(tmp_path / "nope.npy")
    assert "nope.npy" in str(err.value)
    with pytest.raises(GridFormatError, match="directory"):
        load_grid(tmp_path)


def test_explicit_format_mismatch(tmp_path, scene):
    np.save(tmp_path / "rows.npy", rows_of(scene))
    with pytest.raises(GridFormatError, match="rows.npy.*npz"):
        load_grid(tmp_path / "rows.npy", format="occ3d")
    with pytest.raises(GridFormatError, match="3-D"):
        load_grid(tmp_path / "rows.npy", format="dense")
    with pytest.raises(ValueError, match="format"):
        load_grid(tmp_path / "rows.npy", format="kitti")


def test_occupancy_grid_validates():
    g = GridSpec((0, 0, 0), 1.0, (2, 3, 4))
    with pytest.raises(ValueError, match="shape"):
        OccupancyGrid(np.zeros((2, 3, 5), np.uint8), g)
    with pytest.raises(ValueError, match="0..17"):
        OccupancyGrid(np.full((2, 3, 4), 18, np.int64), g)
    with pytest.raises(ValueError, match="integer"):
        OccupancyGrid(np.zeros((2, 3, 4), np.float32), g)
    with pytest.raises(ValueError, match="mask"):
        OccupancyGrid(np.zeros((2, 3, 4), np.uint8), g, mask=np.ones((2, 3, 4), np.uint8))
    occ = OccupancyGrid(np.full((2, 3, 4), 17, np.int64), g)
    assert occ.labels.dtype == np.uint8 and occ.num_occupied == 0 and occ.to_sparse().shape == (0, 4)


# -- atomic writes ----------------------------------------------------------------------------
@pytest.fixture()
def small_occ():
    g = GridSpec((0, 0, 0), 0.5, (6, 6, 4))
    return OccupancyGrid(_VOL.copy(), g)


def test_refuses_to_overwrite(tmp_path, small_occ):
    path = save_grid(tmp_path / "g.npz", small_occ)
    old = path.read_bytes()
    other = OccupancyGrid(np.where(_VOL == 4, 5, 17).astype(np.uint8), small_occ.grid)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        save_grid(path, other)
    assert path.read_bytes() == old
    save_grid(path, other, overwrite=True)
    assert load_grid(path).labels[1, 1, 1] == 5


def test_failed_write_leaves_old_file_intact(tmp_path, small_occ, monkeypatch):
    path = save_grid(tmp_path / "g.npz", small_occ)
    old = path.read_bytes()

    def half_then_fail(f, **arrays):
        f.write(b"PK\x03\x04 half an archive")
        raise OSError("No space left on device")

    monkeypatch.setattr(np, "savez_compressed", half_then_fail)
    with pytest.raises(OSError, match="No space"):
        save_grid(path, small_occ, overwrite=True)
    monkeypatch.undo()
    assert path.read_bytes() == old
    assert os.listdir(tmp_path) == ["g.npz"]  # no temporary file left behind

    def no_replace(src, dst):
        raise PermissionError("replace refused")

    monkeypatch.setattr(grids_mod.os, "replace", no_replace)
    with pytest.raises(PermissionError):
        save_grid(path, small_occ, overwrite=True)
    assert path.read_bytes() == old and os.listdir(tmp_path) == ["g.npz"]


def test_invalid_grid_writes_nothing(tmp_path, small_occ):
    small_occ.labels[0, 0, 0] = 30  # corrupted after construction
    with pytest.raises(ValueError, match="0..17"):
        save_grid(tmp_path / "sub" / "g.npz", small_occ)
    assert os.listdir(tmp_path) == []
    small_occ.labels[0, 0, 0] = EMPTY
    with pytest.raises(ValueError, match=r"\.npy file"):
        save_grid(tmp_path / "g.npz", small_occ, format="surroundocc")
    with pytest.raises(ValueError, match="extension"):
        save_grid(tmp_path / "g.bin", small_occ)
    assert os.listdir(tmp_path) == []


def test_written_file_is_readable_by_others(tmp_path, small_occ):
    path = save_grid(tmp_path / "g.npz", small_occ)
    assert path.stat().st_mode & 0o444 == 0o444
