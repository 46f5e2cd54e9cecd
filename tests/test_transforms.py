"""Image geometry and augmentation (quadtk.data.transforms): projections follow the images."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from quadtk.data.cameras import nuscenes_rig, project_points
from quadtk.data.transforms import (
    ImageAugConfig,
    MultiViewTransform,
    apply_image_affine,
    crop_pad,
    resize_crop_flip_affine,
)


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


def test_crop_pad_zero_fills_outside():
    img = torch.arange(12.0).view(1, 3, 4)
    out = crop_pad(img, -1, 2, 3, 3)
    assert out.shape == (1, 3, 3)
    assert torch.equal(out[0, 0], torch.zeros(3)) and torch.equal(out[0, 1], torch.tensor([2.0, 3.0, 0.0]))
