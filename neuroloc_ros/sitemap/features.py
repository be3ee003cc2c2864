"""Local features (extract stage): keypoints and descriptors of one image, behind one small interface.

Two OpenCV extractors: ORB (binary, matched by Hamming) and SIFT (float descriptors stored as
uint8, matched by L2; patent-free since 2020, in opencv-python-headless). ORB is the default: on the
demo scene's training tail it refines more frames than SIFT at an eighth of its cost
(docs/deviations/refinement.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.modelfile.site_map import DESCRIPTOR_BYTES

__all__ = [
    "AUTO",
    "EXTRACTORS",
    "NORMS",
    "WORKING_LONG_SIDE",
    "Extractor",
    "LocalFeatures",
    "extract_features",
    "make_extractor",
    "to_grey",
]

EXTRACTORS = tuple(DESCRIPTOR_BYTES)
AUTO = "auto"
"""`map build --feature auto`: each of EXTRACTORS measured on the site's calibration frames (build.py)."""
NORMS = {"orb": cv2.NORM_HAMMING, "sift": cv2.NORM_L2}
"""The cv2 norm each feature's descriptors are matched by."""
WORKING_LONG_SIDE = 1024
"""Features are extracted at most at this long side (a larger image is resized first, keypoints
scaled back to its pixels): a 2448 x 2048 capture costs what a 1024 x 857 one does, in build and
refinement alike."""


@dataclass(frozen=True)
class LocalFeatures:
    """Keypoints (N, 2) float32 pixel coordinates (x right, y down) and descriptors (N, D) uint8."""

    keypoints_N2: NDArray[np.float32]
    descriptors_ND: NDArray[np.uint8]

    def __len__(self) -> int:
        return int(self.keypoints_N2.shape[0])


class Extractor(Protocol):
    """Keypoints and descriptors of a grey uint8 image; `norm` is the cv2 norm its descriptors match by."""

    name: str
    norm: int

    def extract(self, grey: NDArray[np.uint8]) -> LocalFeatures:
        """The image's features."""
        ...


def to_grey(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """An RGB (H, W, 3) or grey (H, W) uint8 image as grey."""
    if rgb.ndim == 2:
        return rgb
    return np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), dtype=np.uint8)


def _features(keypoints: tuple[cv2.KeyPoint, ...], descriptors: NDArray | None, dim: int) -> LocalFeatures:
    if descriptors is None or not keypoints:
        return LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, dim), np.uint8))
    points = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
    values = np.clip(np.rint(descriptors), 0, 255) if descriptors.dtype != np.uint8 else descriptors
    return LocalFeatures(points, np.ascontiguousarray(values, dtype=np.uint8))


class SiftExtractor:
    """OpenCV SIFT, the `max_features` strongest keypoints."""

    name = "sift"
    norm = cv2.NORM_L2

    def __init__(self, max_features: int) -> None:
        self._sift = cv2.SIFT_create(nfeatures=max_features)

    def extract(self, grey: NDArray[np.uint8]) -> LocalFeatures:
        """SIFT keypoints and their 128-byte descriptors."""
        keypoints, descriptors = self._sift.detectAndCompute(grey, None)
        return _features(keypoints, descriptors, DESCRIPTOR_BYTES["sift"])


class OrbExtractor:
    """OpenCV ORB, the `max_features` strongest keypoints of an 8-level pyramid."""

    name = "orb"
    norm = cv2.NORM_HAMMING

    def __init__(self, max_features: int) -> None:
        self._orb = cv2.ORB_create(nfeatures=max_features, fastThreshold=10)

    def extract(self, grey: NDArray[np.uint8]) -> LocalFeatures:
        """ORB keypoints and their 32-byte binary descriptors."""
        keypoints, descriptors = self._orb.detectAndCompute(grey, None)
        return _features(keypoints, descriptors, DESCRIPTOR_BYTES["orb"])


MIN_FEATURE_SIDE = 32
"""The smallest image side local features are looked for on (ORB's patch is 31 pixels)."""


def extract_features(extractor: Extractor, rgb: NDArray[np.uint8]) -> LocalFeatures:
    """The features of an RGB or grey image at the working resolution, keypoints in its own pixels.

    An image under MIN_FEATURE_SIDE pixels on a side has none (OpenCV's pyramids cannot be built).
    """
    grey = to_grey(rgb)
    if min(grey.shape[:2]) < MIN_FEATURE_SIDE:
        return LocalFeatures(
            np.zeros((0, 2), np.float32), np.zeros((0, DESCRIPTOR_BYTES[extractor.name]), np.uint8)
        )
    side = max(grey.shape[:2])
    if side <= WORKING_LONG_SIDE:
        return extractor.extract(grey)
    factor = WORKING_LONG_SIDE / side
    size = (max(1, round(grey.shape[1] * factor)), max(1, round(grey.shape[0] * factor)))
    small = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    found = extractor.extract(small)
    scale = np.array([grey.shape[1] / size[0], grey.shape[0] / size[1]], dtype=np.float32)
    return LocalFeatures((found.keypoints_N2 + 0.5) * scale - 0.5, found.descriptors_ND)


def make_extractor(name: str, max_features: int) -> Extractor:
    """The extractor called `name` (one of EXTRACTORS); ValueError naming the allowed ones."""
    if name == "sift":
        return SiftExtractor(max_features)
    if name == "orb":
        return OrbExtractor(max_features)
    raise ValueError(f"unknown local feature {name!r} (choose from {', '.join(EXTRACTORS)})")
