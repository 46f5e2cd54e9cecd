"""Fitting semantic superquadric mixtures to voxel grids (``quadtk fit``)."""

from .config import FitConfig, LearningRates
from .fitter import FitResult, fit
from .init import initialize

__all__ = ["FitConfig", "LearningRates", "FitResult", "fit", "initialize"]
