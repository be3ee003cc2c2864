"""`nerfstudio` format: a `transforms.json` capture (nerfstudio / instant-ngp, COLMAP poses).

Each frame's `transform_matrix` is camera-to-world with OpenGL camera axes (x right, y up,
z backward); multiplying its rotation by diag(1, -1, -1) gives the OpenCV/ROS optical frame
(x right, y down, z forward). `file_path` is relative to the JSON file and must stay inside its
folder (an absolute path or one climbing out with `..` is refused). Intrinsics `fl_x`,
`fl_y`, `cx`, `cy` (or instant-ngp's `camera_angle_x`) are read per frame, falling back to the
file's global values, and scaled to the images' own size when those are a uniform downscale of the
declared `w` x `h` (nerfstudio's images_2/4/8; `downscale` N reads images/x.png from images_N/x.png).
The lens is `camera_model` (absent, PINHOLE, OPENCV: k1 k2 p1 p2 k3; OPENCV_FISHEYE: k1 k2 k3 k4),
per frame or global, and must invert over the image. Captures have no split: frames sorted by
`file_path`, every `holdout`-th (0, N, 2N, ...) is the test split. Timestamps are the sorted index
at a nominal 30 Hz.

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
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import CameraInfoError, Distortion, PinholeCamera, check_distortion
from neuroloc_ros.data.base import (
    NOMINAL_FRAME_NS,
    Frame,
    PoseDataset,
    check_split_options,
    image_scale,
    image_size,
    make_frame,
    rotation_to_quat,
)
from neuroloc_ros.errors import NeuroLocError

OPENGL_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])
"""Right-multiplying a camera-to-world rotation with OpenGL camera axes gives optical axes."""
DEFAULT_HOLDOUT = 8
PERSPECTIVE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
"""Perspective camera_model values: k1 k2 p1 p2 k3 in OpenCV's model, as nerfstudio reads them."""
FISHEYE_MODEL = "OPENCV_FISHEYE"
UNITS_KEY = "neuroloc_units"
"""The key `neuroloc capture` writes: how the poses are scaled (metres, or SfM units)."""
"""The camera_model of OpenCV's fisheye (equidistant) model: k1 k2 k3 k4."""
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


def _downscaled(file_path: str, downscale: int) -> str:
    """A 1/N image's path: images/a/x.png -> images_N/a/x.png, b/x.png -> images_N/x.png."""
    if downscale == 1:
        return file_path
    parts = Path(os.path.normpath(file_path)).parts
    return str(Path(f"images_{downscale}", *(parts[1:] if parts[0] == "images" else parts[-1:])))


def _coefficient(name: str, value: object, where: str) -> float:
    """A finite distortion coefficient from the JSON (0 when absent), else one line naming the key."""
    if value is None:
        return 0.0
    try:
        number = float(value)  # type: ignore[arg-type]  # checked right here
    except (TypeError, ValueError, OverflowError):
        number = math.nan
    if not math.isfinite(number):
        raise NeuroLocError(f"{where}: {name} {value!r} is not a finite number")
    return number


def _distortion(entry: dict, defaults: dict, where: str) -> Distortion:
    """The frame's camera_model and coefficients (per frame, falling back to the file's global ones)."""

    def coefficients(*names: str) -> tuple[float, ...]:
        return tuple(_coefficient(name, entry.get(name, defaults.get(name)), where) for name in names)

    model = entry.get("camera_model", defaults.get("camera_model"))
    if model == FISHEYE_MODEL:
        return Distortion("fisheye", coefficients("k1", "k2", "k3", "k4"))
    if model is not None and model not in PERSPECTIVE_MODELS:
        known = ", ".join((*PERSPECTIVE_MODELS, FISHEYE_MODEL))
        raise NeuroLocError(f"{where}: camera_model {model!r} is not one this reads ({known})")
    if coefficients("k4") != (0.0,):
        raise NeuroLocError(
            f"{where}: k4 of a perspective camera is nerfstudio's r^8 term, which OpenCV's model has not"
        )
    return Distortion("opencv", coefficients("k1", "k2", "p1", "p2", "k3"))


def _declared_size(entry: dict, defaults: dict, where: str) -> tuple[int, int] | None:
    """The frame's declared image size `w` x `h`, or None when it declares none."""
    width, height = (entry.get(key, defaults.get(key)) for key in ("w", "h"))
    if width is None or height is None:
        return None
    return round(_number("w", width, where)), round(_number("h", height, where))


class _Entry(NamedTuple):
    """One frame of the JSON, as read."""

    file_path: str
    matrix: NDArray[np.float64]
    intrinsics: NDArray[np.float64] | None
    size: tuple[int, int] | None
    distortion: Distortion


def _read_json(json_file: Path) -> dict:
    if not json_file.is_file():
        raise NeuroLocError(f"{json_file}: file not found")
    try:
        content = json.loads(json_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NeuroLocError(f"{json_file}: not valid JSON ({exc})") from exc
    except RecursionError:
        raise NeuroLocError(f"{json_file}: not a transforms.json (nested too deeply to read)") from None
    if not (isinstance(content, dict) and isinstance(content.get("frames"), list)):
        raise NeuroLocError(f"{json_file}: no 'frames' list")
    return content


def _entries(json_file: Path, content: dict) -> list[_Entry]:
    """Every frame of the JSON, sorted by file_path."""
    parsed = []
    for number, entry in enumerate(content["frames"]):
        try:
            matrix = np.array(entry["transform_matrix"], dtype=np.float64)
            file_path = str(entry["file_path"])
        except (KeyError, TypeError, ValueError) as exc:
            problem = "lacks file_path or a numeric transform_matrix"
            raise NeuroLocError(f"{json_file}: frame {number} {problem}") from exc
        if matrix.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(matrix)):
            raise NeuroLocError(f"{json_file}: frame {number} ({file_path}) has no finite 4x4 transform")
        where = f"{json_file}: frame {number}"
        parsed.append(
            _Entry(
                _inside(json_file, number, file_path),
                matrix,
                _intrinsics(entry, content, where),
                _declared_size(entry, content, where),
                _distortion(entry, content, where),
            )
        )
    return sorted(parsed, key=lambda item: item.file_path)


def _scaled_intrinsics(
    json_file: Path, listed: list[_Entry], images: list[Path], present: list[bool]
) -> list[NDArray[np.float64] | None]:
    """The frames' K at their images' size: the declared K, scaled when the images are a downscale.

    The scale is that of the first present image with a K and a declared size (the one image read),
    and applies to every frame, as nerfstudio's images_N folders are one downscale of them all.
    """
    first = next(
        (
            (entry.size, image)
            for entry, image, here in zip(listed, images, present, strict=True)
            if here and entry.size is not None and entry.intrinsics is not None
        ),
        None,
    )
    sx, sy = (1.0, 1.0) if first is None else image_scale(first[0], image_size(first[1]), str(json_file))
    return [None if e.intrinsics is None else np.diag([sx, sy, 1.0]) @ e.intrinsics for e in listed]


def _check_lenses(json_file: Path, listed: list[_Entry]) -> None:
    """One line for a frame whose distortion does not invert over its declared image."""
    seen = set()
    for entry in listed:
        if entry.distortion.model == "none" or entry.intrinsics is None or entry.size is None:
            continue
        key = (entry.distortion, entry.size, tuple(entry.intrinsics.ravel()))
        if key in seen:
            continue
        seen.add(key)
        try:
            check_distortion(PinholeCamera.from_k(entry.intrinsics, *entry.size), entry.distortion)
        except CameraInfoError as exc:
            raise NeuroLocError(f"{json_file}: frame {entry.file_path}: {exc}") from None


def load(
    root: Path, split: str, *, holdout: int = DEFAULT_HOLDOUT, strict: bool = False, downscale: int = 1
) -> PoseDataset:
    """Frames of `root/transforms.json` (or `root` itself when it is the JSON file).

    `downscale` N reads the images from nerfstudio's images_N folder instead of images/.
    """
    json_file = root if root.suffix == ".json" else root / "transforms.json"
    check_split_options(json_file, holdout, downscale)
    content = _read_json(json_file)
    parsed = _entries(json_file, content)
    listed = [
        (index, entry) for index, entry in enumerate(parsed) if (index % holdout == 0) == (split == "test")
    ]
    images = [_image_path(json_file.parent, _downscaled(entry.file_path, downscale)) for _, entry in listed]
    present = [image.is_file() for image in images]
    absent = [
        image.relative_to(json_file.parent) for image, here in zip(images, present, strict=True) if not here
    ]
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
    entries = [entry for _, entry in listed]
    _check_lenses(json_file, entries)
    intrinsics = _scaled_intrinsics(json_file, entries, images, present)
    sequence = json_file.parent.name
    frames: list[Frame] = []
    for (index, entry), k, image, here in zip(listed, intrinsics, images, present, strict=True):
        if not (here or keep_all):
            continue
        optical = opengl_to_optical(entry.matrix)
        frames.append(
            make_frame(
                optical[:3, 3],
                rotation_to_quat(optical[:3, :3], f"{json_file}: frame {entry.file_path}"),
                sequence,
                index * NOMINAL_FRAME_NS,
                image,
                intrinsics=k,
                distortion=entry.distortion,
            )
        )
    units = content.get(UNITS_KEY)  # written by `neuroloc capture`: how the poses are scaled
    info = {"units": str(units)} if units is not None else {}
    return PoseDataset(name="nerfstudio", root=root, split=split, frames=frames, info=info)
