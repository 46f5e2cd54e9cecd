"""Torch datasets of six-camera frames with semantic occupancy ground truth (real or synthetic).

:class:`OccupancyDataset` reads an info pickle in the SurroundOcc / mmdet3d layout
(docs/design.md §7.6) — nuScenes infos, GaussianFormer-style scene dictionaries, or what
``quadtk synth`` writes — the six camera images of each frame and its ground truth:

* **SurroundOcc** (``occ_format="surroundocc"``): ``.npy`` rows ``[x, y, z, label]``. The path
  is the frame's ``occ_path`` (relative to ``occ_root``, else ``data_root``) or, as in
  SurroundOcc, ``occ_root / (basename(lidar_path) + ".npy")``.
* **Occ3D-nuScenes** (``occ_format="occ3d"``): ``labels.npz`` with ``semantics`` and the
  camera / LiDAR masks (:func:`quadtk.io.grids.load_grid` ``format="occ3d"``). The path is the
  frame's ``occ_path`` (a ``labels.npz`` or the folder holding one) or Occ3D's own layout
  ``occ_root / <scene name> / <token> / labels.npz``.
* ``"auto"`` decides per file (an ``.npz`` with ``semantics`` is Occ3D).

Image paths (``cams[name]["data_path"]``) may be absolute, relative to ``data_root``, or carry
a prefix such as ``./data/nuscenes/`` (the part from ``samples/`` or ``sweeps/`` on is then
joined to ``data_root``; :func:`quadtk.io.infos.resolve_path`). The pickle itself is read by
:func:`quadtk.io.infos.load_infos`; the image transforms are :mod:`quadtk.data.transforms`.

Every sample is a dict (N = number of cameras, 6 by default)::

    images      float32 (N, 3, H, W)   RGB in [0, 1] (or normalised, see ImageAugConfig.normalize)
    lidar2img   float32 (N, 4, 4)      K · [R | -R t], R = inverse(sensor2lidar_rotation),
                                        updated for resize / crop / flip
    intrinsics  float32 (N, 3, 3)      K after the image transform
    extrinsics  float32 (N, 4, 4)      camera -> LiDAR pose [sensor2lidar_rotation | translation]
                                        (camera -> ego with frame="ego", the Occ3D default)
    img_aug     float32 (N, 3, 3)      the image-space affine applied to each camera
    frame       str                    "lidar" or "ego": the frame lidar2img maps from
    labels      int64 (X, Y, Z)        0 noise, 1..16 classes, 17 empty (None without GT)
    mask        bool (X, Y, Z) | None  voxels that count (Occ3D camera mask); None = all
    token, scene (str), index (int), image_paths (list of str)

Use :func:`collate_occupancy` as the ``collate_fn`` of a ``DataLoader`` (masks may be None).

Every problem with an input — a missing or corrupt file, a pickle without the expected keys,
a malformed matrix — raises :class:`DatasetError` (a ``ValueError``) with one line naming the
file and, where it applies, the frame and the key.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..core.grid import GridSpec
from ..core.superquadrics import quat_to_matrix_np
from ..io.errors import one_line
from ..io.grids import GridFormatError, load_grid
from ..io.infos import DatasetError, load_infos, resolve_path
from .cameras import CAMERA_NAMES, lidar2img as _lidar2img
from .transforms import MultiViewTransform

OCC_FORMATS: tuple[str, ...] = ("auto", "surroundocc", "occ3d")
_CAM_KEYS = ("data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic")


def _matrix(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``, or a DatasetError naming ``where``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where} must be a numeric {shape} array") from None
    if arr.size != int(np.prod(shape)):
        raise DatasetError(f"{where} must have shape {shape}, got {arr.shape}")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{where} has non-finite values")
    return arr


# ---------------------------------------------------------------------------------------------
# the dataset
# ---------------------------------------------------------------------------------------------
class OccupancyDataset(Dataset):
    """Six-camera frames with semantic occupancy GT, from an info pickle (see module docstring).

    Args:
        infos_path: the info pickle.
        data_root: folder the image paths are relative to (default: the pickle's folder).
        occ_root: folder of the GT files (default ``data_root``); see the module docstring.
        occ_format: "auto", "surroundocc" or "occ3d".
        occ_key: frame key holding the GT path (default ``"occ_path"``; absent -> derived).
        mask: Occ3D mask source, "camera" (default), "lidar" or "none".
        grid: grid of SurroundOcc files (default: the pickle's ``metadata["grid"]`` if any,
            else :meth:`GridSpec.surroundocc`); Occ3D files use :meth:`GridSpec.occ3d`.
        cameras: camera names, in output order (default the six nuScenes cameras).
        transform: a :class:`MultiViewTransform` (default: none, images as stored).
        load_occ: read the GT (False: ``labels`` and ``mask`` are None).
        frame: frame of the grid the projections map from: "lidar" (SurroundOcc) or "ego"
            (Occ3D: ``lidar2img`` becomes ``lidar2img @ inverse(lidar2ego)`` and ``extrinsics``
            the camera -> ego pose, from the frame's ``lidar2ego_rotation`` (wxyz) and
            ``lidar2ego_translation``); default "ego" for ``occ_format="occ3d"``, else "lidar".

    Raises:
        DatasetError: bad pickle or a frame without the needed keys (checked for every frame
            up front); files are checked when a sample is read.

    Example:
        >>> ds = OccupancyDataset("data/synth/synth_infos_train.pkl")   # doctest: +SKIP
        >>> s = ds[0]; s["images"].shape, s["lidar2img"].shape, s["labels"].shape
        (torch.Size([6, 3, 224, 400]), torch.Size([6, 4, 4]), torch.Size([200, 200, 16]))
    """

    def __init__(
        self,
        infos_path: str | os.PathLike,
        data_root: str | os.PathLike | None = None,
        *,
        occ_root: str | os.PathLike | None = None,
        occ_format: str = "auto",
        occ_key: str = "occ_path",
        mask: str = "camera",
        grid: GridSpec | None = None,
        cameras: Sequence[str] = CAMERA_NAMES,
        transform: MultiViewTransform | None = None,
        load_occ: bool = True,
        frame: str | None = None,
    ):
        if frame is None:
            frame = "ego" if occ_format == "occ3d" else "lidar"
        if frame not in ("lidar", "ego"):
            raise ValueError(f"frame must be 'lidar' or 'ego', got {frame!r}")
        self.frame = frame
        if occ_format not in OCC_FORMATS:
            raise ValueError(f"occ_format must be one of {OCC_FORMATS}, got {occ_format!r}")
        if mask not in ("camera", "lidar", "none"):
            raise ValueError(f"mask must be 'camera', 'lidar' or 'none', got {mask!r}")
        self.infos_path = Path(infos_path)
        self.frames, self.metadata = load_infos(self.infos_path)
        self.data_root = Path(data_root) if data_root is not None else self.infos_path.parent
        self.occ_root = Path(occ_root) if occ_root is not None else None
        self.occ_format, self.occ_key, self.mask = occ_format, occ_key, mask
        self.cameras = tuple(cameras)
        self.transform = transform
        self.load_occ = bool(load_occ)
        if grid is None and isinstance(self.metadata.get("grid"), dict):
            try:
                grid = GridSpec.from_dict(self.metadata["grid"])
            except ValueError as e:
                raise DatasetError(f"{self.infos_path}: metadata['grid'] is malformed ({e})") from None
        self.grid = grid
        for i in range(len(self.frames)):
            self._check_frame(i)

    def __len__(self) -> int:
        return len(self.frames)

    # -- validation ---------------------------------------------------------------------------
    def _where(self, i: int) -> str:
        tok = self.frames[i][1].get("token", "?")
        return f"{self.infos_path}: frame {i} (token {tok})"

    def _check_frame(self, i: int) -> None:
        _, fr = self.frames[i]
        where = self._where(i)
        if "token" not in fr:
            raise DatasetError(f"{self.infos_path}: frame {i}: key 'token' missing")
        cams = fr.get("cams")
        if not isinstance(cams, dict):
            raise DatasetError(f"{where}: key 'cams' missing" if cams is None else f"{where}: 'cams' must be a dict")
        for name in self.cameras:
            if name not in cams:
                raise DatasetError(f"{where}: key 'cams'['{name}'] missing (has {sorted(cams)})")
            for key in _CAM_KEYS:
                if key not in cams[name]:
                    raise DatasetError(f"{where}: key 'cams'['{name}']['{key}'] missing")
        if self.frame == "ego":
            for key in ("lidar2ego_rotation", "lidar2ego_translation"):
                if key not in fr:
                    raise DatasetError(f"{where}: key '{key}' missing (needed for frame='ego')")
        if self.load_occ and self.occ_key not in fr:
            if self.occ_root is None:
                raise DatasetError(f"{where}: key '{self.occ_key}' missing and no occ_root given to derive the GT path")
            if self.occ_format in ("surroundocc", "auto") and "lidar_path" not in fr:
                raise DatasetError(f"{where}: keys '{self.occ_key}' and 'lidar_path' missing; cannot find the GT")

    # -- pieces -------------------------------------------------------------------------------
    def occ_path(self, index: int) -> Path:
        """Path of the GT file of frame ``index`` (see the module docstring)."""
        scene, fr = self.frames[index]
        root = self.occ_root if self.occ_root is not None else self.data_root
        if self.occ_key in fr:
            p = resolve_path(root, str(fr[self.occ_key]))
            if p.is_dir():
                p = p / "labels.npz"
            return p
        if self.occ_format == "occ3d":
            return self.occ_root / scene / str(fr["token"]) / "labels.npz"
        p = self.occ_root / (Path(str(fr["lidar_path"])).name + ".npy")
        if self.occ_format == "auto" and not p.exists():
            alt = self.occ_root / scene / str(fr["token"]) / "labels.npz"
            if alt.exists():
                return alt
        return p

    def camera_matrices(self, index: int) -> dict[str, np.ndarray]:
        """Stored calibration of frame ``index``, float64: ``intrinsics (N, 3, 3)``,
        ``extrinsics (N, 4, 4)`` camera -> LiDAR, ``lidar2img (N, 4, 4)`` (before transforms)."""
        _, fr = self.frames[index]
        Ks, Es, Ls = [], [], []
        for name in self.cameras:
            cam = fr["cams"][name]
            pre = f"{self._where(index)}: 'cams'['{name}']"
            K = _matrix(cam["cam_intrinsic"], (3, 3), f"{pre}['cam_intrinsic']")
            R = _matrix(cam["sensor2lidar_rotation"], (3, 3), f"{pre}['sensor2lidar_rotation']")
            t = _matrix(cam["sensor2lidar_translation"], (3,), f"{pre}['sensor2lidar_translation']")
            if abs(np.linalg.det(R)) < 1e-6:
                raise DatasetError(f"{pre}['sensor2lidar_rotation'] is singular")
            E = np.eye(4)
            E[:3, :3], E[:3, 3] = R, t
            Ks.append(K)
            Es.append(E)
            Ls.append(_lidar2img(K, R, t))
        Es, Ls = np.stack(Es), np.stack(Ls)
        if self.frame == "ego":
            T = self.lidar2ego(index)
            Es, Ls = T @ Es, Ls @ np.linalg.inv(T)
        return {"intrinsics": np.stack(Ks), "extrinsics": Es, "lidar2img": Ls}

    def lidar2ego(self, index: int) -> np.ndarray:
        """``float64 (4, 4)`` LiDAR -> ego transform of frame ``index`` (from wxyz + translation)."""
        _, fr = self.frames[index]
        where = self._where(index)
        q = _matrix(fr.get("lidar2ego_rotation"), (4,), f"{where}: 'lidar2ego_rotation'")
        if np.linalg.norm(q) < 1e-9:
            raise DatasetError(f"{where}: 'lidar2ego_rotation' is a zero quaternion")
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix_np(q)
        T[:3, 3] = _matrix(fr.get("lidar2ego_translation"), (3,), f"{where}: 'lidar2ego_translation'")
        return T

    def image_paths(self, index: int) -> list[Path]:
        _, fr = self.frames[index]
        return [resolve_path(self.data_root, str(fr["cams"][name]["data_path"])) for name in self.cameras]

    def _read_image(self, path: Path, index: int, name: str) -> torch.Tensor:
        from PIL import Image, UnidentifiedImageError

        if not path.is_file():
            raise DatasetError(f"{path}: image file not found ({self._where(index)}, camera {name})")
        try:
            with Image.open(path) as im:
                arr = np.asarray(im.convert("RGB"))
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
            raise DatasetError(f"{path}: cannot read image ({one_line(e)})") from None
        return torch.from_numpy(arr.copy()).permute(2, 0, 1).float().div_(255.0)

    def ground_truth(self, index: int):
        """The ground truth of frame ``index`` as an :class:`quadtk.io.OccupancyGrid` (no images read)."""
        return self._read_occ(index)

    def _read_occ(self, index: int):
        path = self.occ_path(index)
        if not path.is_file():
            raise DatasetError(f"{path}: ground-truth file not found ({self._where(index)})")
        fmt = self.occ_format
        grid = self.grid if fmt != "occ3d" else None
        try:
            if fmt == "surroundocc" or (fmt == "auto" and path.suffix.lower() == ".npy"):
                occ = load_grid(path, format="surroundocc", grid=grid, allow_empty=True)
            else:
                occ = load_grid(path, format="occ3d" if fmt == "occ3d" else "auto", mask=self.mask,
                                allow_empty=True)
        except GridFormatError as e:
            raise DatasetError(str(e)) from None  # already one line naming the file
        return occ

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frames")
        index = index % len(self)
        scene, fr = self.frames[index]
        mats = self.camera_matrices(index)
        paths = self.image_paths(index)
        images = [self._read_image(p, index, n) for p, n in zip(paths, self.cameras)]
        if self.transform is not None:
            imgs, K, L, A = self.transform(images, mats["intrinsics"], mats["lidar2img"])
        else:
            if len({tuple(im.shape) for im in images}) > 1:
                raise DatasetError(f"{self._where(index)}: camera images have different sizes; use a transform with a size")
            imgs = torch.stack(images)
            K, L = torch.from_numpy(mats["intrinsics"]), torch.from_numpy(mats["lidar2img"])
            A = torch.eye(3, dtype=torch.float64).expand(len(images), 3, 3).clone()
        labels = mask = None
        if self.load_occ:
            occ = self._read_occ(index)
            labels = torch.from_numpy(occ.labels.astype(np.int64))
            mask = None if occ.mask is None else torch.from_numpy(occ.mask)
        return {
            "images": imgs.float(),
            "lidar2img": L.float(),
            "intrinsics": K.float(),
            "extrinsics": torch.from_numpy(mats["extrinsics"]).float(),
            "img_aug": A.float(),
            "frame": self.frame,
            "labels": labels,
            "mask": mask,
            "token": str(fr["token"]),
            "scene": scene,
            "index": index,
            "image_paths": [str(p) for p in paths],
        }


def collate_occupancy(batch: list[dict]) -> dict:
    """Stack samples of :class:`OccupancyDataset` into a batch.

    Tensors gain a leading batch dimension; ``mask`` is None if every sample's is, otherwise
    missing masks become all-True; ``labels`` None if every sample's is; strings, ints and path
    lists become lists.
    """
    if not batch:
        raise ValueError("empty batch")
    out: dict = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        if key == "mask":
            if all(v is None for v in vals):
                out[key] = None
            else:
                shape = next(v for v in vals if v is not None).shape
                out[key] = torch.stack([torch.ones(shape, dtype=torch.bool) if v is None else v for v in vals])
        elif all(isinstance(v, torch.Tensor) for v in vals):
            out[key] = torch.stack(vals)
        elif all(v is None for v in vals):
            out[key] = None
        else:
            out[key] = vals
    return out


__all__ = ["OCC_FORMATS", "OccupancyDataset", "collate_occupancy"]
