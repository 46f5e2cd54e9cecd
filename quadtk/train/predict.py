"""Predictions of a trained network written as files.

:func:`predict_frames` writes, per frame, what ``quadtk export`` and ``quadtk render`` read::

    OUT/<token>/primitives.safetensors   the predicted superquadrics (shape, checkpoint, step in the metadata)
    OUT/<token>/prediction.npy           the predicted grid, SurroundOcc rows [x, y, z, label]
    OUT/<token>/metrics.json             IoU / mIoU of the frame when it has ground truth
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from ..io import OccupancyGrid, save_grid, save_primitives
from ..io.atomic import atomic_path
from ..io.errors import OutputExistsError
from ..metrics import occupancy_metrics
from ..model import QuadricFormer


def predict_frames(model: QuadricFormer, dataset, indices, out_dir, *, device: str = "cpu", overwrite: bool = False,
                   extra: dict | None = None, progress=None) -> list[Path]:
    """Predict frames ``indices`` of ``dataset`` and write their files (module docstring)."""
    from ..data import collate_occupancy

    out_dir = Path(out_dir)
    grid = model.cfg.grid
    written = []
    for k, i in enumerate(indices):
        batch = collate_occupancy([dataset[i]])
        token = batch["token"][0]
        folder = out_dir / token
        for name in ("primitives.safetensors", "prediction.npy"):
            if (folder / name).exists() and not overwrite:
                raise OutputExistsError(folder / name)
        sq, occ = model.predict(batch["images"].to(device), batch["lidar2img"].to(device))
        labels = occ.labels()[0].cpu()
        folder.mkdir(parents=True, exist_ok=True)
        save_primitives(folder / "primitives.safetensors", sq.to("cpu"), grid, shape=model.cfg.shape,
                        extra={**(extra or {}), "token": token, "frame": int(i)}, overwrite=overwrite)
        pred = OccupancyGrid(labels=labels.numpy().astype("uint8"), grid=grid, format="surroundocc", source=str(folder))
        with warnings.catch_warnings():  # "SurroundOcc files do not store the grid": the primitives file does
            warnings.simplefilter("ignore", UserWarning)
            save_grid(folder / "prediction.npy", pred, format="surroundocc", overwrite=overwrite)
        if batch["labels"] is not None:
            m = occupancy_metrics(labels, batch["labels"][0], None if batch["mask"] is None else batch["mask"][0])
            with atomic_path(folder / "metrics.json", overwrite=True) as tmp:
                tmp.write_text(json.dumps({"token": token, **m.to_dict()}, indent=2) + "\n")
        written.append(folder)
        if progress:
            progress(k + 1, len(indices))
    return written
