"""quadtk — differentiable superquadric mixtures for 3D semantic occupancy.

Importing quadtk compiles nothing: Taichi is initialised on the first kernel call.
"""

import os as _os

_os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # taichi's import otherwise calls a server

__version__ = "0.1.0"

from .core import (  # noqa: E402
    CLASS_NAMES,
    PALETTE,
    GridSpec,
    ParamRanges,
    RawParams,
    Superquadrics,
    activate,
    deactivate,
)
from .ops import MixtureOutput, superquadric_mixture  # noqa: E402

__all__ = [
    "__version__", "CLASS_NAMES", "PALETTE", "GridSpec", "ParamRanges", "RawParams",
    "Superquadrics", "activate", "deactivate", "MixtureOutput", "superquadric_mixture",
]
