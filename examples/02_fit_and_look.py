"""Fit superquadrics to a voxel grid from Python, then look at the result.

    python examples/02_fit_and_look.py out/ex02                       # a 32 x 32 m crop of the built-in scene
    python examples/02_fit_and_look.py out/ex02 --grid gt.npy -p 1600  # any grid file quadtk reads

Writes ``primitives.safetensors`` (the fitted superquadrics), ``scene.ply`` (their q = 0.5
surfaces coloured by class, for any mesh viewer) and, where Open3D's offscreen renderer runs,
``compare.png`` (ground truth next to the fit); prints IoU, mIoU and the time.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output folder")
    parser.add_argument("--grid", type=Path, help="grid file (default: a crop of the built-in scene)")
    parser.add_argument("-p", "--primitives", type=int, default=160)
    parser.add_argument("--iters", type=int, default=100)
    args = parser.parse_args(argv)

    from quadtk.data import default_scene
    from quadtk.export import export_file
    from quadtk.export.render import render_to_png, renderer_available
    from quadtk.fit import FitConfig, fit
    from quadtk.io import OccupancyGrid, load_grid, save_primitives

    if args.grid is not None:
        occ = load_grid(args.grid)
    else:
        labels, grid = default_scene()
        lo, size = (68, 68, 0), (64, 64, 16)  # 32 x 32 m around the car
        occ = OccupancyGrid(labels[68:132, 68:132], grid.crop(lo, size), format="dense")
    cfg = FitConfig(primitives=args.primitives, optim={"iters": args.iters})
    result = fit(occ.labels, occ.grid, cfg, valid=occ.mask)
    args.out.mkdir(parents=True, exist_ok=True)
    prims = save_primitives(args.out / "primitives.safetensors", result.superquadrics, occ.grid, overwrite=True)
    export_file(prims, args.out / "scene.ply", overwrite=True)
    print(f"IoU {result.metrics.iou:.4f}  mIoU {result.metrics.miou:.4f}  {result.iterations} iterations "
          f"in {result.seconds:.1f} s -> {prims}, {args.out / 'scene.ply'}")
    why = renderer_available()
    if why is None:
        render_to_png(occ, args.out / "compare.png", compare=result.superquadrics, grid=occ.grid, overwrite=True)
        print(f"picture: {args.out / 'compare.png'}")
    else:
        print(f"no picture: the offscreen renderer is unavailable ({why})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
