"""The retrieval thumbnail: the global image descriptor of the retrieval baseline and the map's keyframes."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.modelfile.site_map import THUMBNAIL_SIZE

__all__ = ["THUMBNAIL", "thumbnail"]

THUMBNAIL = THUMBNAIL_SIZE


def thumbnail(rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
    """A 32 x 24 grey thumbnail of an RGB image, flattened, zero mean and unit norm (float32)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    if grey.size == 0:
        return np.zeros(THUMBNAIL[0] * THUMBNAIL[1], np.float32)
    small = cv2.resize(grey, THUMBNAIL, interpolation=cv2.INTER_AREA).astype(np.float32).reshape(-1)
    small -= small.mean()
    norm = float(np.linalg.norm(small))
    return small / norm if norm > 0 else small
