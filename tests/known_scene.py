"""A small scene of known superquadrics, shared by the loss, initialisation, fitter and CLI tests."""

import numpy as np
import torch

from quadtk import GridSpec, Superquadrics, superquadric_mixture
from quadtk.io import OccupancyGrid, save_grid

GRID = GridSpec((-4.0, -4.0, -1.5), 0.25, (32, 32, 12))


def known_scene():
    """Five superquadrics of four classes, rendered to labels by the mixture op itself.

    Their eps1 are small (boxes, cylinders, rounded slabs: the shapes of a driving scene). An
    ellipsoid (eps1 = 1) has a soft occupancy profile, and the fitting losses, which reward
    confident probabilities, prefer a sharper box-like stand-in for it.
    """
    sq = Superquadrics.create(
        [[-2.0, -2.0, 0.0], [1.5, -1.0, -0.5], [0.0, 2.0, 0.2], [2.0, 2.2, 0.0], [-1.8, 1.5, -0.6]],
        [[1.2, 0.6, 0.5], [0.8, 0.8, 0.8], [1.5, 0.4, 0.6], [0.5, 0.5, 1.0], [0.6, 1.2, 0.4]],
        quats=[[1, 0, 0, 0], [0.92, 0, 0, 0.38], [0.97, 0.1, 0, 0.2], [1, 0, 0, 0], [0.9, 0, 0.3, 0]],
        eps1=[0.3, 0.5, 0.4, 0.2, 0.3], eps2=[0.3, 1.0, 0.8, 1.0, 0.4],
        semantics=[4, 15, 10, 16, 4], dtype=torch.float64,
    )
    labels = superquadric_mixture(sq, GRID, threshold=0.0).labels()[0].to(torch.uint8)
    return sq, labels


def grid_file(path, labels, grid: GridSpec = GRID):
    """Write ``labels`` ``(X, Y, Z)`` as a dense ``.npz`` grid file; returns ``path``."""
    save_grid(path, OccupancyGrid(labels=np.asarray(labels).astype(np.uint8), grid=grid, format="dense"),
              format="dense")
    return path
