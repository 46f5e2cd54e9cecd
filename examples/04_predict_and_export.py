"""Predict one frame with a trained network and export what it predicted.

    python examples/04_predict_and_export.py out/ex03/checkpoints/last.pt data/synth/synth_infos_val.pkl out/ex04

Writes ``OUT/<token>/primitives.safetensors`` and ``prediction.npy`` (what ``quadtk predict``
writes), ``OUT/<token>/scene.glb`` (the predicted superquadrics as meshes, for a glTF viewer)
and, without a renderer too, ``OUT/<token>/bev.png``: the ground truth beside the prediction
seen from above.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("infos", type=Path, help="info pickle with the frame")
    parser.add_argument("out", type=Path, help="output folder")
    parser.add_argument("--frame", type=int, default=0, help="frame index (default 0)")
    args = parser.parse_args(argv)

    from quadtk.export import export_file
    from quadtk.export.render import render_to_png
    from quadtk.train import load_model, open_dataset, predict_frames

    model, cfg, _ = load_model(args.checkpoint)
    dataset = open_dataset(args.infos, cfg.data, cfg.model.image_size)
    (folder,) = predict_frames(model, dataset, [args.frame], args.out, overwrite=True)
    export_file(folder / "primitives.safetensors", folder / "scene.glb", overwrite=True)
    gt = dataset.ground_truth(args.frame)
    from quadtk.io import load_primitives

    sq, grid, _ = load_primitives(folder / "primitives.safetensors")
    render_to_png(gt, folder / "bev.png", compare=sq, view="bev", grid=grid, titles=("ground truth", "prediction"),
                  overwrite=True)
    print(f"wrote {folder}: primitives.safetensors, prediction.npy, scene.glb, bev.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
