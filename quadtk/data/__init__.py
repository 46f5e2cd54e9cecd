"""Data: the procedural scene generator, the camera rig and ray caster, the synthetic dataset
writer (``quadtk synth``) and the torch datasets that read it and the real formats.

Modules: :mod:`.scenes` (label volumes), :mod:`.cameras` (nuScenes-like rig, lidar2img),
:mod:`.raycast` (Taichi voxel ray caster), :mod:`.synth` (dataset writer),
:mod:`.transforms` (image geometry and augmentation), :mod:`.datasets` (``OccupancyDataset``);
the info pickles are read by :mod:`quadtk.io.infos`.
"""

from ..io.infos import DatasetError, load_infos, resolve_path
from .cameras import CAMERA_NAMES, Camera, lidar2img, nuscenes_rig
from .datasets import OccupancyDataset, collate_occupancy
from .raycast import RenderResult, RenderStyle, raycast
from .scenes import (
    GROUND_CLASSES,
    LAYOUTS,
    VEHICLE_CLASSES,
    Road,
    Scene,
    SceneConfig,
    SceneObject,
    build_scene,
    default_scene,
    generate_scene,
    layout,
    resolve_ground,
)
from .synth import SynthConfig, SynthError, generate_dataset, synth_frame
from .transforms import ImageAugConfig, MultiViewTransform, apply_image_affine

__all__ = [
    "CAMERA_NAMES", "Camera", "DatasetError", "GROUND_CLASSES", "ImageAugConfig", "LAYOUTS", "MultiViewTransform",
    "OccupancyDataset", "RenderResult", "RenderStyle", "Road", "Scene", "SceneConfig", "SceneObject",
    "SynthConfig", "SynthError", "VEHICLE_CLASSES", "apply_image_affine", "build_scene", "collate_occupancy",
    "default_scene", "generate_dataset", "generate_scene", "layout", "lidar2img", "load_infos",
    "nuscenes_rig", "raycast", "resolve_ground", "resolve_path", "synth_frame",
]
