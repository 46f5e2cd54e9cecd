"""The semantic class table shared by every part of quadtk (SurroundOcc nuScenes order).

Index 0 is ``noise`` (ignored by losses and metrics), 1..16 are the semantic classes and
17 is ``empty``. Superquadrics carry a distribution over the 17 classes 0..16; the mixture op
appends ``empty`` as channel 17 of its output.
"""

from __future__ import annotations

CLASS_NAMES: tuple[str, ...] = (
    "noise",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
    "empty",
)

NOISE = 0
EMPTY = 17
NUM_CLASSES = 18  # including empty
NUM_SEMANTIC = 17  # classes a primitive can carry: 0..16

# RGB colours from the paper; noise is drawn black and empty white.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0),
    (255, 120, 50),
    (255, 192, 203),
    (255, 255, 0),
    (0, 150, 245),
    (0, 255, 255),
    (200, 180, 0),
    (255, 0, 0),
    (255, 240, 150),
    (135, 60, 0),
    (160, 32, 240),
    (255, 0, 255),
    (139, 137, 137),
    (75, 0, 75),
    (150, 240, 80),
    (213, 213, 213),
    (0, 175, 0),
    (255, 255, 255),
)

# Class weights of the reference head loss for 0..17 (docs/design.md §8.2).
REFERENCE_CLASS_WEIGHTS: tuple[float, ...] = (
    1.0155, 1.0690, 1.3001, 1.0725, 0.9464, 1.1009, 1.2696, 1.0626, 1.1890,
    1.0622, 1.0060, 0.8571, 1.0392, 0.9087, 0.8936, 0.8549, 0.8528, 0.5,
)

assert len(CLASS_NAMES) == len(PALETTE) == len(REFERENCE_CLASS_WEIGHTS) == NUM_CLASSES


def class_index(name: str) -> int:
    """Index of a class by name; raises ``ValueError`` for an unknown name."""
    try:
        return CLASS_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown class {name!r}; known: {', '.join(CLASS_NAMES)}") from None
