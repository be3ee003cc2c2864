"""The captured dataset on disk, written beside its final place and renamed into it.

    OUT/images/...           the capture's images (unregistered ones too: capture.json lists them)
    OUT/sparse/0/            COLMAP's model (cameras, images, points3D, rigs, frames .bin)
    OUT/transforms.json      nerfstudio's file: camera-to-world in OpenGL camera axes, COLMAP's camera
                             model and distortion, the key `neuroloc_units`
    OUT/capture.json         how it was made: units, scale source and residual, counts, seconds

`neuroloc data info`, `train`, `eval` and `map build` read it as `colmap OUT` or `nerfstudio OUT`;
both say its `units`. The principal point in transforms.json is COLMAP's (pixel-corner origin), as
nerfstudio's own COLMAP converter writes it.
"""

import json
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from neuroloc_ros.data.colmap import CAMERA_MODELS, CAPTURE_FILE
from neuroloc_ros.data.nerfstudio import UNITS_KEY
from neuroloc_ros.errors import NeuroLocError

__all__ = ["OPTICAL_TO_OPENGL", "UNITS_KEY", "staging", "summary_of", "transforms_json", "write_dataset"]

OPTICAL_TO_OPENGL = np.diag([1.0, -1.0, -1.0])


@contextmanager
def staging(out: Path, overwrite: bool) -> Iterator[Path]:
    """A fresh folder beside `out`, renamed to `out` when the block ends without error, else removed."""
    if out.exists() and not overwrite:
        raise NeuroLocError(f"{out}: already exists (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{out.name}.capture-", dir=out.parent))
    try:
        yield temporary
        old = None
        if out.exists():
            old = out.parent / f"{temporary.name}.old"
            out.replace(old)
        temporary.replace(out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(temporary, ignore_errors=True)


def _camera_entry(camera: Any) -> dict[str, object]:
    """The nerfstudio intrinsics keys of a pycolmap.Camera (COLMAP's pixel convention)."""
    name = str(camera.model_name)
    (ifx, ify, icx, icy), model, extra = CAMERA_MODELS[name]
    params = [float(v) for v in camera.params]
    entry: dict[str, object] = {
        "w": int(camera.width),
        "h": int(camera.height),
        "fl_x": params[ifx],
        "fl_y": params[ify],
        "cx": params[icx],
        "cy": params[icy],
    }
    values = [params[i] for i in extra]
    if model == "fisheye":
        entry["camera_model"] = "OPENCV_FISHEYE"
        entry.update(zip(("k1", "k2", "k3", "k4"), values, strict=True))
    else:
        entry["camera_model"] = "OPENCV"
        names = ("k1", "k2", "p1", "p2", "k3") if len(values) > 2 else ("k1", "k2")
        entry.update(dict.fromkeys(("k1", "k2", "p1", "p2"), 0.0))
        entry.update(zip(names, values, strict=False))
    return entry


def transforms_json(reconstruction: Any, units: str) -> dict[str, object]:
    """The nerfstudio transforms.json of the registered images, sorted by name."""
    images = sorted((im for im in reconstruction.images.values() if im.has_pose), key=lambda im: im.name)
    cameras = {im.camera_id for im in images}
    content: dict[str, object] = {}
    if len(cameras) == 1:
        content.update(_camera_entry(reconstruction.cameras[next(iter(cameras))]))
    frames = []
    for image in images:
        cam_from_world = image.cam_from_world()
        rotation = np.asarray(cam_from_world.rotation.matrix())
        matrix = np.eye(4)
        matrix[:3, :3] = rotation.T @ OPTICAL_TO_OPENGL
        matrix[:3, 3] = -rotation.T @ np.asarray(cam_from_world.translation)
        frame: dict[str, object] = {"file_path": f"images/{image.name}", "transform_matrix": matrix.tolist()}
        if len(cameras) > 1:
            frame.update(_camera_entry(reconstruction.cameras[image.camera_id]))
        frames.append(frame)
    content[UNITS_KEY] = units
    content["frames"] = frames
    return content


def summary_of(reconstruction: Any) -> dict[str, float | int]:
    """Registered images, points, mean reprojection error (px) and mean track length of a model."""
    return {
        "registered": int(reconstruction.num_reg_images()),
        "points": int(reconstruction.num_points3D()),
        "mean_reprojection_error_px": float(reconstruction.compute_mean_reprojection_error()),
        "mean_track_length": float(reconstruction.compute_mean_track_length()),
    }


def write_dataset(folder: Path, reconstruction: Any, units: str, record: dict[str, object]) -> None:
    """sparse/0, transforms.json and capture.json into `folder` (which holds images/ already)."""
    model = folder / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    reconstruction.write(model)
    (folder / "transforms.json").write_text(
        json.dumps(transforms_json(reconstruction, units), indent=2) + "\n"
    )
    (folder / CAPTURE_FILE).write_text(json.dumps({"units": units, **record}, indent=2) + "\n")
