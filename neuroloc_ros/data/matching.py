"""Ground truth at image times: interpolation between the samples on either side, within a maximum gap."""

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from msg_adapters.pose import interpolate_poses


@dataclass(frozen=True)
class PoseMatch:
    """Which images got a ground-truth pose, and the poses of those that did."""

    matched: NDArray[np.bool_]
    """(N,) one flag per image stamp."""
    positions: NDArray[np.float64]
    """(M, 3) for the M matched images, in image order."""
    orientations: NDArray[np.float64]
    """(M, 4) w first."""


def match_poses(
    image_stamps_ns: ArrayLike,
    gt_stamps_ns: ArrayLike,
    gt_positions: ArrayLike,
    gt_orientations_wxyz: ArrayLike,
    max_gap_ns: int,
) -> PoseMatch:
    """Interpolate ground truth at image stamps; the samples may be unsorted and repeat stamps.

    Ground truth is sorted by stamp (stably) and, of samples sharing a stamp, the first is
    kept. An image matches when a sample carries its exact stamp, or when the nearest samples
    before and after it are both at most `max_gap_ns` away; nothing is extrapolated.
    """
    image_stamps = np.asarray(image_stamps_ns, dtype=np.int64)
    gt_stamps = np.asarray(gt_stamps_ns, dtype=np.int64)
    if len(gt_stamps) == 0:
        return PoseMatch(np.zeros(len(image_stamps), dtype=bool), np.zeros((0, 3)), np.zeros((0, 4)))
    order = np.argsort(gt_stamps, kind="stable")
    stamps, first = np.unique(gt_stamps[order], return_index=True)
    keep = order[first]
    positions = np.asarray(gt_positions, dtype=np.float64)[keep]
    orientations = np.asarray(gt_orientations_wxyz, dtype=np.float64)[keep]

    after = np.searchsorted(stamps, image_stamps, side="left")
    inside = after < len(stamps)
    exact = inside & (stamps[np.minimum(after, len(stamps) - 1)] == image_stamps)
    has_before, has_after = after > 0, inside
    gap_before = image_stamps - stamps[np.maximum(after - 1, 0)]
    gap_after = stamps[np.minimum(after, len(stamps) - 1)] - image_stamps
    bracketed = has_before & has_after & (gap_before <= max_gap_ns) & (gap_after <= max_gap_ns)
    matched = exact | bracketed
    # Integer offsets from the first sample keep nanosecond precision in float64.
    origin = stamps[0]
    pos, quat = interpolate_poses(image_stamps[matched] - origin, stamps - origin, positions, orientations)
    return PoseMatch(matched, pos, quat)
