"""The geometry core: the differentiable superquadric-mixture op and its backends."""

from .mixture import BACKENDS, MixtureOutput, backend_function, superquadric_mixture
from .runtime import configure, set_threads
from .support import DEFAULT_THRESHOLD, SupportPlan, plan_support

__all__ = [
    "BACKENDS", "MixtureOutput", "backend_function", "superquadric_mixture", "configure",
    "set_threads", "DEFAULT_THRESHOLD", "SupportPlan", "plan_support",
]
