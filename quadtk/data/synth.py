"""A synthetic nuScenes-like multi-camera occupancy dataset: GT grids, six rendered views, infos.

Each frame is one procedural scene (:func:`quadtk.data.scenes.build_scene`) with the car at the
LiDAR origin, facing along the main road; the six cameras of
:func:`quadtk.data.cameras.nuscenes_rig` are turned with it and the views are drawn by the
ray caster (:func:`quadtk.data.raycast.raycast`).

Layout of a dataset root (nuScenes-like; ``<stem>`` = ``synth-<split>-<seed>-<index:05d>``)::

    ROOT/
      samples/CAM_FRONT/<stem>__CAM_FRONT.jpg       (one folder per camera; .jpg or .png)
      ...
      occupancy/<stem>.pcd.bin.npy                  SurroundOcc GT: int64 (M, 4) [x, y, z, label]
      synth_infos_<split>.pkl                       written last, atomically
      synth_<split>.manifest.json                   {"status": "in_progress" | "complete", ...}

The info pickle follows the SurroundOcc / mmdet3d layout (docs/design.md §7.6)::

    {"infos": {"synth-<split>-<seed>-<index:05d>": [frame]},   # scene name -> frames (one each)
     "metadata": {"version": "quadtk-synth-1", "grid": GridSpec.to_dict(), "image_size": (H, W),
                  "camera_names": [...], "config": {...}}}

    frame = {"token": 32 hex chars, "scene_name", "scene_token", "frame_idx": 0, "timestamp",
             "lidar_path": "samples/LIDAR_TOP/<stem>.pcd.bin",   # not written: no point cloud
             "occ_path": "occupancy/<stem>.pcd.bin.npy",          # the GT, relative to ROOT
             "lidar2ego_rotation": [w, x, y, z], "lidar2ego_translation": [x, y, z],
             "ego2global_rotation": [w, x, y, z], "ego2global_translation": [x, y, z],
             "cams": {name: {"data_path", "type", "sample_data_token", "timestamp",
                             "sensor2lidar_rotation": float64 (3, 3),
                             "sensor2lidar_translation": float64 (3,),
                             "sensor2ego_rotation": [w, x, y, z], "sensor2ego_translation",
                             "cam_intrinsic": float64 (3, 3)}}}

Paths are relative to the dataset root (real nuScenes infos hold ``./data/nuscenes/...``
paths; :class:`quadtk.data.datasets.OccupancyDataset` resolves both). The LiDAR frame is the
grid frame; the LiDAR is rotated about z by the car's heading relative to the ego frame
(``lidar2ego_rotation`` is a yaw of ``-heading``), as real nuScenes LiDARs are by about -90 deg.

A half-written dataset never looks complete: the manifest says ``in_progress`` from the start,
every file is written atomically (temporary sibling + rename), the info pickle is written only
after every frame, and the manifest turns ``complete`` last. Rerunning with the same settings
resumes (frames whose files all exist are kept); other settings are refused unless
``force=True``, which regenerates everything.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import pickle
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.grid import GridSpec
from ..core.superquadrics import matrix_to_quat_np
from ..io.atomic import atomic_path
from ..io.grids import OccupancyGrid, save_grid
from .cameras import CAMERA_NAMES, Camera, lidar_to_ego, nuscenes_rig, yaw_matrix
from .raycast import RenderResult, RenderStyle, raycast
from .scenes import Scene, SceneConfig, build_scene

#: Version string stored in the info metadata and the manifest.
SYNTH_VERSION = "quadtk-synth-1"
#: Default image size (height, width): nuScenes 1600x900 scaled by 1/4, 225 rows cropped to 224.
DEFAULT_RESOLUTION: tuple[int, int] = (224, 400)
IMAGE_FORMATS: tuple[str, ...] = ("jpg", "png")
#: Key of the ground-truth path in each frame of the info pickle.
OCC_PATH_KEY = "occ_path"


class SynthError(RuntimeError):
    """The output folder holds a dataset the requested run may not touch (one line, names it)."""


class SplitExistsError(SynthError):
    """The split's files exist — with other settings, with an unreadable manifest, or not written
    by quadtk synth — and only regenerating it (``force=True``) replaces them."""


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Attributes:
        scenes: number of frames (one scene each), >= 1.
        seed: base seed; frame ``i`` uses :func:`scene_seed` ``(seed, i)``, so a frame does not
            depend on how many frames are generated.
        split: name of the split ("train", "val", ...): names the info pickle and the files, so
            several splits can share one root.
        resolution: ``(height, width)`` of every image.
        image_format: "jpg" (quality ``jpeg_quality``) or "png".
        jpeg_quality: JPEG quality 1..100.
        grid: the occupancy grid (SurroundOcc by default; the GT is written in SurroundOcc
            ``.npy`` format, which does not store the grid, so it is kept in the metadata).
        scene: settings of the procedural scene generator.
        style: appearance of the rendered images.
    """

    scenes: int
    seed: int = 0
    split: str = "train"
    resolution: tuple[int, int] = DEFAULT_RESOLUTION
    image_format: str = "jpg"
    jpeg_quality: int = 92
    grid: GridSpec = field(default_factory=GridSpec.surroundocc)
    scene: SceneConfig = field(default_factory=SceneConfig)
    style: RenderStyle = field(default_factory=RenderStyle)

    def __post_init__(self) -> None:
        if isinstance(self.scenes, bool) or not isinstance(self.scenes, int) or self.scenes < 1:
            raise ValueError(f"scenes must be a positive integer, got {self.scenes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not self.split or not all(c.isalnum() or c in "_-" for c in self.split):
            raise ValueError(f"split must be a non-empty name of letters, digits, '_' or '-', got {self.split!r}")
        h, w = self.resolution
        if not (8 <= h <= 4096 and 8 <= w <= 4096):
            raise ValueError(f"resolution must be 8..4096 pixels per side, got {h}x{w}")
        object.__setattr__(self, "resolution", (int(h), int(w)))
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {self.image_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")

    def to_dict(self) -> dict:
        """JSON-able settings (compared on resume)."""
        return {
            "version": SYNTH_VERSION,
            "scenes": self.scenes,
            "seed": self.seed,
            "split": self.split,
            "resolution": list(self.resolution),
            "image_format": self.image_format,
            "jpeg_quality": self.jpeg_quality,
            "grid": self.grid.to_dict(),
            "scene": _jsonable(dataclasses.asdict(self.scene)),
            "style": _jsonable(dataclasses.asdict(self.style)),
        }

    @property
    def infos_name(self) -> str:
        return f"synth_infos_{self.split}.pkl"

    @property
    def manifest_name(self) -> str:
        return f"synth_{self.split}.manifest.json"


@dataclass
class SynthFrame:
    """One generated frame in memory.

    Attributes:
        scene: the procedural scene (labels ``uint8 (X, Y, Z)``).
        cameras: the six posed cameras.
        render: the rendered views (``uint8 (6, H, W, 3)``, hit classes, depths).
        info: the frame's record for the info pickle (paths relative to the root).
    """

    scene: Scene
    cameras: list[Camera]
    render: RenderResult | None
    info: dict


@dataclass
class SynthReport:
    """What :func:`generate_dataset` did."""

    root: Path
    infos_path: Path
    manifest_path: Path
    frames: int
    rendered: int
    resumed: int
    seconds: float
    already_complete: bool = False


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def scene_seed(seed: int, index: int) -> int:
    """The generator seed of frame ``index`` of a run with base ``seed`` (a 32-bit integer)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def frame_stem(config: SynthConfig, index: int) -> str:
    """File stem (and scene name) of frame ``index``: ``synth-<split>-<seed>-<index:05d>``."""
    return f"synth-{config.split}-{config.seed}-{index:05d}"


def _token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in ("quadtk-synth", *parts)).encode()).hexdigest()


def frame_paths(config: SynthConfig, index: int) -> dict[str, str]:
    """Relative paths of frame ``index``: ``occ`` and one per camera name."""
    stem = frame_stem(config, index)
    out = {name: f"samples/{name}/{stem}__{name}.{config.image_format}" for name in CAMERA_NAMES}
    out["occ"] = f"occupancy/{stem}.pcd.bin.npy"
    out["lidar"] = f"samples/LIDAR_TOP/{stem}.pcd.bin"
    return out


def _frame_info(config: SynthConfig, index: int, scene: Scene, cameras: list[Camera]) -> dict:
    """The info-pickle record of one frame."""
    stem = frame_stem(config, index)
    paths = frame_paths(config, index)
    heading = scene.roads[0].theta
    rng = np.random.default_rng(scene_seed(config.seed, index) ^ 0x5EED)
    # where the car is in the (fictional) world: a random pose in a 2 km square
    world_yaw = float(rng.uniform(-math.pi, math.pi))
    ego2global_t = [float(rng.uniform(0, 2000)), float(rng.uniform(0, 2000)), 0.0]
    R_le, t_le = lidar_to_ego(heading)
    timestamp = 1_600_000_000_000_000 + index * 500_000
    cams = {}
    for cam in cameras:
        R_ce = R_le @ cam.rotation  # camera -> ego
        cams[cam.name] = {
            "data_path": paths[cam.name],
            "type": cam.name,
            "sample_data_token": _token(config.split, config.seed, index, cam.name),
            "timestamp": timestamp,
            "sensor2lidar_rotation": cam.rotation.copy(),
            "sensor2lidar_translation": cam.translation.copy(),
            "sensor2ego_rotation": matrix_to_quat_np(R_ce).tolist(),
            "sensor2ego_translation": (R_le @ cam.translation + t_le).tolist(),
            "cam_intrinsic": cam.intrinsic.copy(),
        }
    return {
        "token": _token(config.split, config.seed, index),
        "scene_name": stem,
        "scene_token": _token(config.split, config.seed, index, "scene"),
        "frame_idx": 0,
        "timestamp": timestamp,
        "lidar_path": paths["lidar"],
        OCC_PATH_KEY: paths["occ"],
        "lidar2ego_rotation": matrix_to_quat_np(R_le).tolist(),
        "lidar2ego_translation": t_le.tolist(),
        "ego2global_rotation": matrix_to_quat_np(yaw_matrix(world_yaw)).tolist(),
        "ego2global_translation": ego2global_t,
        "cams": cams,
    }


def synth_frame(config: SynthConfig, index: int, render: bool = True) -> SynthFrame:
    """Generate frame ``index`` of ``config`` in memory (no files).

    Args:
        config: the run settings.
        index: frame number, 0 <= index < config.scenes.
        render: draw the six views (False: scene, cameras and info only).
    """
    if not 0 <= index < config.scenes:
        raise ValueError(f"frame index {index} is outside 0..{config.scenes - 1}")
    scene = build_scene(scene_seed(config.seed, index), config.grid, config.scene)
    h, w = config.resolution
    cameras = nuscenes_rig(h, w, heading=scene.roads[0].theta)
    out = raycast(scene.labels, scene.grid, cameras, config.style) if render else None
    return SynthFrame(scene, cameras, out, _frame_info(config, index, scene, cameras))


def encode_image(image: np.ndarray, image_format: str, jpeg_quality: int = 92) -> bytes:
    """``uint8 (H, W, 3)`` RGB -> JPEG or PNG bytes (deterministic for identical input)."""
    from PIL import Image

    buf = io.BytesIO()
    im = Image.fromarray(np.ascontiguousarray(image), "RGB")
    if image_format == "jpg":
        im.save(buf, format="JPEG", quality=jpeg_quality, subsampling=0, optimize=False)
    else:
        im.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_bytes(data)


def _write_json(path: Path, obj) -> None:
    _write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def read_manifest(path: Path) -> dict | None:
    """The manifest at ``path``, ``None`` if absent; :class:`SplitExistsError` if unreadable."""
    if not path.exists():
        return None
    try:
        m = json.loads(path.read_text())
        if not isinstance(m, dict) or "status" not in m or "config" not in m:
            raise ValueError("missing 'status' or 'config'")
        return m
    except (OSError, ValueError) as e:
        raise SplitExistsError(f"{path}: unreadable manifest ({e})") from None


def _diff(a: dict, b: dict) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def generate_dataset(
    root: str | Path,
    config: SynthConfig,
    *,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> SynthReport:
    """Write ``config.scenes`` frames, their info pickle and manifest under ``root``.

    Args:
        root: dataset root (created if needed).
        config: what to generate.
        force: regenerate everything, replacing an existing (complete or different) split.
        progress: called as ``progress(done, total)`` after each frame (and once with 0).

    Returns:
        A :class:`SynthReport`.

    Raises:
        SplitExistsError: the split exists with other settings, its manifest is unreadable, or an
            info pickle exists without a manifest, and ``force`` is false.
        SynthError: ``root`` is not a folder.
    """
    t_start = time.perf_counter()
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise SynthError(f"{root}: exists and is not a folder")
    root.mkdir(parents=True, exist_ok=True)
    infos_path = root / config.infos_name
    manifest_path = root / config.manifest_name
    want = config.to_dict()

    manifest = None if force else read_manifest(manifest_path)
    if not force:
        if manifest is None and infos_path.exists():
            raise SplitExistsError(f"{infos_path}: exists but was not written by quadtk synth")
        if manifest is not None and manifest["config"] != want:
            keys = ", ".join(_diff(manifest["config"], want))
            raise SplitExistsError(f"{manifest_path}: split {config.split!r} was generated with other settings ({keys})")
        if manifest is not None and manifest["status"] == "complete" and infos_path.exists():
            return SynthReport(root, infos_path, manifest_path, config.scenes, 0, config.scenes,
                               time.perf_counter() - t_start, already_complete=True)
    else:
        # from here on the split must not look complete
        for p in (manifest_path, infos_path):
            if p.exists():
                p.unlink()

    _write_json(manifest_path, {"status": "in_progress", "config": want, "created": time.time()})
    frames: list[tuple[str, dict]] = []
    rendered = resumed = 0
    if progress:
        progress(0, config.scenes)
    for i in range(config.scenes):
        paths = frame_paths(config, i)
        files = [root / paths[name] for name in CAMERA_NAMES] + [root / paths["occ"]]
        if not force and all(f.exists() for f in files):
            frame = synth_frame(config, i, render=False)
            resumed += 1
        else:
            frame = synth_frame(config, i)
            for k, name in enumerate(CAMERA_NAMES):
                data = encode_image(frame.render.images[k], config.image_format, config.jpeg_quality)
                _write_bytes(root / paths[name], data)
            occ = OccupancyGrid(frame.scene.labels, config.grid, format="surroundocc")
            (root / paths["occ"]).parent.mkdir(parents=True, exist_ok=True)
            with warnings.catch_warnings():  # "SurroundOcc files do not store the grid": the infos' metadata does
                warnings.simplefilter("ignore", UserWarning)
                save_grid(root / paths["occ"], occ, format="surroundocc", overwrite=True)  # last: marks the frame done
            rendered += 1
        frames.append((frame.info["scene_name"], frame.info))
        if progress:
            progress(i + 1, config.scenes)

    h, w = config.resolution
    payload = {
        "infos": {name: [info] for name, info in frames},
        "metadata": {
            "version": SYNTH_VERSION,
            "grid": config.grid.to_dict(),
            "image_size": (h, w),
            "camera_names": list(CAMERA_NAMES),
            "occ_format": "surroundocc",
            "occ_path_key": OCC_PATH_KEY,
            "config": want,
        },
    }
    _write_bytes(infos_path, pickle.dumps(payload, protocol=4))
    seconds = time.perf_counter() - t_start
    _write_json(manifest_path, {
        "status": "complete", "config": want, "frames": len(frames), "infos": infos_path.name,
        "completed": time.time(), "seconds": round(seconds, 3),
    })
    return SynthReport(root, infos_path, manifest_path, len(frames), rendered, resumed, seconds)


__all__ = [
    "DEFAULT_RESOLUTION", "IMAGE_FORMATS", "OCC_PATH_KEY", "SYNTH_VERSION", "SplitExistsError", "SynthConfig", "SynthError",
    "SynthFrame", "SynthReport", "encode_image", "frame_paths", "frame_stem", "generate_dataset",
    "read_manifest", "scene_seed", "synth_frame",
]
