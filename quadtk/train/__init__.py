"""Training and evaluation of the QuadricFormer network.

Modules: :mod:`.config` (TrainConfig and its parts), :mod:`.frames` (splits, resumable frame
order, seeded augmentation), :mod:`.checkpoint` (atomic, checked checkpoints, the run folder's
checkpointer, a network from its checkpoint), :mod:`.distributed` (torchrun set-up, one GPU per
rank), :mod:`.step` (one optimizer step: forward, loss, backward, clip), :mod:`.loop`
(:func:`train`: set-up and the loop over the parts), :mod:`.evaluate` (metrics, latency, a
checkpoint's scores, the voxel-prior baseline), :mod:`.predict` (primitives and grids of
predicted frames).

Data comes only through :mod:`quadtk.data`; metrics from :mod:`quadtk.metrics`; primitives files
through :func:`quadtk.io.save_primitives`.

The design (frame order, checkpoints and resuming, one GPU per rank, evaluation) is in
docs/design.md §11.
"""

from .checkpoint import CheckpointError, RunError, SettingsDiffer, load_checkpoint, load_model, save_checkpoint
from .config import DataConfig, OptimConfig, TrainConfig
from .distributed import Dist, select_device, setup
from .evaluate import (CheckpointEval, EvalResult, OtherFrameImages, VoxelPrior, evaluate, evaluate_checkpoint, mean_colour,
                       model_predictor)
from .frames import open_dataset, resolve_splits
from .loop import TrainResult, train
from .predict import predict_frames

__all__ = [
    "CheckpointError", "CheckpointEval", "DataConfig", "Dist", "EvalResult", "OptimConfig", "RunError", "SettingsDiffer",
    "OtherFrameImages", "TrainConfig", "TrainResult", "VoxelPrior", "evaluate", "evaluate_checkpoint", "load_checkpoint", "load_model", "mean_colour", "model_predictor",
    "open_dataset", "predict_frames", "resolve_splits", "save_checkpoint", "select_device", "setup", "train",
]
