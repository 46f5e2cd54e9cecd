"""Fitting semantic superquadric mixtures to voxel grids (``quadtk fit``)."""

from .config import (
    FIT_RANGES,
    FitAutoConfig,
    FitConfig,
    FitLossConfig,
    FitOptimConfig,
    FitPruneSplitConfig,
    LearningRates,
)
from .fitter import FitResult, fit
from .init import initialize

__all__ = ["FIT_RANGES", "FitAutoConfig", "FitConfig", "FitLossConfig", "FitOptimConfig", "FitPruneSplitConfig",
           "LearningRates", "FitResult", "fit", "initialize"]
