"""A torch Dataset over a PoseDataset: uint8 image crops and normalised pose and grid targets.

Targets, per frame: position (p - mean) / std with the training PoseStats, rotation = the model's
rotation target of the w-first orientation (neuroloc_ros.model.rotation), grid = the center of the
frame's grid cell, normalised like the position.

Images are resized once so that their short side is the crop size. With `cache`, every image is
decoded and resized up front (threads, a progress bar) and kept in memory when the whole set fits
in `cache_limit_mb`; the loader then only crops, which costs far less than a training step.
Training frames get random crops (`train_crop: random`) or the centre crop the exported model
takes (`train_crop: center`). Random crops are drawn from a generator seeded by (seed, epoch,
frame), so they do not depend on the order or the process that loads a frame: runs and resumed
runs see the same crops.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset
from tqdm import tqdm

from neuroloc_ros.checkpoint import PoseStats
from neuroloc_ros.data import PoseDataset
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.model.rotation import rotation_target
from neuroloc_ros.training.transforms import center_crop, random_crop, resize_short_edge

MIN_STD_M = 0.01
"""Floor of the position deviation per axis, so a flat trajectory still normalises."""


def pose_stats(positions: np.ndarray, scale: str = "axis") -> PoseStats:
    """Mean and standard deviation (floored at 1 cm) of training positions (N, 3).

    `axis` (AtLoc's): each axis by its own deviation. `isotropic`: every axis by the RMS of the
    three, so the L1 loss weighs a metre alike on every axis and a flat axis (height, for a ground
    robot) is not magnified (docs/deviations/position-scale.md).
    """
    std = positions.std(axis=0)
    if scale == "isotropic":
        std = np.full(3, np.sqrt(np.mean(std**2)))
    std = np.maximum(std, MIN_STD_M)
    return PoseStats(tuple(positions.mean(axis=0).tolist()), tuple(std.tolist()))


def pose_targets(
    positions: np.ndarray, orientations: np.ndarray, stats: PoseStats, grid: GridSpec, rotation: str
) -> dict[str, Tensor]:
    """Normalised float32 targets {"position" (N, 3), "rotation" (N, 3 or 6), "grid" (N, 3)}."""
    mean, std = np.asarray(stats.mean), np.asarray(stats.std)
    centers = grid.center(grid.index(positions))
    return {
        "position": torch.from_numpy((positions - mean) / std).float(),
        "rotation": rotation_target(torch.from_numpy(orientations), rotation).float(),
        "grid": torch.from_numpy((centers - mean) / std).float(),
    }


class PoseImages(Dataset):
    """Frames `indices` of `dataset` as (uint8 3 x S x S image, targets) for training or validation."""

    def __init__(
        self,
        dataset: PoseDataset,
        indices: Sequence[int],
        stats: PoseStats,
        grid: GridSpec,
        size: int,
        *,
        rotation: str,
        train: bool,
        random_crops: bool = True,
        seed: int = 0,
        cache: bool = True,
        cache_limit_mb: int = 4096,
        progress: bool = True,
    ) -> None:
        self.dataset = dataset
        self.indices = list(indices)
        self.size = size
        self.train = train
        self.random_crops = train and random_crops
        self.seed = seed
        self.epoch = 0
        self.targets = pose_targets(
            dataset.positions()[self.indices], dataset.orientations()[self.indices], stats, grid, rotation
        )
        self.images: list[Tensor] | None = None
        if cache:
            self._fill_cache(cache_limit_mb, progress)

    def _load(self, i: int) -> Tensor:
        return resize_short_edge(self.dataset.load_image(self.indices[i]), self.size)

    def _fill_cache(self, limit_mb: int, progress: bool) -> None:
        first = self._load(0)
        if first.numel() * len(self) > limit_mb * 2**20:
            return
        workers = min(4, os.cpu_count() or 1)
        with ThreadPoolExecutor(workers) as pool:
            rest = pool.map(self._load, range(1, len(self)))
            bar = tqdm(
                rest,
                total=len(self) - 1,
                desc=f"caching {self.dataset.split} images",
                unit="img",
                file=sys.stderr,
                disable=not progress,
                leave=False,
            )
            self.images = [first, *bar]

    @property
    def cached(self) -> bool:
        """Whether every image is held in memory."""
        return self.images is not None

    def set_epoch(self, epoch: int) -> None:
        """Select the crops of `epoch` (call before creating the epoch's loader iterator)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> tuple[Tensor, dict[str, Tensor]]:
        image = self.images[i] if self.images is not None else self._load(i)
        if self.random_crops:
            rng = np.random.default_rng((self.seed, self.epoch, self.indices[i]))
            image = random_crop(image, self.size, rng)
        else:
            image = center_crop(image, self.size)
        return image.contiguous(), {k: v[i] for k, v in self.targets.items()}
