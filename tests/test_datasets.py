"""Tests of the dataset readers (quadtk.data.datasets) on synthetic and real-format files."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from quadtk.core.classes import EMPTY
from quadtk.core.grid import GridSpec
from quadtk.core.superquadrics import quat_to_matrix_np
from quadtk.data.cameras import nuscenes_rig, project_points
from quadtk.data.datasets import (
    DatasetError,
    ImageAugConfig,
    MultiViewTransform,
    OccupancyDataset,
    apply_image_affine,
    collate_occupancy,
    crop_pad,
    load_infos,
    resize_crop_flip_affine,
)
from quadtk.data.synth import SynthConfig, generate_dataset, synth_frame
from quadtk.io.grids import OccupancyGrid, save_grid

SYNTH = SynthConfig(scenes=2, resolution=(48, 84))


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, SYNTH)
    return root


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


def test_incomplete_synthetic_dataset_is_refused(synth_root, tmp_path):
    for f in synth_root.iterdir():
        if f.is_file():
            (tmp_path / f.name).write_bytes(f.read_bytes())
    m = json.loads((tmp_path / "synth_train.manifest.json").read_text())
    m["status"] = "in_progress"
    (tmp_path / "synth_train.manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="not complete"):
        OccupancyDataset(tmp_path / "synth_infos_train.pkl")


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


# -- image transforms ----------------------------------------------------------------------------------
def test_image_affine_updates_projections():
    cam = nuscenes_rig(90, 160)[0]
    p = np.array([[9.0, -1.2, 0.3]])
    A = resize_crop_flip_affine((0.5, 0.5), 3, 7, True, 60)
    K2, L2 = apply_image_affine(torch.from_numpy(A), torch.from_numpy(cam.intrinsic), torch.from_numpy(cam.lidar2img))
    uv, _ = project_points(cam.lidar2img, p)
    uv2, _ = project_points(L2.numpy(), p)
    assert np.allclose(uv2[0], [60 - (0.5 * uv[0, 0] - 7), 0.5 * uv[0, 1] - 3])
    assert np.allclose(L2.numpy(), np.block([[K2.numpy(), np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
                       @ cam.lidar2cam)
    # flipping twice is the identity
    F = resize_crop_flip_affine((1, 1), 0, 0, True, 60)
    assert np.allclose(F @ F, np.eye(3))


def _marker_image(size, uv, radius=2):
    """A dark (3, H, W) image with a bright square centred on pixel coordinates uv."""
    H, W = size
    img = torch.zeros(3, H, W)
    c, r = int(np.floor(uv[0])), int(np.floor(uv[1]))
    img[:, max(r - radius, 0) : r + radius + 1, max(c - radius, 0) : c + radius + 1] = 1.0
    return img


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_projected_point_moves_with_the_augmented_image(seed):
    cams = nuscenes_rig(90, 160, heading=0.4)
    pts = [c.translation + 10.0 * c.rotation[:, 2] + c.rotation @ np.array([1.5, -0.8, 0.0]) for c in cams]
    uvs = [project_points(c.lidar2img, p[None])[0][0] for c, p in zip(cams, pts)]
    images = [_marker_image((90, 160), uv) for uv in uvs]
    K = np.stack([c.intrinsic for c in cams])
    L = np.stack([c.lidar2img for c in cams])
    cfg = ImageAugConfig(size=(64, 112), scale_range=(0.8, 1.3), flip_prob=0.5)
    tf = MultiViewTransform(cfg, train=True, generator=torch.Generator().manual_seed(seed))
    out, K2, L2, A = tf(images, K, L)
    assert out.shape == (6, 3, 64, 112)
    assert torch.allclose(K2, A @ torch.from_numpy(K))
    for k in range(6):
        uv2 = project_points(L2[k].numpy(), pts[k][None])[0][0]
        if not (3 <= uv2[0] < 109 and 3 <= uv2[1] < 61):
            continue  # cropped away
        ys, xs = np.nonzero(out[k, 0].numpy() > 0.5)
        centre = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
        assert np.abs(centre - uv2).max() < 1.5, (k, centre, uv2)


def test_flip_mirrors_the_projection():
    cam = nuscenes_rig(90, 160)[1]
    p = cam.translation + 8.0 * cam.rotation[:, 2] + cam.rotation @ np.array([2.0, 0.5, 0.0])
    uv = project_points(cam.lidar2img, p[None])[0][0]
    cfg = ImageAugConfig(flip_prob=1.0)
    out, _, L2, _ = MultiViewTransform(cfg, train=True)([_marker_image((90, 160), uv, 0)], cam.intrinsic[None], cam.lidar2img[None])
    uv2 = project_points(L2[0].numpy(), p[None])[0][0]
    assert uv2[0] == pytest.approx(160 - uv[0]) and uv2[1] == pytest.approx(uv[1])
    ys, xs = np.nonzero(out[0, 0].numpy())
    assert (ys[0], xs[0]) == (int(np.floor(uv2[1])), int(np.floor(uv2[0])))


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


def test_crop_pad_zero_fills_outside():
    img = torch.arange(12.0).view(1, 3, 4)
    out = crop_pad(img, -1, 2, 3, 3)
    assert out.shape == (1, 3, 3)
    assert torch.equal(out[0, 0], torch.zeros(3)) and torch.equal(out[0, 1], torch.tensor([2.0, 3.0, 0.0]))


# -- bad inputs ----------------------------------------------------------------------------------------
def _rewrite(path, fn):
    data = pickle.loads(path.read_bytes())
    fn(data)
    path.write_bytes(pickle.dumps(data))


def test_bad_infos_raise_dataset_error_naming_file_and_key(tmp_path):
    with pytest.raises(DatasetError, match="nope.pkl: info file not found"):
        load_infos(tmp_path / "nope.pkl")
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"\x00not a pickle")
    with pytest.raises(DatasetError, match="junk.pkl: cannot read the info pickle"):
        load_infos(junk)
    nokey = tmp_path / "nokey.pkl"
    nokey.write_bytes(pickle.dumps({"data_list": []}))
    with pytest.raises(DatasetError, match="nokey.pkl: key 'infos' missing"):
        load_infos(nokey)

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
