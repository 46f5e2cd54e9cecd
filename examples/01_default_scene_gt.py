"""Save the built-in driving scene (the one `quadtk fit` fits without input) as a ground-truth file.

    python examples/01_default_scene_gt.py out/default_gt.npy          # SurroundOcc rows (M, 4)
    python examples/01_default_scene_gt.py out/default_gt.npz          # dense volume with its grid

The scene is ``quadtk.data.default_scene()``: procedural scene seed 0 on the SurroundOcc grid
(200 x 200 x 16 voxels of 0.5 m, x, y in [-50, 50] m, z in [-5, 3] m). A ``.npy`` is written in
the SurroundOcc format (``[x, y, z, label]`` rows; the grid is implied), a ``.npz`` as a dense
volume that stores its grid. Either can be passed to `quadtk fit`, `quadtk export` and
`quadtk render`. An existing file is kept unless ``--force`` is given.
"""

from __future__ import annotations

import argparse
import sys

from quadtk.data import default_scene
from quadtk.io import OccupancyGrid, save_grid


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="output file: .npy (SurroundOcc rows) or .npz (dense volume)")
    parser.add_argument("--force", action="store_true", help="replace an existing file")
    args = parser.parse_args(argv)
    labels, grid = default_scene()
    occ = OccupancyGrid(labels=labels, grid=grid, source="builtin:scene-0",
                        format="surroundocc" if args.path.lower().endswith(".npy") else "dense")
    try:
        path = save_grid(args.path, occ, overwrite=args.force)
    except FileExistsError:
        print(f"error: {args.path} already exists (pass --force to replace it)", file=sys.stderr)
        return 1
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {path} ({occ.num_occupied} occupied voxels, grid {grid.shape})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
