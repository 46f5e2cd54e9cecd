"""The torch device a command or a run asks for: ``auto``, ``cpu`` or ``cuda``, checked in one place.

Every entry point that takes a device (:func:`quadtk.fit.fit`, :func:`quadtk.train.select_device`
and through it training, evaluation and prediction) resolves it here, so asking for CUDA on a
machine without a GPU is the same one-line error everywhere (:data:`NO_GPU`) instead of
whatever torch raises on the first tensor moved there.
"""

from __future__ import annotations

import torch

#: The device names the settings accept.
DEVICES = ("auto", "cpu", "cuda")
#: The message of :func:`resolve_device` when CUDA is asked for but there is no GPU.
NO_GPU = "device cuda requested but no CUDA GPU is available"


def resolve_device(device: str) -> str:
    """``"cpu"`` or ``"cuda"``: ``auto`` is CUDA when a GPU is available, else the CPU.

    Raises:
        ValueError: a name other than :data:`DEVICES`, or ``cuda`` without a GPU (:data:`NO_GPU`).
    """
    if device not in DEVICES:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {device!r}")
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(NO_GPU)
    return device
