"""`llff` format: a forward-facing capture in the LLFF layout of the NeRF papers (COLMAP poses).

`ROOT/poses_bounds.npy` is a float (N, 17) array, one row per image of `ROOT/images/` in the
sorted order of the file names (`downscale` N reads `ROOT/images_N/` instead, as LLFF's loader
does). Columns 0-14 are a 3x5 matrix in row-major order: its first three columns are the
camera-to-world rotation in LLFF's camera axes [down, right, back], the fourth the camera centre,
the fifth (height, width, focal) of the full-resolution images; columns 15-16 are the near and
far depth bounds. The OpenCV/ROS optical axes [right, down, forward] are the columns
[c1, c0, -c2]. K is the focal length scaled to the images' own size (which must be a uniform
downscale of the declared one), principal point at the image centre, no distortion. Positions are
in COLMAP's units (no metric scale). Every `holdout`-th image (0, N, 2N, ... in sorted order; the
NeRF convention) is the test split; timestamps are the sorted index at a nominal 30 Hz.
"""

import pickle
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.data.base import (
    NOMINAL_FRAME_NS,
    PoseDataset,
    check_split_options,
    image_scale,
    image_size,
    make_frame,
    rotation_to_quat,
)
from neuroloc_ros.errors import NeuroLocError

__all__ = ["DEFAULT_HOLDOUT", "IMAGE_SUFFIXES", "LLFF_TO_OPTICAL", "load", "read_poses_bounds"]

DEFAULT_HOLDOUT = 8
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
LLFF_TO_OPTICAL = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Right-multiplying a camera-to-world rotation with LLFF camera axes gives optical axes."""
COLUMNS = 17
UNITS = "sfm (COLMAP's own scale, not metres)"


def read_poses_bounds(path: Path) -> NDArray[np.float64]:
    """poses_bounds.npy as a finite float64 (N, 17) array, else one line naming the file."""
    if not path.is_file():
        raise NeuroLocError(f"{path}: file not found")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, pickle.UnpicklingError) as exc:
        problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise NeuroLocError(f"{path}: not a numpy array file ({problem})") from None
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "fiu":
        raise NeuroLocError(f"{path}: not one numeric array")
    if array.ndim != 2 or array.shape[1] != COLUMNS:
        raise NeuroLocError(f"{path}: shape {array.shape}, expected (N, {COLUMNS})")
    values = array.astype(np.float64)
    if not np.all(np.isfinite(values)):
        row = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
        raise NeuroLocError(f"{path}: row {row} is not finite")
    return values


def _image_files(root: Path, downscale: int) -> list[Path]:
    """The capture's images in sorted file-name order, from images/ (or images_N/)."""
    folder = root / ("images" if downscale == 1 else f"images_{downscale}")
    if not folder.is_dir():
        others = sorted(p.name for p in root.glob("images_*") if p.is_dir())
        hint = f" (this capture has {', '.join(others)}: pass --downscale N)" if others else ""
        raise NeuroLocError(f"{folder}: folder not found{hint}")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise NeuroLocError(f"{folder}: no {', '.join(IMAGE_SUFFIXES)} images")
    return files


def _scale(path: Path, hwf_N3: NDArray[np.float64], size: tuple[int, int]) -> tuple[float, float]:
    """(sx, sy) from the rows' full-resolution (height, width, focal) to the images' (width, height)."""
    if not np.all(hwf_N3 > 0):
        row = int(np.flatnonzero(~np.all(hwf_N3 > 0, axis=1))[0])
        raise NeuroLocError(f"{path}: row {row} height, width, focal {hwf_N3[row].tolist()} must be > 0")
    declared = sorted({(round(w), round(h)) for h, w, _ in hwf_N3})
    if len(declared) > 1:
        sizes = ", ".join(f"{w}x{h}" for w, h in declared)
        raise NeuroLocError(f"{path}: the rows declare {len(declared)} image sizes ({sizes}), not one")
    return image_scale(declared[0], size, str(path))


def load(root: Path, split: str, *, holdout: int = DEFAULT_HOLDOUT, downscale: int = 1) -> PoseDataset:
    """Frames of `root/poses_bounds.npy` and `root/images/` (`images_N/` with `downscale` N)."""
    path = root / "poses_bounds.npy"
    check_split_options(path, holdout, downscale)
    rows = read_poses_bounds(path)
    images = _image_files(root, downscale)
    if len(rows) != len(images):
        raise NeuroLocError(
            f"{path}: {len(rows)} rows of poses but {len(images)} images in {images[0].parent.name}/"
        )
    size = image_size(images[0])  # LLFF's images share one size: this is the one image read
    hwf_N3 = rows[:, [4, 9, 14]]
    sx, sy = _scale(path, hwf_N3, size)
    frames = []
    for index, (row, image) in enumerate(zip(rows, images, strict=True)):
        if (index % holdout == 0) != (split == "test"):
            continue
        matrix = row[:15].reshape(3, 5)
        focal = hwf_N3[index, 2]
        k = np.array([[focal * sx, 0.0, size[0] / 2], [0.0, focal * sy, size[1] / 2], [0.0, 0.0, 1.0]])
        frames.append(
            make_frame(
                matrix[:, 3],
                rotation_to_quat(matrix[:, :3] @ LLFF_TO_OPTICAL, f"{path}: row {index} ({image.name})"),
                root.resolve().name,
                index * NOMINAL_FRAME_NS,
                image,
                intrinsics=k,
            )
        )
    return PoseDataset(name="llff", root=root, split=split, frames=frames, info={"units": UNITS})
