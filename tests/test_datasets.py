"""Tests of the dataset (quadtk.data.datasets) on synthetic and real-format files."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from quadtk.core.classes import EMPTY
from quadtk.core.grid import GridSpec
from quadtk.core.superquadrics import quat_to_matrix_np
from quadtk.data.cameras import nuscenes_rig, project_points
from quadtk.data.datasets import OccupancyDataset, collate_occupancy
from quadtk.data.synth import synth_frame
from quadtk.data.transforms import ImageAugConfig, MultiViewTransform
from quadtk.io.grids import OccupancyGrid, save_grid
from quadtk.io.infos import DatasetError

from .conftest import SYNTH


# -- a small dataset in the real formats --------------------------------------------------------------
def _frame(token: str, stem: str, cams, prefix="./data/nuscenes/", q=(1.0, 0.0, 0.0, 0.0), t=(0.94, 0.0, 1.84)):
    return {
        "token": token,
        "lidar_path": f"{prefix}samples/LIDAR_TOP/{stem}.pcd.bin",
        "lidar2ego_rotation": list(q),
        "lidar2ego_translation": list(t),
        "ego2global_rotation": [1.0, 0.0, 0.0, 0.0],
        "ego2global_translation": [0.0, 0.0, 0.0],
        "cams": {
            c.name: {
                "data_path": f"{prefix}samples/{c.name}/{stem}__{c.name}.jpg",
                "sensor2lidar_rotation": c.rotation,
                "sensor2lidar_translation": c.translation,
                "cam_intrinsic": c.intrinsic,
            }
            for c in cams
        },
    }


def make_real_dataset(root, layout="flat", occ="surroundocc", n=2, size=(45, 80)):
    """nuScenes-like files: images under samples/, GT in SurroundOcc or Occ3D layout, an infos pickle."""
    cams = nuscenes_rig(*size)
    rng = np.random.default_rng(0)
    frames, gts = [], []
    for i in range(n):
        stem, token = f"n008-2018-08-01__{i:03d}", f"{i:032x}"
        fr = _frame(token, stem, cams, q=(np.cos(-0.785), 0.0, 0.0, np.sin(-0.785)))
        for c in cams:
            p = root / "samples" / c.name / f"{stem}__{c.name}.jpg"
            p.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 255, size + (3,), dtype=np.uint8)).save(p)
        labels = np.full((200, 200, 16), EMPTY, np.uint8)
        labels[rng.integers(0, 200, 50), rng.integers(0, 200, 50), rng.integers(0, 16, 50)] = rng.integers(1, 17, 50)
        gts.append(labels)
        if occ == "surroundocc":
            save_grid(root / "gts_surroundocc" / f"{stem}.pcd.bin.npy", OccupancyGrid(labels, GridSpec.surroundocc()), overwrite=True)
        else:
            mask = rng.random(labels.shape) < 0.5
            save_grid(root / "gts" / "scene-0001" / token / "labels.npz",
                      OccupancyGrid(labels, GridSpec.occ3d(), mask=mask), format="occ3d", overwrite=True)
            gts[-1] = (labels, mask)
        frames.append(fr)
    infos = {"scene-0001": frames} if layout == "scenes" else frames
    path = root / "nuscenes_infos_val.pkl"
    path.write_bytes(pickle.dumps({"infos": infos, "metadata": {"version": "v1.0-trainval"}}))
    return path, gts, cams


# -- synthetic data ----------------------------------------------------------------------------------
def test_reads_synthetic_dataset(synth_root):
    ds = OccupancyDataset(synth_root / "synth_infos_train.pkl")
    assert len(ds) == 2
    s = ds[1]
    assert s["images"].shape == (6, 3, 48, 84) and s["images"].dtype == torch.float32
    assert 0.0 <= s["images"].min() and s["images"].max() <= 1.0
    assert s["lidar2img"].shape == (6, 4, 4) and s["intrinsics"].shape == (6, 3, 3)
    assert s["extrinsics"].shape == (6, 4, 4) and s["mask"] is None and s["frame"] == "lidar"
    assert s["labels"].dtype == torch.int64 and s["labels"].shape == (200, 200, 16)
    frame = synth_frame(SYNTH, 1)
    assert np.array_equal(s["labels"].numpy(), frame.scene.labels)
    assert s["token"] == frame.info["token"] and s["scene"] == frame.info["scene_name"]
    for k, cam in enumerate(frame.cameras):
        # lidar2img = K [R | -R t] with R = inverse(sensor2lidar_rotation)
        R = np.linalg.inv(cam.rotation)
        Rt = np.eye(4)
        Rt[:3, :3], Rt[:3, 3] = R, -R @ cam.translation
        K4 = np.eye(4)
        K4[:3, :3] = cam.intrinsic
        assert np.allclose(s["lidar2img"][k].numpy(), K4 @ Rt, rtol=1e-5, atol=1e-3)
        # the JPEG holds the rendered view
        assert np.abs(s["images"][k].permute(1, 2, 0).numpy() * 255 - frame.render.images[k]).mean() < 6


def test_dataloader_batches(synth_root):
    ds = OccupancyDataset(synth_root / "synth_infos_train.pkl")
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate_occupancy)
    b = next(iter(loader))
    assert b["images"].shape == (2, 6, 3, 48, 84) and b["labels"].shape == (2, 200, 200, 16)
    assert b["mask"] is None and len(b["token"]) == 2 and b["index"] == [0, 1]


# -- real formats ------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["flat", "scenes"])
def test_reads_surroundocc_infos(tmp_path, layout):
    path, gts, cams = make_real_dataset(tmp_path, layout=layout)
    ds = OccupancyDataset(path, tmp_path, occ_root=tmp_path / "gts_surroundocc", occ_format="surroundocc")
    assert len(ds) == 2
    for i in range(2):
        s = ds[i]
        assert np.array_equal(s["labels"].numpy(), gts[i]) and s["mask"] is None
        assert s["images"].shape == (6, 3, 45, 80)
        assert s["scene"] == ("scene-0001" if layout == "scenes" else "")
        assert np.allclose(s["lidar2img"][2].numpy(), cams[2].lidar2img, atol=1e-3)
    # without occ_root nothing says where the GT is
    with pytest.raises(DatasetError, match="occ_path"):
        OccupancyDataset(path, tmp_path)
    # inference without GT
    assert OccupancyDataset(path, tmp_path, load_occ=False)[0]["labels"] is None


def test_reads_occ3d_with_camera_mask_in_ego_frame(tmp_path):
    path, gts, cams = make_real_dataset(tmp_path, layout="scenes", occ="occ3d")
    ds = OccupancyDataset(path, tmp_path, occ_root=tmp_path / "gts", occ_format="occ3d")
    s = ds[1]
    labels, mask = gts[1]
    assert np.array_equal(s["labels"].numpy(), labels)
    assert s["mask"].dtype == torch.bool and np.array_equal(s["mask"].numpy(), mask)
    assert s["frame"] == "ego"
    # an ego-frame point projects like the same point in the LiDAR frame
    fr = ds.frames[1][1]
    R = quat_to_matrix_np(fr["lidar2ego_rotation"])
    t = np.asarray(fr["lidar2ego_translation"])
    p_lidar = np.array([[6.0, 2.0, -0.5]])
    p_ego = p_lidar @ R.T + t
    uv_l, d_l = project_points(cams[0].lidar2img, p_lidar)
    uv_e, d_e = project_points(s["lidar2img"][0].double().numpy(), p_ego)
    assert np.allclose(uv_l, uv_e, atol=1e-2) and np.allclose(d_l, d_e, atol=1e-4)
    # the lidar mask is selectable, and occ_path (a folder) works too
    lid = OccupancyDataset(path, tmp_path, occ_root=tmp_path / "gts", occ_format="occ3d", mask="lidar")[1]
    assert lid["mask"].all()
    data = pickle.loads(path.read_bytes())
    for fr in data["infos"]["scene-0001"]:
        fr["occ_path"] = f"./data/nuscenes/gts/scene-0001/{fr['token']}"
    path.write_bytes(pickle.dumps(data))
    s2 = OccupancyDataset(path, tmp_path, occ_format="occ3d")[1]
    assert np.array_equal(s2["labels"].numpy(), labels)


# -- with image transforms -----------------------------------------------------------------------------
def test_eval_transform_is_deterministic_and_train_jitter_is_photometric(synth_root):
    eval_tf = MultiViewTransform(ImageAugConfig(size=(40, 72), crop_anchor="bottom"))
    ds = OccupancyDataset(synth_root / "synth_infos_train.pkl", transform=eval_tf)
    a, b = ds[0], ds[0]
    assert torch.equal(a["images"], b["images"]) and torch.equal(a["lidar2img"], b["lidar2img"])
    assert a["images"].shape == (6, 3, 40, 72)
    sx, sy = 72 / 84, 41 / 48  # 48x84 -> 41x72 (exact per-axis scales), bottom 40 rows kept
    assert torch.allclose(a["img_aug"][0], torch.tensor([[sx, 0, 0], [0, sy, -1.0], [0, 0, 1]]))
    jitter = MultiViewTransform(ImageAugConfig(color_jitter=(0.4, 0.4, 0.4, 0.05)), train=True)
    torch.manual_seed(0)
    j = OccupancyDataset(synth_root / "synth_infos_train.pkl", transform=jitter)[0]
    plain = OccupancyDataset(synth_root / "synth_infos_train.pkl")[0]
    assert torch.allclose(j["lidar2img"], plain["lidar2img"])
    assert not torch.allclose(j["images"], plain["images"])
    norm = MultiViewTransform(ImageAugConfig(normalize=((0.5,) * 3, (0.25,) * 3)))
    n = OccupancyDataset(synth_root / "synth_infos_train.pkl", transform=norm)[0]
    assert torch.allclose(n["images"], (plain["images"] - 0.5) / 0.25, atol=1e-6)


# -- bad inputs ----------------------------------------------------------------------------------------
def _rewrite(path, fn):
    data = pickle.loads(path.read_bytes())
    fn(data)
    path.write_bytes(pickle.dumps(data))


def test_bad_frames_raise_dataset_error_naming_file_and_key(tmp_path):
    path, _, _ = make_real_dataset(tmp_path, n=1)
    kw = dict(occ_root=tmp_path / "gts_surroundocc")
    _rewrite(path, lambda d: d["infos"][0].pop("cams"))
    with pytest.raises(DatasetError, match=r"nuscenes_infos_val.pkl: frame 0 .*key 'cams' missing"):
        OccupancyDataset(path, tmp_path, **kw)

    path, _, _ = make_real_dataset(tmp_path, n=1)
    _rewrite(path, lambda d: d["infos"][0]["cams"]["CAM_BACK"].pop("sensor2lidar_rotation"))
    with pytest.raises(DatasetError, match=r"'cams'\['CAM_BACK'\]\['sensor2lidar_rotation'\] missing"):
        OccupancyDataset(path, tmp_path, **kw)

    path, _, _ = make_real_dataset(tmp_path, n=1)
    _rewrite(path, lambda d: d["infos"][0]["cams"]["CAM_FRONT"].__setitem__("cam_intrinsic", np.eye(2)))
    ds = OccupancyDataset(path, tmp_path, **kw)
    with pytest.raises(DatasetError, match=r"'cam_intrinsic'\] must have shape \(3, 3\)"):
        ds[0]

    path, _, _ = make_real_dataset(tmp_path, n=1)
    _rewrite(path, lambda d: d["infos"][0].pop("token"))
    with pytest.raises(DatasetError, match="frame 0: key 'token' missing"):
        OccupancyDataset(path, tmp_path, **kw)


def test_bad_files_raise_dataset_error_naming_the_file(tmp_path):
    path, _, _ = make_real_dataset(tmp_path, n=1)
    ds = OccupancyDataset(path, tmp_path, occ_root=tmp_path / "gts_surroundocc")
    img = next((tmp_path / "samples" / "CAM_BACK_LEFT").iterdir())
    img.write_bytes(b"\xff\xd8\xff garbage")
    with pytest.raises(DatasetError, match=rf"{img.name}: cannot read image"):
        ds[0]
    img.unlink()
    with pytest.raises(DatasetError, match=rf"{img.name}: image file not found .*CAM_BACK_LEFT"):
        ds[0]

    path, _, _ = make_real_dataset(tmp_path, n=1)
    ds = OccupancyDataset(path, tmp_path, occ_root=tmp_path / "gts_surroundocc")
    gt = next((tmp_path / "gts_surroundocc").iterdir())
    gt.write_bytes(b"\x93NUMPY broken")
    with pytest.raises(DatasetError, match=gt.name):
        ds[0]
    gt.unlink()
    with pytest.raises(DatasetError, match=rf"{gt.name}: ground-truth file not found"):
        ds[0]
    with pytest.raises(IndexError):
        ds[5]
