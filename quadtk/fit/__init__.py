"""Fitting semantic superquadric mixtures to voxel grids (``quadtk fit``)."""

from .config import FIT_RANGES, AutoConfig, FitConfig, LearningRates, LossConfig, OptimConfig, PruneSplitConfig
from .fitter import FitResult, fit
from .init import initialize

__all__ = ["FIT_RANGES", "AutoConfig", "FitConfig", "LearningRates", "LossConfig", "OptimConfig", "PruneSplitConfig",
           "FitResult", "fit", "initialize"]
