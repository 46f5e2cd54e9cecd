"""Pinhole cameras of a nuScenes-like six-camera rig, and the projection conventions of quadtk.

Frames and conventions (docs/design.md §2.3):

* **LiDAR frame**: the frame of the occupancy grid (SurroundOcc). Metres, z up.
* **Camera frame**: OpenCV convention, x right, y down, z forward (the optical axis).
* ``sensor2lidar_rotation`` ``R_cl`` (3x3) and ``sensor2lidar_translation`` ``t_cl`` (3) are the
  camera *pose* in the LiDAR frame: ``p_lidar = R_cl @ p_cam + t_cl``.
* ``lidar2img = K4 @ [R | -R t]`` with ``R = R_cl^-1 = R_cl^T``, ``t = t_cl`` and ``K4`` the
  intrinsic matrix padded to 4x4. A LiDAR point ``p`` maps to the homogeneous pixel
  ``lidar2img @ [p, 1] = [u d, v d, d, 1]`` where ``d`` is the depth along the optical axis.
* **Pixel coordinates are continuous**: pixel ``(row i, column j)`` covers
  ``u in [j, j + 1)``, ``v in [i, i + 1)``; its centre is ``(j + 0.5, i + 0.5)``. A projected
  point ``(u, v)`` lands in pixel ``(floor(v), floor(u))``. The ray caster shoots its rays
  through pixel centres, and image resizing uses ``align_corners=False``, which keeps this
  convention exact (``u' = s u``).

The rig (:func:`nuscenes_rig`) copies the layout of the nuScenes data-collection car: camera
positions in the ego frame (x forward, y left, z up, origin on the ground under the rear axle)
with heights 1.50-1.58 m, optical-axis yaws 0 (front), -55 (front right), +55 (front left),
180 (back), +110 (back left) and -110 degrees (back right), no pitch or roll; intrinsics of the
1600x900 nuScenes images (f = 1266.4 px for the five 70-degree cameras, 809.2 px for the wider
back camera, principal points as in nuScenes) scaled to the chosen resolution (see
:func:`scale_intrinsic`). The top LiDAR sits at (0.94, 0, 1.84) m in the ego frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The six surround cameras in nuScenes order.
CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

#: Size (height, width) of a nuScenes camera image.
NUSCENES_IMAGE_SIZE: tuple[int, int] = (900, 1600)

#: Top-LiDAR mounting position in the ego frame (m): x forward, y left, z up from the ground.
LIDAR_IN_EGO: tuple[float, float, float] = (0.94, 0.0, 1.84)


@dataclass(frozen=True)
class RigCamera:
    """One camera of the reference rig, in the ego frame and at nuScenes resolution.

    Attributes:
        name: camera name (one of :data:`CAMERA_NAMES`).
        position: (x, y, z) in the ego frame, metres.
        yaw_deg: heading of the optical axis in degrees, counter-clockwise from ego +x.
        focal: focal length in pixels at 1600x900.
        principal: principal point (cx, cy) in pixels at 1600x900.
    """

    name: str
    position: tuple[float, float, float]
    yaw_deg: float
    focal: float
    principal: tuple[float, float]


#: The nuScenes-like rig, in :data:`CAMERA_NAMES` order.
NUSCENES_RIG: tuple[RigCamera, ...] = (
    RigCamera("CAM_FRONT", (1.70, 0.00, 1.51), 0.0, 1266.4, (816.3, 491.5)),
    RigCamera("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -55.0, 1260.8, (807.9, 495.3)),
    RigCamera("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0, 1272.6, (826.6, 479.8)),
    RigCamera("CAM_BACK", (0.03, 0.00, 1.58), 180.0, 809.2, (829.2, 481.8)),
    RigCamera("CAM_BACK_LEFT", (1.04, 0.48, 1.56), 110.0, 1256.7, (817.8, 451.9)),
    RigCamera("CAM_BACK_RIGHT", (1.05, -0.48, 1.56), -110.0, 1259.5, (807.3, 501.2)),
)


@dataclass
class Camera:
    """A pinhole camera posed in the LiDAR frame.

    Attributes:
        name: camera name.
        intrinsic: ``float64 (3, 3)`` K, in pixels of an image ``height x width``.
        rotation: ``float64 (3, 3)`` sensor2lidar rotation (camera axes -> LiDAR frame).
        translation: ``float64 (3,)`` sensor2lidar translation (camera centre in the LiDAR frame).
        height, width: image size in pixels.
    """

    name: str
    intrinsic: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    height: int
    width: int

    def __post_init__(self) -> None:
        self.intrinsic = np.asarray(self.intrinsic, dtype=np.float64).reshape(3, 3)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(3)
        if self.height < 1 or self.width < 1:
            raise ValueError(f"camera {self.name}: image size must be positive, got {self.height}x{self.width}")

    @property
    def lidar2cam(self) -> np.ndarray:
        """``float64 (4, 4)``: ``[R | -R t]`` with ``R = rotation^T``, ``t = translation``."""
        return lidar2cam(self.rotation, self.translation)

    @property
    def lidar2img(self) -> np.ndarray:
        """``float64 (4, 4)`` projection from LiDAR points to homogeneous pixels."""
        return lidar2img(self.intrinsic, self.rotation, self.translation)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project LiDAR-frame points; see :func:`project_points`."""
        return project_points(self.lidar2img, points)


# ---------------------------------------------------------------------------------------------
# matrices
# ---------------------------------------------------------------------------------------------
def lidar2cam(sensor2lidar_rotation, sensor2lidar_translation) -> np.ndarray:
    """The LiDAR -> camera transform ``[R | -R t]`` (``float64 (4, 4)``), ``R = inverse(rotation)``.

    The inverse is computed with ``np.linalg.inv`` (not a transpose), so slightly non-orthogonal
    rotations from real calibration files are inverted exactly.
    """
    R = np.linalg.inv(np.asarray(sensor2lidar_rotation, dtype=np.float64).reshape(3, 3))
    t = np.asarray(sensor2lidar_translation, dtype=np.float64).reshape(3)
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = -R @ t
    return out


def lidar2img(intrinsic, sensor2lidar_rotation, sensor2lidar_translation) -> np.ndarray:
    """``K4 @ [R | -R t]`` (``float64 (4, 4)``) from a camera's stored calibration (docs/design.md §2.3).

    Args:
        intrinsic: ``(3, 3)`` camera matrix K.
        sensor2lidar_rotation: ``(3, 3)`` camera -> LiDAR rotation.
        sensor2lidar_translation: ``(3,)`` camera centre in the LiDAR frame.
    """
    K4 = np.eye(4)
    K4[:3, :3] = np.asarray(intrinsic, dtype=np.float64).reshape(3, 3)
    return K4 @ lidar2cam(sensor2lidar_rotation, sensor2lidar_translation)


def project_points(lidar2img_matrix: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project points with a ``(4, 4)`` lidar2img matrix.

    Args:
        lidar2img_matrix: ``(4, 4)``.
        points: ``(M, 3)`` LiDAR-frame points.

    Returns:
        ``(uv, depth)``: ``float64 (M, 2)`` continuous pixel coordinates (u = column, v = row)
        and ``float64 (M,)`` depth along the optical axis (points behind the camera have
        depth <= 0 and meaningless uv).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    h = np.concatenate([p, np.ones((p.shape[0], 1))], axis=1) @ np.asarray(lidar2img_matrix, np.float64).T
    depth = h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[:, :2] / depth[:, None]
    return uv, depth


def scale_intrinsic(K, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image resized to the destination width and centre-cropped/padded in height.

    The image is scaled by ``s = W_dst / W_src`` (both axes), then its height ``s H_src`` is
    cropped (or padded) symmetrically to ``H_dst``: ``f' = s f``, ``cx' = s cx``,
    ``cy' = s cy - (s H_src - H_dst) / 2``. For 1600x900 -> 400x224: ``s = 0.25``.

    Args:
        K: ``(3, 3)`` intrinsics of the source image.
        src_size, dst_size: ``(height, width)`` in pixels.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    (hs, ws), (hd, wd) = src_size, dst_size
    s = wd / ws
    out = K.copy()
    out[0, :] *= s
    out[1, :] *= s
    out[1, 2] -= (s * hs - hd) / 2.0
    return out


def yaw_matrix(yaw: float) -> np.ndarray:
    """``float64 (3, 3)`` rotation by ``yaw`` radians about +z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_axes(yaw: float) -> np.ndarray:
    """The camera -> frame rotation of a level camera looking along ``yaw`` (radians from +x).

    Columns are the camera's x (right), y (down) and z (forward) axes in the frame.
    """
    f = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return np.stack([right, down, f], axis=1)


# ---------------------------------------------------------------------------------------------
# the rig
# ---------------------------------------------------------------------------------------------
def lidar_to_ego(heading: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR -> ego pose ``(rotation (3, 3), translation (3,))`` when the car faces ``heading``.

    ``heading`` is the direction of the car's forward axis in the LiDAR frame (radians from
    LiDAR +x). The LiDAR sits at :data:`LIDAR_IN_EGO`; ``p_ego = R p_lidar + t``.
    """
    return yaw_matrix(-heading), np.asarray(LIDAR_IN_EGO, dtype=np.float64)


def nuscenes_rig(height: int = 224, width: int = 400, heading: float = 0.0,
                 rig: tuple[RigCamera, ...] = NUSCENES_RIG) -> list[Camera]:
    """The six cameras of :data:`NUSCENES_RIG` posed in the LiDAR frame.

    Args:
        height, width: image size in pixels; intrinsics are scaled from 1600x900 with
            :func:`scale_intrinsic` (width-matched, height centre-cropped/padded).
        heading: the car's forward direction in the LiDAR frame (radians from +x); the whole
            rig turns with it about the LiDAR's vertical axis.
        rig: camera layout in the ego frame.

    Returns:
        Six :class:`Camera` in :data:`CAMERA_NAMES` order.
    """
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    R_le, t_le = lidar_to_ego(heading)
    R_el = R_le.T  # ego -> lidar
    cams = []
    for rc in rig:
        K = np.array([[rc.focal, 0.0, rc.principal[0]], [0.0, rc.focal, rc.principal[1]], [0.0, 0.0, 1.0]])
        K = scale_intrinsic(K, NUSCENES_IMAGE_SIZE, (height, width))
        rot_ego = camera_axes(math.radians(rc.yaw_deg))
        pos_lidar = R_el @ (np.asarray(rc.position) - t_le)
        cams.append(Camera(rc.name, K, R_el @ rot_ego, pos_lidar, height, width))
    return cams


def parse_resolution(text: str) -> tuple[int, int]:
    """``"HxW"`` (e.g. ``"224x400"``) -> ``(H, W)``; raises ``ValueError`` otherwise."""
    parts = str(text).lower().replace("×", "x").split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"resolution must look like HxW (e.g. 224x400), got {text!r}") from None
    if not (8 <= h <= 4096 and 8 <= w <= 4096):
        raise ValueError(f"resolution must be between 8 and 4096 pixels per side, got {h}x{w}")
    return h, w


__all__ = [
    "CAMERA_NAMES", "Camera", "LIDAR_IN_EGO", "NUSCENES_IMAGE_SIZE", "NUSCENES_RIG", "RigCamera",
    "camera_axes", "lidar2cam", "lidar2img", "lidar_to_ego", "nuscenes_rig",
    "parse_resolution", "project_points", "scale_intrinsic", "yaw_matrix",
]
