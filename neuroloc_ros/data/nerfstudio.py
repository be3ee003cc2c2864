"""`nerfstudio` format: a `transforms.json` capture (nerfstudio / instant-ngp, COLMAP poses).

Each frame's `transform_matrix` is camera-to-world with OpenGL camera axes (x right, y up,
z backward); multiplying its rotation by diag(1, -1, -1) gives the OpenCV/ROS optical frame
(x right, y down, z forward). `file_path` is relative to the JSON file and must stay inside its
folder (an absolute path or one climbing out with `..` is refused). Intrinsics `fl_x`,
`fl_y`, `cx`, `cy` (or instant-ngp's `camera_angle_x`) are read per frame, falling back to the
file's global values. Captures have no split: frames sorted by `file_path`, every `holdout`-th
(0, N, 2N, ...) is the test split. Timestamps are the sorted index at a nominal 30 Hz.

Public captures often ship a subset of the images their JSON lists: frames whose image file is
absent are skipped with one warning that counts them (the split is made over all listed frames,
so the test frames do not shift); `strict` makes an absent image an error. A capture with none of
its images (poses only, before the download) lists every frame, so `data info` still works.
"""

import json
import logging
import math
import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.data.base import NOMINAL_FRAME_NS, Frame, PoseDataset, make_frame, rotation_to_quat
from neuroloc_ros.errors import NeuroLocError

OPENGL_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])
"""Right-multiplying a camera-to-world rotation with OpenGL camera axes gives optical axes."""
DEFAULT_HOLDOUT = 8
log = logging.getLogger(__name__)


def opengl_to_optical(matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    """A 4x4 camera-to-world transform with OpenGL camera axes, re-expressed with optical axes."""
    out = np.array(matrix, dtype=np.float64)
    out[:3, :3] = out[:3, :3] @ OPENGL_TO_OPTICAL
    return out


def _number(name: str, value: object, where: str) -> float:
    """A finite number > 0 from the JSON, else one line naming the key."""
    try:
        number = float(value)  # type: ignore[arg-type]  # checked right here
    except (TypeError, ValueError, OverflowError):
        raise NeuroLocError(f"{where}: {name} {value!r} is not a number") from None
    if not (math.isfinite(number) and number > 0.0):
        raise NeuroLocError(f"{where}: {name} {value!r} must be a finite number > 0")
    return number


def _intrinsics(entry: dict, defaults: dict, where: str) -> NDArray[np.float64] | None:
    def get(key: str) -> object:
        return entry.get(key, defaults.get(key))

    def number(key: str) -> float | None:
        value = get(key)
        return None if value is None else _number(key, value, where)

    width, height = number("w"), number("h")
    fx, fy = number("fl_x"), number("fl_y")
    angle = number("camera_angle_x")
    if fx is None and angle is not None and width is not None:
        if angle >= math.pi:
            raise NeuroLocError(f"{where}: camera_angle_x {angle} is not below pi (180 degrees)")
        fx = 0.5 * width / math.tan(0.5 * angle)
    if fx is None:
        return None
    fy = fx if fy is None else fy
    cx = number("cx") if get("cx") is not None else (width / 2 if width is not None else None)
    cy = number("cy") if get("cy") is not None else (height / 2 if height is not None else None)
    if cx is None or cy is None:
        return None
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _inside(json_file: Path, number: int, file_path: str) -> str:
    """`file_path` when it names a file under the capture's folder, else one line saying it does not."""
    parts = Path(os.path.normpath(file_path)).parts
    if Path(file_path).is_absolute() or not parts or parts[0] == "..":
        raise NeuroLocError(
            f"{json_file}: frame {number} file_path {file_path!r} lies outside the capture's folder"
        )
    return file_path


def _image_path(base: Path, file_path: str) -> Path:
    path = base / file_path
    if path.suffix == "" and not path.exists():
        for suffix in (".png", ".jpg"):
            if path.with_suffix(suffix).exists():
                return path.with_suffix(suffix)
    return path


def load(root: Path, split: str, *, holdout: int = DEFAULT_HOLDOUT, strict: bool = False) -> PoseDataset:
    """Frames of `root/transforms.json` (or `root` itself when it is the JSON file)."""
    json_file = root if root.suffix == ".json" else root / "transforms.json"
    if holdout < 2:
        raise NeuroLocError(f"{json_file}: --holdout must be at least 2, got {holdout}")
    if not json_file.is_file():
        raise NeuroLocError(f"{json_file}: file not found")
    try:
        content = json.loads(json_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NeuroLocError(f"{json_file}: not valid JSON ({exc})") from exc
    except RecursionError:
        raise NeuroLocError(f"{json_file}: not a transforms.json (nested too deeply to read)") from None
    entries = content.get("frames") if isinstance(content, dict) else None
    if not isinstance(entries, list):
        raise NeuroLocError(f"{json_file}: no 'frames' list")
    parsed = []
    for number, entry in enumerate(entries):
        try:
            matrix = np.array(entry["transform_matrix"], dtype=np.float64)
            file_path = str(entry["file_path"])
        except (KeyError, TypeError, ValueError) as exc:
            problem = "lacks file_path or a numeric transform_matrix"
            raise NeuroLocError(f"{json_file}: frame {number} {problem}") from exc
        if matrix.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(matrix)):
            raise NeuroLocError(f"{json_file}: frame {number} ({file_path}) has no finite 4x4 transform")
        file_path = _inside(json_file, number, file_path)
        parsed.append((file_path, matrix, _intrinsics(entry, content, f"{json_file}: frame {number}")))
    parsed.sort(key=lambda item: item[0])
    listed = [
        (index, *item) for index, item in enumerate(parsed) if (index % holdout == 0) == (split == "test")
    ]
    images = [_image_path(json_file.parent, file_path) for _, file_path, _, _ in listed]
    present = [image.is_file() for image in images]
    absent = [item[1] for item, here in zip(listed, present, strict=True) if not here]
    if absent and strict:
        raise NeuroLocError(
            f"{json_file}: {len(absent)} {split} frames have no image file (first: {absent[0]})"
        )
    if absent and any(present):
        log.warning(
            "%s: skipped %d of %d %s frames whose image file is absent (first: %s); --strict refuses them",
            json_file,
            len(absent),
            len(listed),
            split,
            absent[0],
        )
    keep_all = not any(present)  # poses only (images not downloaded yet): list every frame
    sequence = json_file.parent.name
    frames: list[Frame] = []
    for (index, file_path, matrix, intrinsics), image, here in zip(listed, images, present, strict=True):
        if not (here or keep_all):
            continue
        optical = opengl_to_optical(matrix)
        frames.append(
            make_frame(
                optical[:3, 3],
                rotation_to_quat(optical[:3, :3], f"{json_file}: frame {file_path}"),
                sequence,
                index * NOMINAL_FRAME_NS,
                image,
                intrinsics=intrinsics,
            )
        )
    return PoseDataset(name="nerfstudio", root=root, split=split, frames=frames)
