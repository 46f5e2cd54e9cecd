"""Tests of the synthetic dataset: camera rig, ray caster, generator and ``quadtk synth``."""

from __future__ import annotations

import dataclasses
import json
import math
import pickle

import numpy as np
import pytest

from quadtk.core.classes import EMPTY, PALETTE, class_index
from quadtk.core.grid import GridSpec
from quadtk.core.superquadrics import quat_to_matrix_np
from quadtk.data import synth as synth_mod
from quadtk.data.cameras import (
    CAMERA_NAMES,
    lidar2img,
    nuscenes_rig,
    parse_resolution,
    project_points,
    scale_intrinsic,
)
from quadtk.data.raycast import RenderStyle, raycast
from quadtk.data.synth import SplitExistsError, SynthConfig, SynthError, frame_paths, generate_dataset, synth_frame

RES = (48, 84)  # tiny images keep the suite fast
GRID = GridSpec.surroundocc()


def small(scenes=2, **kw) -> SynthConfig:
    return SynthConfig(scenes=scenes, resolution=kw.pop("resolution", RES), **kw)


# -- the camera model ---------------------------------------------------------------------------
def test_rig_matches_nuscenes_layout():
    cams = nuscenes_rig(224, 400)
    assert [c.name for c in cams] == list(CAMERA_NAMES)
    yaws = {c.name: math.degrees(math.atan2(c.rotation[1, 2], c.rotation[0, 2])) for c in cams}
    assert yaws["CAM_FRONT"] == pytest.approx(0.0, abs=1e-9)
    assert yaws["CAM_FRONT_LEFT"] == pytest.approx(55.0) and yaws["CAM_FRONT_RIGHT"] == pytest.approx(-55.0)
    assert abs(yaws["CAM_BACK"]) == pytest.approx(180.0)
    assert yaws["CAM_BACK_LEFT"] == pytest.approx(110.0) and yaws["CAM_BACK_RIGHT"] == pytest.approx(-110.0)
    for c in cams:
        height_above_ground = c.translation[2] + 1.84  # LiDAR 1.84 m up
        assert 1.5 <= height_above_ground <= 1.9
        assert np.allclose(c.rotation.T @ c.rotation, np.eye(3))
        assert np.linalg.det(c.rotation) == pytest.approx(1.0)
    front = cams[0].intrinsic
    assert front[0, 0] == pytest.approx(1266.4 / 4) and front[0, 2] == pytest.approx(816.3 / 4)
    assert front[1, 2] == pytest.approx(491.5 / 4 - 0.5)  # 225 rows cropped to 224


def test_rig_turns_with_heading():
    a, b = nuscenes_rig(64, 112, heading=0.0), nuscenes_rig(64, 112, heading=0.7)
    Rz = np.array([[math.cos(0.7), -math.sin(0.7), 0], [math.sin(0.7), math.cos(0.7), 0], [0, 0, 1]])
    for ca, cb in zip(a, b):
        assert np.allclose(Rz @ ca.rotation, cb.rotation)
        assert np.allclose(Rz @ ca.translation, cb.translation)


def test_lidar2img_is_k_times_inverse_pose():
    cam = nuscenes_rig(64, 112, heading=0.3)[3]
    L = lidar2img(cam.intrinsic, cam.rotation, cam.translation)
    p_cam = np.array([0.4, -0.2, 7.0])
    p_lidar = cam.rotation @ p_cam + cam.translation
    uv, depth = project_points(L, p_lidar[None])
    expect = cam.intrinsic @ p_cam
    assert depth[0] == pytest.approx(7.0)
    assert np.allclose(uv[0], expect[:2] / expect[2])


def test_scale_intrinsic_and_resolution():
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    K2 = scale_intrinsic(K, (900, 1600), (256, 448))  # 252 rows padded to 256
    assert K2[0, 0] == pytest.approx(1266.4 * 0.28) and K2[1, 2] == pytest.approx(491.5 * 0.28 + 2.0)
    assert parse_resolution("224x400") == (224, 400)
    with pytest.raises(ValueError, match="HxW"):
        parse_resolution("224by400")


# -- the ray caster --------------------------------------------------------------------------------
def _isolated_voxel_scene(cams, distance=9.0, lift=0.6):
    """One voxel per camera, ``distance`` m along its optical axis; returns labels and the voxels."""
    labels = np.full(GRID.shape, EMPTY, np.uint8)
    classes = [class_index(n) for n in ("car", "pedestrian", "bus", "truck", "vegetation", "barrier")]
    voxels = []
    for cam, c in zip(cams, classes):
        p = cam.translation + distance * cam.rotation[:, 2] + np.array([0.0, 0.0, lift])
        idx = tuple(int(v) for v in np.floor((p - np.array(GRID.origin)) / 0.5))
        labels[idx] = c
        voxels.append((idx, c))
    return labels, voxels


def test_isolated_voxel_is_drawn_where_lidar2img_projects_its_centre():
    cams = nuscenes_rig(90, 160, heading=0.9)
    labels, voxels = _isolated_voxel_scene(cams)
    out = raycast(labels, GRID, cams, ground_height=-10.0)
    for k, (cam, (idx, c)) in enumerate(zip(cams, voxels)):
        centre = np.array(GRID.origin) + (np.array(idx) + 0.5) * 0.5
        uv, depth = project_points(cam.lidar2img, centre[None])
        col, row = int(np.floor(uv[0, 0])), int(np.floor(uv[0, 1]))
        assert 0 <= row < cam.height and 0 <= col < cam.width, cam.name
        assert out.classes[k, row, col] == c, cam.name
        assert abs(out.depth[k, row, col] - depth[0]) < 0.5
        # the colour there is the class colour, shaded and textured but with its hue
        rgb = out.images[k, row, col].astype(float)
        pal = np.asarray(PALETTE[c], float)
        cos = rgb @ pal / (np.linalg.norm(rgb) * np.linalg.norm(pal))
        assert cos > 0.93, (cam.name, rgb, pal)
        # the voxel is the only thing drawn: few pixels, all of its class, all near (row, col)
        hit = np.argwhere(out.classes[k] >= 0)
        assert set(out.classes[k][out.classes[k] >= 0].tolist()) == {c}
        assert np.abs(hit - [row, col]).max() <= 10


def test_scene_voxels_project_onto_pixels_that_see_them_or_an_occluder():
    frame = synth_frame(small(1, resolution=(72, 128)), 0)
    labels = frame.scene.labels
    occ = np.argwhere(labels != EMPTY)
    rng = np.random.default_rng(1)
    centres = np.array(GRID.origin) + (occ[rng.choice(len(occ), 20000, replace=False)] + 0.5) * 0.5
    checked = visible = 0
    for k, cam in enumerate(frame.cameras):
        uv, depth = project_points(cam.lidar2img, centres)
        f = cam.intrinsic[0, 0]
        # near enough that the ray through the pixel centre passes within 0.25 m (the voxel's
        # inscribed sphere) of the voxel centre: that ray must enter the voxel
        ok = (depth > 1.0) & (0.71 * depth / f < 0.24)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        rows, cols = np.floor(uv[ok, 1]).astype(int), np.floor(uv[ok, 0]).astype(int)
        hit_depth = frame.render.depth[k, rows, cols]
        # so it stops in that voxel (within its half-diagonal of the centre) or at an occluder
        assert np.all(hit_depth <= depth[ok] + 0.44), cam.name
        checked += ok.sum()
        visible += np.sum(np.abs(hit_depth - depth[ok]) <= 0.44)  # the hit is that voxel
    assert checked > 3000 and visible > 50


def test_images_carry_class_and_depth_cues():
    frame = synth_frame(small(1, resolution=(72, 128)), 0)
    r = frame.render
    assert r.images.shape == (6, 72, 128, 3) and r.images.dtype == np.uint8
    assert r.classes.dtype == np.int16 and r.depth.dtype == np.float32
    seen = set(np.unique(r.classes).tolist()) - {-1}
    for name in ("driveable_surface", "sidewalk", "manmade", "vegetation"):
        assert class_index(name) in seen
    assert np.isinf(r.depth[r.classes < 0]).all() and np.isfinite(r.depth[r.classes >= 0]).all()
    # sky (above the horizon, nothing hit) is blue-ish and brighter than the road
    sky = r.images[r.classes < 0]
    assert sky[:, 2].mean() > sky[:, 0].mean()
    road = r.classes == class_index("driveable_surface")
    near, far = road & (r.depth < 8), road & (r.depth > 30)
    if near.any() and far.any():  # fog: far road is greyer (less saturated) than near road
        sat = lambda px: (px.max(-1).astype(float) - px.min(-1)).mean()  # noqa: E731
        assert sat(r.images[far]) < sat(r.images[near])


def test_style_changes_appearance_not_geometry():
    frame = synth_frame(small(1, resolution=(40, 72)), 0)
    flat = raycast(frame.scene.labels, GRID, frame.cameras, RenderStyle(texture=(0.0,) * 18, fog_distance=1e6))
    assert np.array_equal(flat.classes, frame.render.classes)
    assert not np.array_equal(flat.images, frame.render.images)
    with pytest.raises(ValueError, match="texture"):
        RenderStyle(texture=(0.1,) * 3)


def test_raycast_rejects_bad_input():
    cams = nuscenes_rig(16, 24)
    with pytest.raises(ValueError, match="shape"):
        raycast(np.zeros((10, 10, 10), np.uint8), GRID, cams)
    with pytest.raises(ValueError, match="0..17"):
        raycast(np.full(GRID.shape, 40, np.uint8), GRID, cams)
    with pytest.raises(ValueError, match="image size"):
        raycast(np.full(GRID.shape, EMPTY, np.uint8), GRID, [cams[0], nuscenes_rig(16, 32)[1]])


# -- the generator ---------------------------------------------------------------------------------
def test_same_seed_same_frame_and_different_seeds_differ():
    a, b = synth_frame(small(3), 1), synth_frame(small(3), 1)
    assert np.array_equal(a.render.images, b.render.images)
    assert np.array_equal(a.scene.labels, b.scene.labels)
    assert a.info["token"] == b.info["token"]
    # a frame does not depend on how many frames the run has
    c = synth_frame(small(5), 1)
    assert np.array_equal(a.render.images, c.render.images)
    d = synth_frame(small(3, seed=1), 1)
    assert not np.array_equal(a.scene.labels, d.scene.labels)
    assert (a.render.images != d.render.images).mean() > 0.05


def test_class_coverage_over_a_few_frames():
    cfg = small(3)
    union = set()
    for i in range(3):
        union |= set(np.unique(synth_frame(cfg, i, render=False).scene.labels).tolist())
    assert set(range(1, 17)) <= union


def test_dataset_files_layout_and_infos(tmp_path):
    cfg = small(2)
    rep = generate_dataset(tmp_path, cfg)
    assert rep.rendered == 2 and rep.frames == 2
    data = pickle.loads((tmp_path / "synth_infos_train.pkl").read_bytes())
    assert set(data) == {"infos", "metadata"} and isinstance(data["infos"], dict)
    assert data["metadata"]["grid"] == GRID.to_dict()
    assert tuple(data["metadata"]["image_size"]) == RES
    (scene, frames), = list(data["infos"].items())[:1]
    fr = frames[0]
    for key in ("token", "lidar_path", "occ_path", "lidar2ego_rotation", "lidar2ego_translation",
                "ego2global_rotation", "ego2global_translation", "cams"):
        assert key in fr
    assert len(fr["token"]) == 32 and len(fr["lidar2ego_rotation"]) == 4
    assert list(fr["cams"]) == list(CAMERA_NAMES)
    for name, cam in fr["cams"].items():
        assert cam["data_path"].startswith(f"samples/{name}/") and (tmp_path / cam["data_path"]).is_file()
        assert np.asarray(cam["sensor2lidar_rotation"]).shape == (3, 3)
        assert np.asarray(cam["sensor2lidar_translation"]).shape == (3,)
        assert np.asarray(cam["cam_intrinsic"]).shape == (3, 3)
        # sensor2ego = lidar2ego o sensor2lidar
        R_le = quat_to_matrix_np(fr["lidar2ego_rotation"])
        assert np.allclose(quat_to_matrix_np(cam["sensor2ego_rotation"]), R_le @ cam["sensor2lidar_rotation"])
    from quadtk.io.grids import load_grid

    gt = load_grid(tmp_path / fr["occ_path"], format="surroundocc")
    assert np.array_equal(gt.labels, synth_frame(cfg, 0, render=False).scene.labels)
    manifest = json.loads((tmp_path / "synth_train.manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["frames"] == 2


def test_same_seed_writes_identical_files(tmp_path):
    for d in ("a", "b"):
        generate_dataset(tmp_path / d, small(1, image_format="png"))
    paths = frame_paths(small(1, image_format="png"), 0)
    for rel in [paths[n] for n in CAMERA_NAMES] + [paths["occ"], "synth_infos_train.pkl"]:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_interrupted_run_never_looks_complete_and_resumes(tmp_path, monkeypatch):
    cfg = small(3)
    real = synth_mod.synth_frame
    calls = []

    def failing(config, index, render=True):
        calls.append(index)
        if index == 2 and render:
            raise KeyboardInterrupt
        return real(config, index, render)

    monkeypatch.setattr(synth_mod, "synth_frame", failing)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path, cfg)
    assert not (tmp_path / "synth_infos_train.pkl").exists()
    assert json.loads((tmp_path / "synth_train.manifest.json").read_text())["status"] == "in_progress"
    assert not list(tmp_path.rglob(".*"))  # no temporary files left behind

    monkeypatch.setattr(synth_mod, "synth_frame", real)
    rep = generate_dataset(tmp_path, cfg)
    assert (rep.rendered, rep.resumed) == (1, 2)
    assert json.loads((tmp_path / "synth_train.manifest.json").read_text())["status"] == "complete"
    fresh = tmp_path / "fresh"
    generate_dataset(fresh, cfg)
    assert (fresh / "synth_infos_train.pkl").read_bytes() == (tmp_path / "synth_infos_train.pkl").read_bytes()

    again = generate_dataset(tmp_path, cfg)
    assert again.already_complete and again.rendered == 0


def test_other_settings_are_refused_without_force(tmp_path):
    generate_dataset(tmp_path, small(1))
    with pytest.raises(SplitExistsError, match="seed") as refused:
        generate_dataset(tmp_path, small(1, seed=5))
    assert "--" not in str(refused.value)  # the library names no option; quadtk synth adds --force
    rep = generate_dataset(tmp_path, small(1, seed=5), force=True)
    assert rep.rendered == 1
    # another split can share the root
    generate_dataset(tmp_path, small(1, split="val"))
    assert (tmp_path / "synth_infos_val.pkl").is_file() and (tmp_path / "synth_infos_train.pkl").is_file()
    # a foreign info pickle is never overwritten silently
    (tmp_path / "synth_infos_test.pkl").write_bytes(b"not ours")
    with pytest.raises(SynthError, match="not written by quadtk synth"):
        generate_dataset(tmp_path, small(1, split="test"))


def test_config_validation():
    for bad in (dict(scenes=0), dict(scenes=1, seed=-1), dict(scenes=1, split="a/b"),
                dict(scenes=1, resolution=(2, 2)), dict(scenes=1, image_format="bmp")):
        with pytest.raises(ValueError):
            SynthConfig(**bad)


# -- the command -------------------------------------------------------------------------------------
def test_cli_synth(tmp_path):
    from typer.testing import CliRunner

    from quadtk_cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["synth", "--out", str(tmp_path), "--scenes", "1", "--resolution", "32x56"])
    assert res.exit_code == 0, res.output
    assert "wrote 1 frames" in res.output and (tmp_path / "synth_infos_train.pkl").is_file()
    res = runner.invoke(app, ["synth", "--out", str(tmp_path), "--scenes", "1", "--resolution", "32x56"])
    assert res.exit_code == 0 and "already complete" in res.output
    res = runner.invoke(app, ["synth", "--out", str(tmp_path), "--scenes", "2", "--resolution", "32x56"])
    assert res.exit_code == 1 and "error:" in res.output and "scenes" in res.output and "Traceback" not in res.output
    assert res.output.strip().endswith("; use --force to regenerate it")
    res = runner.invoke(app, ["synth", "--out", str(tmp_path), "--scenes", "1", "--resolution", "big"])
    assert res.exit_code == 2 and "HxW" in res.output


def test_cli_synth_layout_and_the_shift_split(tmp_path):
    from typer.testing import CliRunner

    from quadtk.data.scenes import layout
    from quadtk.train import DataConfig
    from quadtk.train.frames import shift_split
    from quadtk_cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["synth", "--out", str(tmp_path), "--scenes", "1", "--resolution", "32x56", "--layout", "boulevard"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((tmp_path / "synth_train.manifest.json").read_text())
    assert manifest["config"]["scene"]["lanes_per_direction"] == [3, 4]  # the layout's settings are the split's
    res = runner.invoke(app, ["synth", "--out", str(tmp_path), "--scenes", "1", "--resolution", "32x56", "--layout", "ring"])
    assert res.exit_code == 2 and "unknown scene layout 'ring'" in res.output
    grid = GridSpec((-12.0, -12.0, -5.0), 0.5, (48, 48, 16))
    said = []
    infos = shift_split(DataConfig(synth_root=str(tmp_path / "s"), synth_shift=1), grid, log=said.append)
    assert infos == tmp_path / "s" / "synth_infos_shift.pkl" and infos.is_file() and len(said) == 1
    assert shift_split(DataConfig(synth_root=str(tmp_path / "s"), synth_shift=1), grid, log=said.append) == infos
    assert len(said) == 1  # generated once, then reused
    shifted = json.loads((tmp_path / "s" / "synth_shift.manifest.json").read_text())["config"]
    assert shifted["scene"] == json.loads(json.dumps(dataclasses.asdict(layout("boulevard")))) and shifted["seed"] == 2
    with pytest.raises(ValueError, match="layout-shift split is synthetic"):
        shift_split(DataConfig(train=str(tmp_path)))
