"""Metric scale for SfM poses: a Sim(3) of the camera centres to a metric source, or a measured distance.

`align` fits target = s R source + t (Umeyama's closed form) to every pair, then refits without the
pairs whose residual exceeds `OUTLIER_FACTOR` times the median (at most `MAX_OUTLIER_SHARE` of them
dropped), and refuses (with the residual) when the RMS residual of the kept pairs exceeds
`max_residual` times the extent of the target centres: a source that disagrees with itself (wrong
topic, unsynchronised clock, a lever arm far larger than the path) gives no scale rather than a
wrong one. `scale_from_distance` scales so that two camera centres are a measured distance apart.
"""

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.errors import NeuroLocError

__all__ = [
    "DEFAULT_MAX_RESIDUAL",
    "Alignment",
    "align",
    "extent",
    "rotation_errors_deg",
    "scale_from_distance",
    "umeyama",
]

DEFAULT_MAX_RESIDUAL = 0.02
"""The RMS residual a metric source may leave, as a share of the extent of its camera centres."""
OUTLIER_FACTOR = 5.0
MAX_OUTLIER_SHARE = 0.2
MIN_PAIRS = 3


class Alignment(NamedTuple):
    """target = scale * rotation @ source + translation, fitted on `inliers` of `pairs` centres."""

    scale: float
    rotation: NDArray[np.float64]
    translation: NDArray[np.float64]
    rmse: float
    """RMS residual of the inliers, in the target's units."""
    extent: float
    """Largest side of the target centres' bounding box."""
    pairs: int
    inliers: int

    def apply(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Source points (N, 3) in the target frame."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def matrix(self) -> NDArray[np.float64]:
        """The 3x4 [sR | t]."""
        return np.hstack([self.scale * self.rotation, self.translation[:, None]])


def extent(points: NDArray[np.float64]) -> float:
    """The largest side of the bounding box of points (N, 3)."""
    return float(np.ptp(np.asarray(points, dtype=np.float64), axis=0).max())


def umeyama(
    source: NDArray[np.float64], target: NDArray[np.float64]
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """(s, R, t) minimising sum |target - (s R source + t)|^2 (Umeyama 1991), points (N, 3)."""
    src, dst = np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    covariance = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = float((a**2).sum() / len(src))
    if variance <= 0.0:
        raise NeuroLocError("the camera centres to align are all one point")
    scale = float(np.trace(np.diag(d) @ sign) / variance)
    return scale, rotation, mu_dst - scale * rotation @ mu_src


def align(
    source: NDArray[np.float64],
    target: NDArray[np.float64],
    *,
    max_residual: float = DEFAULT_MAX_RESIDUAL,
    where: str = "the metric source",
) -> Alignment:
    """The robust Sim(3) taking `source` centres onto `target` ones, or one line with the residual."""
    src, dst = np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if len(src) < MIN_PAIRS:
        raise NeuroLocError(f"{where}: {len(src)} camera centres matched, a Sim(3) needs {MIN_PAIRS} or more")
    size = extent(dst)
    if size <= 0.0:
        raise NeuroLocError(f"{where}: the {len(dst)} metric camera centres are all one point")
    keep = np.ones(len(src), dtype=bool)
    for _ in range(3):
        scale, rotation, translation = umeyama(src[keep], dst[keep])
        residuals = np.linalg.norm(scale * src @ rotation.T + translation - dst, axis=1)
        bound = OUTLIER_FACTOR * max(float(np.median(residuals[keep])), 1e-9 * size)
        worst = np.argsort(residuals)[::-1][: int(MAX_OUTLIER_SHARE * len(src))]
        new = np.ones(len(src), dtype=bool)
        new[worst[residuals[worst] > bound]] = False
        if np.array_equal(new, keep):
            break
        keep = new
    scale, rotation, translation = umeyama(src[keep], dst[keep])
    residuals = np.linalg.norm(scale * src @ rotation.T + translation - dst, axis=1)
    rmse = float(np.sqrt(np.mean(residuals[keep] ** 2)))
    if rmse > max_residual * size:
        raise NeuroLocError(
            f"{where}: the Sim(3) alignment leaves an RMS residual of {rmse:.4g} m over {int(keep.sum())} of "
            f"{len(src)} camera centres, {rmse / size:.2%} of their {size:.4g} m extent (bound "
            f"{max_residual:.2%}): the source disagrees with the images' poses"
        )
    return Alignment(scale, rotation, translation, rmse, size, len(src), int(keep.sum()))


def scale_from_distance(
    centre_a: NDArray[np.float64], centre_b: NDArray[np.float64], metres: float, where: str
) -> float:
    """The factor that puts two SfM camera centres `metres` apart."""
    if not (np.isfinite(metres) and metres > 0):
        raise NeuroLocError(f"{where}: the measured distance must be a finite number > 0, got {metres}")
    distance = float(np.linalg.norm(np.asarray(centre_a) - np.asarray(centre_b)))
    if distance <= 1e-9:
        raise NeuroLocError(f"{where}: the two images' camera centres coincide: no scale from them")
    return metres / distance


def rotation_errors_deg(
    estimated: NDArray[np.float64],
    reference: NDArray[np.float64],
    rotation: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Angles (degrees) between camera-to-world rotations (N, 3, 3), the estimated ones first rotated."""
    r = np.eye(3) if rotation is None else rotation
    relative = np.einsum("nji,jk,nkl->nil", reference, r, estimated)
    cosine = np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.asarray(np.degrees(np.arccos(cosine)), dtype=np.float64)
