"""Pictures of quadtk.export.render: offscreen Open3D renders, the render worker, BEV maps, the default viewpoint."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from quadtk.core import PALETTE, GridSpec, Superquadrics
from quadtk.export import render as R
from quadtk.io import OccupancyGrid


def _boxes():
    """Two box-like superquadrics (eps 0.1): a car and vegetation, side by side."""
    return Superquadrics.create(
        means=[[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]], scales=[[1.5, 1.5, 1.0]] * 2,
        eps1=0.1, eps2=0.1, semantics=[4, 16], dtype=torch.float64,
    )


def _has_colour(img: np.ndarray, rgb, tol: int = 3, min_pixels: int = 50) -> bool:
    d = np.abs(img.astype(int) - np.asarray(rgb)[None, None]).max(axis=-1)
    return int((d <= tol).sum()) >= min_pixels


def test_render_superquadrics_has_class_colours(renderer):
    img = R.render_item(_boxes(), width=320, height=240)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert _has_colour(img, PALETTE[4]) and _has_colour(img, PALETTE[16])
    assert _has_colour(img, (255, 255, 255))  # background
    assert not _has_colour(img, PALETTE[3], min_pixels=1)  # no bus in the scene


def test_render_voxels_and_side_by_side_png(renderer, tmp_path):
    grid = GridSpec((-4.0, -4.0, -1.0), 0.5, (16, 16, 4))
    lab = np.full(grid.shape, 17, np.uint8)
    lab[:, :, 0] = 11
    lab[4:8, 4:8, 1:3] = 10
    vox = OccupancyGrid(lab, grid)
    img = R.render_item(vox, width=200, height=150)
    assert _has_colour(img, PALETTE[11]) and _has_colour(img, PALETTE[10])
    out = R.render_to_png(vox, tmp_path / "cmp.png", compare=_boxes(), width=400, height=150)
    with Image.open(out) as im:
        assert im.size == (200 + 8 + 200, 150 + 24) and im.mode == "RGB"
        arr = np.asarray(im)
    assert _has_colour(arr[:, :200], PALETTE[11]) and _has_colour(arr[:, 208:], PALETTE[4])
    with pytest.raises(FileExistsError):
        R.render_to_png(vox, out)


def test_worker_failure_is_one_line_render_error(monkeypatch):
    monkeypatch.setattr(sys, "executable", "/bin/false")
    with pytest.raises(R.RenderError) as info:
        R.render_meshes([], 32, 32)
    assert "\n" not in str(info.value) and "offscreen renderer failed" in str(info.value)


def test_hung_worker_is_killed_and_named(monkeypatch, tmp_path):
    """A worker that never finishes is killed after its time limit, on every attempt, and the
    error says which stage it hung in."""
    pids = tmp_path / "pids"
    hang = f"import os, time; open({str(pids)!r}, 'a').write(f'{{os.getpid()}}\\n'); time.sleep(600)"
    monkeypatch.setattr(R, "_worker_command", lambda job_dir: [sys.executable, "-c", hang])
    monkeypatch.setattr(R, "_attempt_timeout", lambda *a: 1.0)
    with pytest.raises(R.RenderError) as info:
        R.render_meshes([], 32, 32)
    msg = str(info.value)
    assert "\n" not in msg and "hung while starting Python" in msg and f"{R._ATTEMPTS} attempts" in msg
    started = [int(x) for x in pids.read_text().split()]
    assert len(started) == R._ATTEMPTS
    for pid in started:  # killed and reaped: no such process any more
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_worker_that_hangs_once_is_retried(renderer, monkeypatch, tmp_path):
    """The first attempt hangs after writing its stage, the second renders: the image comes back."""
    flag = tmp_path / "hung-once"
    real = R._worker_command

    def command(job_dir):
        if flag.exists():
            return real(job_dir)
        flag.touch()
        return [sys.executable, "-c", f"open({str(job_dir / 'stage')!r}, 'w').write('3'); import time; time.sleep(600)"]

    monkeypatch.setattr(R, "_worker_command", command)
    monkeypatch.setattr(R, "_attempt_timeout", lambda *a: 15.0)  # the hung attempt waits this long; a real one takes 1-4 s
    img = R.render_item(_boxes(), width=64, height=48)
    assert flag.exists() and img.shape == (48, 64, 3) and _has_colour(img, PALETTE[4], min_pixels=5)


def test_attempt_timeout_grows_with_the_job():
    assert R._attempt_timeout(0, 64 * 48) >= 60
    assert R._attempt_timeout(2_000_000, 1600 * 1200) > R._attempt_timeout(1000, 320 * 240) + 100


def test_bev_map_top_most_class_and_orientation(tmp_path):
    lab = np.full((4, 3, 5), 17, np.uint8)
    lab[0, 0, 0] = 11  # road only
    lab[1, 1, 0], lab[1, 1, 3] = 11, 4  # car on road: car is on top
    lab[2, 2, 1], lab[2, 2, 4] = 16, 0  # noise on top is see-through by default
    top = R.bev_map(lab)
    assert top[0, 0] == 11 and top[1, 1] == 4 and top[2, 2] == 16 and top[3, 0] == 17
    assert R.bev_map(lab, include_noise=True)[2, 2] == 0
    img = R.bev_image(lab, scale=2)
    assert img.shape == (8, 6, 3)
    # +x up, +y left: voxel (x=0, y=0) is the bottom-right pixel block
    assert tuple(img[-1, -1]) == PALETTE[11] and tuple(img[0, 0]) == PALETTE[17]
    assert tuple(img[2 * (4 - 1 - 1), 2 * (3 - 1 - 1)]) == PALETTE[4]
    out = R.save_png(img, tmp_path / "bev.png")
    with Image.open(out) as im:
        assert im.size == (6, 8)


def test_bev_of_superquadrics_iso_and_mixture():
    grid = GridSpec((-4.0, -4.0, -1.0), 0.5, (16, 16, 4))
    sq = _boxes().map(lambda t: t.float())
    for method in ("iso", "mixture"):
        lab = R._labels_of(sq, grid, method)
        top = R.bev_map(lab)
        assert top[3, 8] == 4 and top[12, 8] == 16 and top[8, 0] == 17, method


@pytest.mark.parametrize("aspect", [4 / 3, 480 / 720, 2.5])
def test_default_viewpoint_fills_the_frame_with_the_box(aspect):
    """The eight corners of a flat 100 m x 100 m x 8 m scene box project inside the frame, the
    projected box is centred and touches the frame (within the margin) on at least one axis."""
    grid = GridSpec.surroundocc()
    lo, hi = np.asarray(grid.origin), np.asarray(grid.upper)
    view = R.default_viewpoint(lo, hi, fov_deg=50.0, aspect=aspect, margin=0.03)
    eye, center = np.asarray(view.eye), np.asarray(view.center)
    fwd = (center - eye) / np.linalg.norm(center - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    assert eye[0] < lo[0] and eye[1] < 0 and eye[2] > hi[2]  # behind, right of and above the scene
    tan_v = np.tan(np.radians(25.0))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    x, y, depth = R._project(corners, eye, fwd, right, up, tan_v, tan_v * aspect)
    assert depth.min() > 0
    assert np.abs(x).max() <= 0.97 + 1e-6 and np.abs(y).max() <= 0.97 + 1e-6
    assert max(np.abs(x).max(), np.abs(y).max()) > 0.96  # not the old bounding-sphere framing
    assert abs(x.max() + x.min()) < 0.01 and abs(y.max() + y.min()) < 0.01  # centred
