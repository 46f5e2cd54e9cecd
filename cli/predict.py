"""``quadtk predict``: the superquadrics and the grid a trained network predicts for frames."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import checked, console, fail

HELP = (
    "Predict frames with a checkpoint and write, per frame, OUT/<token>/primitives.safetensors (the predicted "
    "superquadrics) and prediction.npy (the predicted grid, SurroundOcc rows), plus metrics.json when the frame "
    "has ground truth; quadtk export and quadtk render show them."
)


def register(app: typer.Typer) -> None:
    app.command("predict", help=HELP)(predict_command)


def predict_command(
    checkpoint: Annotated[Path, typer.Argument(help="A checkpoint of quadtk train.")],
    infos: Annotated[Path, typer.Argument(help="Info pickle holding the frames (nuScenes / Occ3D layout or quadtk synth).")],
    frame: Annotated[Optional[list[str]], typer.Option("--frame", "-f", help="Frame index (negative: counted from the end) or token (repeatable; default all).")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("out/predict"),
    device: Annotated[str, typer.Option(help="auto (default), cpu or cuda.")] = "auto",
    threads: Annotated[Optional[int], typer.Option(help="CPU threads (default QUADTK_THREADS or all cores; 0 = all cores).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs.")] = False,
) -> None:
    from quadtk.ops.runtime import set_threads
    from quadtk.train import load_model, open_dataset, predict_frames, select_device

    checked(set_threads, threads)
    dev = checked(select_device, device)
    model, cfg, ckpt = load_model(checkpoint, dev)
    dataset = open_dataset(infos, cfg.data, cfg.model.image_size)
    tokens = {str(fr.get("token")): i for i, (_, fr) in enumerate(dataset.frames)}
    indices = []
    for f in frame or [str(i) for i in range(len(dataset))]:
        if f in tokens:
            indices.append(tokens[f])
        elif f.lstrip("-").isdigit() and -len(dataset) <= int(f) < len(dataset):
            indices.append(int(f) % len(dataset))
        else:
            fail(f"--frame {f!r} is neither a token nor an index of the {len(dataset)} frames of {infos}", code=2)
    written = predict_frames(model, dataset, indices, out, device=dev, overwrite=force,
                             extra={"checkpoint": str(checkpoint), "step": ckpt["step"]})
    for folder in written:
        console.print(f"wrote {folder}/primitives.safetensors and prediction.npy")
