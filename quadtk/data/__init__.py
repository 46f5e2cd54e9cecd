"""Data: the procedural scene generator (and, elsewhere, readers of the real datasets)."""

from .scenes import (
    GROUND_CLASSES,
    VEHICLE_CLASSES,
    Road,
    Scene,
    SceneConfig,
    SceneObject,
    build_scene,
    default_scene,
    dense_to_sparse,
    generate_scene,
    resolve_ground,
    sparse_to_dense,
)

__all__ = [
    "GROUND_CLASSES", "VEHICLE_CLASSES", "Road", "Scene", "SceneConfig", "SceneObject",
    "build_scene", "default_scene", "dense_to_sparse", "generate_scene", "resolve_ground",
    "sparse_to_dense",
]
