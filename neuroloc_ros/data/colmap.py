"""`colmap` format: a COLMAP sparse model (cameras, images, points3D as .bin or .txt) and its images.

Layouts (the first that holds `cameras.bin` or `cameras.txt` is the model):

- `ROOT/sparse/0/` (COLMAP's and `neuroloc capture`'s layout; `ROOT/sparse/1`, ... are ignored),
- `ROOT/sparse/`,
- `ROOT` itself (ROOT is the model folder).

The images are `images` when given (`--colmap-images DIR`), else the first `images/` folder found in
ROOT, beside the model folder, or beside ROOT (so `PROJECT/sparse/0` as ROOT finds `PROJECT/images`);
an image's path is the folder joined with its name in the model (which may hold sub-folders: the first
one names the frame's sequence, else the sequence is ROOT's name).

The model is read with pycolmap (COLMAP's own reader). COLMAP poses are world-to-camera with OpenCV
camera axes: a frame's pose is their inverse, camera-to-world in the optical axes. K is the camera's
at its declared size, with the principal point moved by -0.5 px from COLMAP's pixel-corner origin to
OpenCV's pixel-centre one. Camera models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV,
FULL_OPENCV (OpenCV's radial-tangential model, k1 k2 p1 p2 [k3 k4 k5 k6]) and OPENCV_FISHEYE
(k1 k2 k3 k4); other models, a registered image whose file is absent, a model pycolmap cannot read:
one line. Images without a pose in the model are skipped and counted.

Every `holdout`-th registered image in name order (0, N, 2N, ...) is the test split; timestamps are
the sorted index at a nominal 30 Hz. Positions are in the model's units: SfM units (no metric
scale) unless the dataset's `capture.json` (written by `neuroloc capture`) says how it was scaled.
"""

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import CameraInfoError, Distortion, PinholeCamera, check_distortion
from neuroloc_ros.data.base import (
    NOMINAL_FRAME_NS,
    Frame,
    PoseDataset,
    check_split_options,
    make_frame,
    rotation_to_quat,
)
from neuroloc_ros.errors import NeuroLocError

__all__ = [
    "CAPTURE_FILE",
    "DEFAULT_HOLDOUT",
    "MODEL_FILES",
    "PIXEL_CENTRE",
    "SFM_UNITS",
    "camera_of",
    "find_images",
    "find_model",
    "load",
    "read_reconstruction",
]

DEFAULT_HOLDOUT = 8
MODEL_FILES = ("cameras", "images", "points3D")
CAPTURE_FILE = "capture.json"
"""Written by `neuroloc capture` beside sparse/ and images/: its `units` says how the poses are scaled."""
SFM_UNITS = "scale unknown: poses in SfM units"
PIXEL_CENTRE = 0.5
"""COLMAP's image origin is the top-left pixel's corner, OpenCV's that pixel's centre."""
# model name -> (indices of fx, fy, cx, cy in its params; the Distortion model, its coefficients)
CAMERA_MODELS: dict[str, tuple[tuple[int, int, int, int], str, tuple[int, ...]]] = {
    "SIMPLE_PINHOLE": ((0, 0, 1, 2), "opencv", ()),
    "PINHOLE": ((0, 1, 2, 3), "opencv", ()),
    "SIMPLE_RADIAL": ((0, 0, 1, 2), "opencv", (3,)),
    "RADIAL": ((0, 0, 1, 2), "opencv", (3, 4)),
    "OPENCV": ((0, 1, 2, 3), "opencv", (4, 5, 6, 7)),
    "FULL_OPENCV": ((0, 1, 2, 3), "opencv", (4, 5, 6, 7, 8, 9, 10, 11)),
    "OPENCV_FISHEYE": ((0, 1, 2, 3), "fisheye", (4, 5, 6, 7)),
}


def _is_model(folder: Path) -> bool:
    return any((folder / f"cameras{suffix}").is_file() for suffix in (".bin", ".txt"))


def find_model(root: Path) -> Path:
    """The sparse model folder of a dataset root (see the layouts above), else one line."""
    for folder in (root / "sparse" / "0", root / "sparse", root):
        if _is_model(folder):
            missing = [
                name
                for name in MODEL_FILES
                if not any((folder / f"{name}{suffix}").is_file() for suffix in (".bin", ".txt"))
            ]
            if missing:
                raise NeuroLocError(f"{folder}: a COLMAP model without {', '.join(missing)} (.bin or .txt)")
            return folder
    if not root.exists():
        raise NeuroLocError(f"{root}: not found")
    raise NeuroLocError(
        f"{root}: no COLMAP model (cameras.bin or cameras.txt in {root.name}/sparse/0, sparse/ or itself)"
    )


def find_images(root: Path, model: Path, images: Path | None = None) -> Path:
    """The images folder: `images` when given, else images/ in ROOT, beside the model or beside ROOT."""
    if images is not None:
        if not images.is_dir():
            raise NeuroLocError(f"{images}: images folder not found")
        return images
    candidates = [root / "images", model.parent / "images", model.parent.parent / "images"]
    candidates.append(root.parent / "images")
    for folder in candidates:
        if folder.is_dir():
            return folder
    raise NeuroLocError(
        f"{model}: no images/ folder in {root} or beside the model (pass --colmap-images DIR)"
    )


def read_reconstruction(model: Path) -> Any:
    """The pycolmap.Reconstruction of a model folder, else one line naming it."""
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - pycolmap is in requirements.lock
        raise NeuroLocError(f"{model}: reading a COLMAP model needs pycolmap ({exc})") from None
    try:
        return pycolmap.Reconstruction(model)
    except Exception as exc:  # COLMAP's reader raises many types on a corrupt file
        problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise NeuroLocError(f"{model}: not a COLMAP model pycolmap can read ({problem})") from None


def camera_of(camera: Any, where: str) -> tuple[NDArray[np.float64], Distortion]:
    """(K in OpenCV's pixel convention, the lens) of a pycolmap.Camera, else one line."""
    name = str(camera.model_name)
    if name not in CAMERA_MODELS:
        raise NeuroLocError(
            f"{where}: camera {camera.camera_id} is a {name} camera, not one this reads "
            f"({', '.join(CAMERA_MODELS)})"
        )
    (ifx, ify, icx, icy), model, extra = CAMERA_MODELS[name]
    params = np.asarray(camera.params, dtype=np.float64)
    if not np.all(np.isfinite(params)):
        raise NeuroLocError(f"{where}: camera {camera.camera_id} has parameters that are not finite")
    fx, fy = params[ifx], params[ify]
    cx, cy = params[icx] - PIXEL_CENTRE, params[icy] - PIXEL_CENTRE
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    coefficients = tuple(float(params[i]) for i in extra)
    if model == "opencv" and len(coefficients) in (1, 2):  # SIMPLE_RADIAL, RADIAL: k1 [k2], no p1 p2
        coefficients = (*coefficients, 0.0, 0.0, 0.0)[:4]
    try:
        distortion = Distortion(model, coefficients)
        pinhole = PinholeCamera.from_k(k, int(camera.width), int(camera.height))
        if distortion.model != "none":
            check_distortion(pinhole, distortion)
    except CameraInfoError as exc:
        raise NeuroLocError(f"{where}: camera {camera.camera_id} ({name}): {exc}") from None
    return k, distortion


def _units(root: Path) -> str:
    """How the poses are scaled: `capture.json`'s `units`, else SfM units."""
    path = root / CAPTURE_FILE
    if not path.is_file():
        return SFM_UNITS
    try:
        units = json.loads(path.read_text()).get("units")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as exc:
        raise NeuroLocError(f"{path}: not a JSON object ({exc})") from None
    if not isinstance(units, str):
        raise NeuroLocError(f"{path}: no 'units' string")
    return units


def _pose(image: Any, where: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(camera centre, camera-to-world quaternion w first) of a registered pycolmap.Image."""
    cam_from_world = image.cam_from_world()
    rotation = np.asarray(cam_from_world.rotation.matrix(), dtype=np.float64)
    translation = np.asarray(cam_from_world.translation, dtype=np.float64)
    if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))):
        raise NeuroLocError(f"{where}: its pose is not finite")
    return -rotation.T @ translation, rotation_to_quat(rotation.T, where)


def load(
    root: Path, split: str, *, holdout: int = DEFAULT_HOLDOUT, colmap_images: Path | None = None
) -> PoseDataset:
    """Frames of the COLMAP model under `root` with the images of `colmap_images` (or found)."""
    model = find_model(root)
    check_split_options(model, holdout)
    folder = find_images(root, model, colmap_images)
    reconstruction = read_reconstruction(model)
    registered = sorted(
        (image for image in reconstruction.images.values() if image.has_pose), key=lambda im: im.name
    )
    if not registered:
        raise NeuroLocError(f"{model}: the model has no registered image")
    cameras: dict[int, tuple[NDArray[np.float64], Distortion]] = {}
    missing = [image.name for image in registered if not (folder / image.name).is_file()]
    if missing:
        raise NeuroLocError(
            f"{model}: {len(missing)} of {len(registered)} registered images are not in {folder} "
            f"(first: {missing[0]})"
        )
    frames: list[Frame] = []
    for index, image in enumerate(registered):
        if (index % holdout == 0) != (split == "test"):
            continue
        where = f"{model}: image {image.name}"
        if image.camera_id not in cameras:
            cameras[image.camera_id] = camera_of(reconstruction.cameras[image.camera_id], str(model))
        k, distortion = cameras[image.camera_id]
        position, orientation = _pose(image, where)
        parts = Path(image.name).parts
        frames.append(
            make_frame(
                position,
                orientation,
                parts[0] if len(parts) > 1 else root.resolve().name,
                index * NOMINAL_FRAME_NS,
                folder / image.name,
                intrinsics=k,
                distortion=distortion,
            )
        )
    info = {
        "units": _units(root),
        "model": str(model),
        "images_folder": str(folder),
        "registered_images": len(registered),
        "unregistered_images": int(reconstruction.num_images() - len(registered)),
        "points3D": int(reconstruction.num_points3D()),
    }
    return PoseDataset(name="colmap", root=root, split=split, frames=frames, info=info)
