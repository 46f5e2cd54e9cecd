"""Data: the procedural scene generator, the camera rig and ray caster, the synthetic dataset
writer (``quadtk synth``) and the torch datasets that read it and the real formats.

Modules: :mod:`.scenes` (label volumes), :mod:`.cameras` (nuScenes-like rig, lidar2img),
:mod:`.raycast` (Taichi voxel ray caster), :mod:`.synth` (dataset writer),
:mod:`.datasets` (``OccupancyDataset``, image transforms).
"""

from .cameras import CAMERA_NAMES, Camera, lidar2img, nuscenes_rig
from .datasets import (
    DatasetError,
    ImageAugConfig,
    MultiViewTransform,
    OccupancyDataset,
    apply_image_affine,
    collate_occupancy,
    load_infos,
)
from .raycast import RenderResult, RenderStyle, raycast
from .scenes import (
    GROUND_CLASSES,
    VEHICLE_CLASSES,
    Road,
    Scene,
    SceneConfig,
    SceneObject,
    build_scene,
    default_scene,
    generate_scene,
    resolve_ground,
)
from .synth import SynthConfig, SynthError, generate_dataset, synth_frame

__all__ = [
    "CAMERA_NAMES", "Camera", "DatasetError", "GROUND_CLASSES", "ImageAugConfig", "MultiViewTransform",
    "OccupancyDataset", "RenderResult", "RenderStyle", "Road", "Scene", "SceneConfig", "SceneObject",
    "SynthConfig", "SynthError", "VEHICLE_CLASSES", "apply_image_affine", "build_scene", "collate_occupancy",
    "default_scene", "generate_dataset", "generate_scene", "lidar2img", "load_infos",
    "nuscenes_rig", "raycast", "resolve_ground", "synth_frame",
]
