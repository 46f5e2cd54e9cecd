"""Training and evaluation of the QuadricFormer network.

Modules: :mod:`.config` (TrainConfig and its parts), :mod:`.data` (splits, resumable frame
order, seeded augmentation), :mod:`.checkpoint` (atomic, checked checkpoints),
:mod:`.distributed` (torchrun set-up, one GPU per rank), :mod:`.loop` (:func:`train`),
:mod:`.evaluate` (metrics, latency, the voxel-prior baseline), :mod:`.predict` (primitives and
grids of predicted frames).

Data comes only through :mod:`quadtk.data`; metrics from :mod:`quadtk.metrics`; primitives files
through :func:`quadtk.io.save_primitives`.

The design (frame order, checkpoints and resuming, one GPU per rank, evaluation) is in
docs/design.md §11.
"""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import DataConfig, OptimConfig, TrainConfig
from .distributed import Dist, select_device, setup
from .evaluate import EvalResult, VoxelPrior, evaluate, mean_colour, model_predictor
from .loop import RunError, TrainResult, train

__all__ = [
    "CheckpointError", "DataConfig", "Dist", "EvalResult", "OptimConfig", "RunError", "TrainConfig", "TrainResult",
    "VoxelPrior", "evaluate", "load_checkpoint", "mean_colour", "model_predictor", "save_checkpoint", "select_device", "setup", "train",
]
