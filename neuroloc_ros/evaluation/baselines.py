"""Two reference baselines every learned localizer should beat.

- mean pose: every frame gets the mean training position and the mean training orientation
  (the principal eigenvector of sum q q^T, the rotation average that ignores the sign of q);
- retrieval: every frame gets the training pose of the nearest training image, by Euclidean
  distance between 32 x 24 grey thumbnails, each normalised to zero mean and unit norm.
"""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from msg_adapters.pose import canonical
from neuroloc_ros.data import PoseDataset
from neuroloc_ros.sitemap.thumbnails import thumbnail


def mean_orientation(orientations: np.ndarray) -> np.ndarray:
    """The average rotation (4,) of unit quaternions (N, 4), w first, w >= 0."""
    q = canonical(orientations)
    _, vectors = np.linalg.eigh(q.T @ q)
    return canonical(vectors[:, -1])


def mean_pose(positions: np.ndarray, orientations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean position (3,), mean orientation (4,)) of training poses."""
    return positions.mean(axis=0), mean_orientation(orientations)


def thumbnails(dataset: PoseDataset, progress: bool = True) -> np.ndarray:
    """Thumbnails (N, 768) of every frame of a dataset (reads each image once)."""
    frames = tqdm(
        range(len(dataset)),
        desc=f"thumbnails ({dataset.split})",
        unit="img",
        file=sys.stderr,
        disable=not progress,
        leave=False,
    )
    return np.stack([thumbnail(dataset.load_image(i)) for i in frames])


class Retrieval:
    """Nearest-neighbour pose retrieval over the thumbnails of the training images."""

    def __init__(self, train_thumbnails: np.ndarray, positions: np.ndarray, orientations: np.ndarray) -> None:
        self.thumbnails = np.asarray(train_thumbnails, dtype=np.float32)
        self.positions = positions
        self.orientations = orientations

    def nearest(self, queries: np.ndarray) -> np.ndarray:
        """Index (M,) of the closest training thumbnail to each query (M, 768)."""
        # argmin over b of |a - b|^2 = |a|^2 + |b|^2 - 2 a.b, where |a|^2 is the same for every b.
        sq = (self.thumbnails**2).sum(1)[None, :] - 2.0 * queries @ self.thumbnails.T
        return np.argmin(sq, axis=1)

    def query(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions (M, 3), orientations (M, 4)) of the nearest training frames."""
        idx = self.nearest(queries)
        return self.positions[idx], self.orientations[idx]
