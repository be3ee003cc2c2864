"""Writing a rendered sequence in the 7-Scenes layout: colour PNGs, 4x4 pose files, split files."""

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

PNG_COMPRESSION = 3  # fixed, so that the same image always gives the same bytes


def sequence_dir(root: Path, number: int) -> Path:
    """The directory of sequence `number` (1-based): seq-01, seq-02, ..."""
    return root / f"seq-{number:02d}"


def pose_matrix(rotation: NDArray, position: NDArray) -> NDArray:
    """The 4x4 camera-to-world matrix of a rotation (3, 3) and position (3,)."""
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = position
    return matrix


def write_frame(
    directory: Path, index: int, rgb: NDArray[np.uint8], rotation: NDArray, position: NDArray
) -> None:
    """frame-XXXXXX.color.png and frame-XXXXXX.pose.txt (tab-separated rows, as 7-Scenes writes them)."""
    stem = directory / f"frame-{index:06d}"
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    cv2.imwrite(f"{stem}.color.png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    rows = ("\t".join(f"{v:.9e}" for v in row) for row in pose_matrix(rotation, position))
    Path(f"{stem}.pose.txt").write_text("\n".join(rows) + "\n")


def write_splits(root: Path, train: list[int], test: list[int]) -> None:
    """TrainSplit.txt and TestSplit.txt with one `sequenceN` line per sequence."""
    for name, numbers in (("TrainSplit.txt", train), ("TestSplit.txt", test)):
        (root / name).write_text("".join(f"sequence{n}\n" for n in numbers))
