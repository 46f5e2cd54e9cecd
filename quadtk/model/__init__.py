"""The QuadricFormer network: camera images → semantic superquadrics → occupancy.

Modules (one per part): :mod:`.config` (settings and presets), :mod:`.backbone` (ResNet trunk,
deformable convolution, FPN, weights files), :mod:`.anchors`, :mod:`.attention` (deformable
cross-attention), :mod:`.sparse_conv`, :mod:`.blocks` (embedding, FFN, refine, the encoder
block), :mod:`.prune_split`, :mod:`.head` (mixture-op decoder and loss), :mod:`.quadricformer`.

The network imports the geometry core (:mod:`quadtk.core`, :mod:`quadtk.ops`), the losses and
:mod:`quadtk.io` (settings files, the primitives file reader); it never imports
:mod:`quadtk.data`, :mod:`quadtk.fit` or the CLI.

The design (shapes, key points, masking, pooling, the pruning-and-splitting rule, presets) is in
docs/design.md §10.
"""

from .backbone import LoadReport, WeightsError, load_backbone_weights
from .config import (
    PRESETS,
    AnchorConfig,
    AttentionConfig,
    BackboneConfig,
    HeadConfig,
    ModelConfig,
    NeckConfig,
    PruneSplitConfig,
    RefineConfig,
    SparseConvConfig,
    from_overrides,
    preset,
)
from .prune_split import prune_and_split
from .quadricformer import ModelOutput, QuadricFormer

__all__ = [
    "PRESETS", "AnchorConfig", "AttentionConfig", "BackboneConfig", "HeadConfig", "LoadReport", "ModelConfig",
    "ModelOutput", "NeckConfig", "PruneSplitConfig", "QuadricFormer", "RefineConfig", "SparseConvConfig", "WeightsError",
    "from_overrides", "load_backbone_weights", "preset", "prune_and_split",
]
