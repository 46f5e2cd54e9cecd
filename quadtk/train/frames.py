"""Frames for training and validation, in a resumable order with reproducible augmentation.

- :func:`resolve_splits` finds the train / val info pickles, generating the synthetic dataset
  (:func:`quadtk.data.generate_dataset`) when no data is named; :func:`shift_split` the synthetic
  layout-shift split (frames of the ``boulevard`` layout, which the training split never has).
- :class:`FrameOrder` is the order frames are drawn in: epoch ``e`` is a permutation of the
  frames seeded by ``(seed, e)``; optimizer step ``s`` of an epoch takes the next
  ``batch x accumulate x world`` positions, each rank its own slice. The order depends only on
  the seed, so a run resumed at (epoch, position) draws exactly the frames it would have drawn.
- :class:`SeededAugment` applies the training transform with generators seeded by
  ``(seed, epoch, frame)`` — the same crop, flip and jitter whatever process or DataLoader
  worker reads the frame, and after a resume.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch
from torch.utils.data import Dataset

from ..data import ImageAugConfig, MultiViewTransform, OccupancyDataset, SynthConfig, generate_dataset, layout
from ..data.transforms import IMAGENET
from .config import DataConfig


def _seed(*parts: int) -> int:
    digest = hashlib.blake2b(",".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def resolve_splits(cfg: DataConfig, grid=None, log=print) -> tuple[Path, Path]:
    """``(train infos, val infos)``; generates (or reuses) the synthetic dataset when
    ``cfg.train`` is None. A folder as ``cfg.train`` means its ``synth_infos_train.pkl``."""
    if cfg.train is None:
        root = Path(cfg.synth_root)
        return (_synthetic_split(root, "train", cfg.synth_train, 0, grid, log),
                _synthetic_split(root, "val", cfg.synth_val, 1, grid, log))
    train = Path(cfg.train)
    if train.is_dir():
        train = train / "synth_infos_train.pkl"
    val = Path(cfg.val) if cfg.val else train.with_name(train.name.replace("train", "val"))
    for p, what in ((train, "training"), (val, "validation")):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: {what} info file not found")
    return train, val


SHIFT_LAYOUT, SHIFT_SEED = "boulevard", 2


def shift_split(cfg: DataConfig, grid=None, log=print) -> Path:
    """The info pickle of the synthetic layout-shift split: ``cfg.synth_shift`` frames (seed 2) of
    the ``boulevard`` layout (:data:`quadtk.data.LAYOUTS`) under ``cfg.synth_root``, generated on
    first use. Only for runs on the synthetic dataset (``cfg.train`` is None)."""
    if cfg.train is not None:
        raise ValueError("the layout-shift split is synthetic: it exists for runs on the synthetic dataset only "
                         "(this run trains on " + str(cfg.train) + ")")
    return _synthetic_split(Path(cfg.synth_root), "shift", cfg.synth_shift, SHIFT_SEED, grid, log,
                            "layout-shift", scene=layout(SHIFT_LAYOUT))


def _synthetic_split(root: Path, split: str, frames: int, seed: int, grid, log, what: str | None = None, **settings) -> Path:
    """``root``'s info pickle of a synthetic split, generated (or resumed) unless it is complete;
    ``settings``: more :class:`~quadtk.data.SynthConfig` fields (the scene layout)."""
    synth = SynthConfig(scenes=frames, seed=seed, split=split, **({"grid": grid} if grid is not None else {}), **settings)
    report = generate_dataset(root, synth, progress=None)
    if report.rendered:
        log(f"synthetic {what or split} split: {report.rendered} frames generated in {root} ({report.seconds:.0f} s)")
    return root / f"synth_infos_{split}.pkl"


def open_dataset(infos: Path, cfg: DataConfig, image_size) -> OccupancyDataset:
    """The frames of ``infos`` (where ``cfg`` says their images and ground truth are) with the eval
    transform: resize / crop to ``image_size``, ImageNet normalisation."""
    transform = MultiViewTransform(ImageAugConfig(size=tuple(image_size), normalize=IMAGENET))
    return OccupancyDataset(infos, cfg.data_root, occ_root=cfg.occ_root, occ_format=cfg.occ_format, transform=transform)


class SeededAugment(Dataset):
    """Training frames of ``base`` (from :func:`open_dataset`) under the training augmentation,
    which replaces ``base``'s transform for every frame it reads.

    Indexed by ``(epoch, frame)`` keys (what :class:`FrameOrder` yields); the transform's
    generators are seeded by ``(seed, epoch, frame)``.
    """

    def __init__(self, base: OccupancyDataset, image_size, seed: int, augment: bool = True):
        self.base, self.seed, self.augment = base, seed, augment
        size = tuple(image_size)
        self.config = ImageAugConfig.train(size) if augment else ImageAugConfig(size=size)
        self.config = ImageAugConfig(**{**self.config.__dict__, "normalize": IMAGENET})

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key):
        epoch, index = key
        s = _seed(self.seed, epoch, index)
        self.base.transform = MultiViewTransform(self.config, train=self.augment, generator=torch.Generator().manual_seed(s))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(s)  # ColorJitter draws from the global generator
            return self.base[index]


class FrameOrder:
    """Resumable order of training frames (module docstring).

    Args:
        frames: dataset size; seed: the run's seed; per_step: frames per optimizer step over all
        ranks (``batch x accumulate x world``); rank / world: this process's slice.
    """

    def __init__(self, frames: int, seed: int, per_step: int, rank: int = 0, world: int = 1):
        if frames < per_step:
            raise ValueError(f"{frames} training frames are fewer than one step needs ({per_step}: "
                             "batch x accumulate x processes)")
        self.frames, self.seed, self.per_step, self.rank, self.world = frames, seed, per_step, rank, world

    @property
    def steps_per_epoch(self) -> int:
        return self.frames // self.per_step

    def permutation(self, epoch: int) -> torch.Tensor:
        return torch.randperm(self.frames, generator=torch.Generator().manual_seed(_seed(self.seed, epoch)))

    def step_keys(self, epoch: int, step_in_epoch: int) -> list[tuple[int, int]]:
        """This rank's ``(epoch, frame)`` keys for one optimizer step, in micro-batch order."""
        perm = self.permutation(epoch)
        start = step_in_epoch * self.per_step
        share = self.per_step // self.world
        mine = perm[start + self.rank * share : start + (self.rank + 1) * share]
        return [(epoch, int(i)) for i in mine]

    def micro_batches(self, epoch: int, step_in_epoch: int, steps: int, batch_size: int):
        """This rank's micro-batches (lists of keys) for ``steps`` optimizer steps from a position:
        a ``batch_sampler`` for a DataLoader, so workers can load ahead in the same order."""
        for _ in range(steps):
            keys = self.step_keys(epoch, step_in_epoch)
            for i in range(0, len(keys), batch_size):
                yield keys[i : i + batch_size]
            epoch, step_in_epoch = self.advance(epoch, step_in_epoch)

    def advance(self, epoch: int, step_in_epoch: int) -> tuple[int, int]:
        """The position after one more step."""
        step_in_epoch += 1
        if step_in_epoch >= self.steps_per_epoch:
            return epoch + 1, 0
        return epoch, step_in_epoch
