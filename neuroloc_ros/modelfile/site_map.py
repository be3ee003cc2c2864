"""The site map file: keyframes, 3D points and their descriptors for one model, checked like the model file.

A site map (`.map`) is a zip archive, nothing in it unpickles: `header.json` (format, the sha256 of
the model file it belongs to, the camera of its keyframe images, the local feature, the
refinement's covariance calibration, how it was built, the shape and dtype of every array and the
sha256 of the contents) and one `.npy` entry per array, stored uncompressed so that it loads at
disk speed. Reading accepts stored (uncompressed) entries only, so memory is bounded by the file's
size (at most MAX_MAP_BYTES), checks every entry's size against the header before reading it, then
the contents hash, then every header field (a crafted file can recompute the hash: the checks, not
the hash, are the defence) and each array's dtype, shape and values.

Arrays, K keyframes, P points, O observations, D descriptor bytes:
`keyframe_position_K3` (float64, camera-to-world, metres), `keyframe_orientation_K4` (float64,
w first), `keyframe_thumbnail_KT` (float32, the retrieval thumbnail), `keyframe_grid_K` (int32, the
model's grid cell of each keyframe), `point_xyz_P3` (float32, metres), `point_descriptor_PD`
(uint8), `observation_point_O` and `observation_keyframe_O` (int32: which keyframes see a point).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import CameraInfoError, Distortion, PinholeCamera, check_distortion
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.contract import write_atomically

__all__ = [
    "DESCRIPTOR_BYTES",
    "MAP_FORMAT",
    "MAP_SUFFIX",
    "SCALE_FIELDS",
    "THUMBNAIL_SIZE",
    "SiteMap",
    "read_site_map",
    "write_site_map",
]

MAP_FORMAT = "neuroloc_ros/sitemap/1"
MAP_SUFFIX = ".map"
HEADER = "header.json"
MAX_HEADER_BYTES = 1 << 20
MAX_MAP_BYTES = 1 << 30
"""1 GiB: 20 times the goal for 1,000 keyframes."""
DESCRIPTOR_BYTES = {"orb": 32, "sift": 128}
"""The local features a map can hold, and the bytes of one descriptor of each."""
THUMBNAIL_SIZE = (32, 24)
"""The retrieval thumbnail's width and height (neuroloc_ros.sitemap.thumbnails)."""
MAX_FEATURES = 100_000
SCALE_FIELDS = (
    "camera_extent",
    "scene_extent",
    "spacing",
    "neuroloc_frames",
    "neuroloc_p90",
    "neuroloc_p90_deg",
    "calibration_median",
)
"""What a map measured of its scene (neuroloc_ros.sitemap.scale); the header may add what follows."""
MAX_SCALE_VALUE = 1e12
ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "keyframe_position_K3": ("float64", ("K", "3")),
    "keyframe_orientation_K4": ("float64", ("K", "4")),
    "keyframe_thumbnail_KT": ("float32", ("K", "T")),
    "keyframe_grid_K": ("int32", ("K",)),
    "point_xyz_P3": ("float32", ("P", "3")),
    "point_descriptor_PD": ("uint8", ("P", "D")),
    "observation_point_O": ("int32", ("O",)),
    "observation_keyframe_O": ("int32", ("O",)),
}


@dataclass(frozen=True)
class SiteMap:
    """A site map in memory; `info` holds what the header says beyond the arrays."""

    model_sha256: str
    camera: PinholeCamera
    feature: str
    max_features: int
    arrays: dict[str, NDArray[Any]]
    calibration: dict[str, float] = field(default_factory=dict)
    build: dict[str, Any] = field(default_factory=dict)
    contents_sha256: str = ""
    scale: dict[str, float] = field(default_factory=dict)
    """Empty for maps of releases before the scale (they are judged by room-sized constants)."""
    distortion: Distortion = field(default_factory=Distortion)
    """The keyframe camera's lens: keypoints are undistorted before triangulation and PnP."""

    @property
    def keyframes(self) -> int:
        """Number of keyframes."""
        return int(self.arrays["keyframe_position_K3"].shape[0])

    @property
    def points(self) -> int:
        """Number of 3D points."""
        return int(self.arrays["point_xyz_P3"].shape[0])

    def describe(self) -> dict[str, Any]:
        """What `neuroloc map info` prints."""
        return {
            "format": MAP_FORMAT,
            "model_sha256": self.model_sha256,
            "camera": self.camera.to_dict(),
            "distortion": self.distortion.to_dict(),
            "feature": self.feature,
            "max_features": self.max_features,
            "keyframes": self.keyframes,
            "points": self.points,
            "observations": int(self.arrays["observation_point_O"].shape[0]),
            "calibration": self.calibration,
            "scale": self.scale or "not recorded (an older map: rebuild it)",
            "build": self.build,
            "contents_sha256": self.contents_sha256,
        }


def _npy_bytes(array: NDArray[Any]) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _contents_sha256(header: dict[str, Any], entries: dict[str, bytes]) -> str:
    digest = hashlib.sha256()
    digest.update(
        json.dumps({k: v for k, v in header.items() if k != "contents_sha256"}, sort_keys=True).encode()
    )
    for name in sorted(entries):
        digest.update(name.encode())
        digest.update(entries[name])
    return digest.hexdigest()


def _check_shapes(path: Path, arrays: dict[str, NDArray[Any]], feature: str) -> None:
    sizes: dict[str, int] = {"T": THUMBNAIL_SIZE[0] * THUMBNAIL_SIZE[1], "D": DESCRIPTOR_BYTES[feature]}
    for name, (dtype, dims) in ARRAYS.items():
        if name not in arrays:
            raise NeuroLocError(f"{path}: site map has no array {name}")
        array = arrays[name]
        if array.dtype != np.dtype(dtype) or array.ndim != len(dims):
            raise NeuroLocError(
                f"{path}: site map array {name} is {array.dtype} {array.shape}, not {dtype} {dims}"
            )
        for dim, size in zip(dims, array.shape, strict=True):
            expected = int(dim) if dim.isdigit() else sizes.setdefault(dim, int(size))
            if size != expected:
                raise NeuroLocError(f"{path}: site map array {name} has {size} along {dim}, not {expected}")
    points, keyframes = sizes["P"], sizes["K"]
    if points == 0:
        raise NeuroLocError(f"{path}: site map has no 3D points (nothing to refine against)")
    if keyframes < 2:
        raise NeuroLocError(f"{path}: site map has {keyframes} keyframe (at least 2)")
    norms = np.linalg.norm(arrays["keyframe_orientation_K4"], axis=1)
    if not np.all(np.abs(norms - 1.0) < 1e-3):
        raise NeuroLocError(f"{path}: site map keyframe orientations are not unit quaternions")
    if not all(
        np.isfinite(arrays[n]).all()
        for n in ("keyframe_position_K3", "keyframe_orientation_K4", "point_xyz_P3")
    ):
        raise NeuroLocError(f"{path}: site map has non-finite positions")
    obs_point, obs_kf = arrays["observation_point_O"], arrays["observation_keyframe_O"]
    if len(obs_point) and (
        obs_point.min() < 0 or obs_point.max() >= points or obs_kf.min() < 0 or obs_kf.max() >= keyframes
    ):
        raise NeuroLocError(f"{path}: site map observations name points or keyframes it does not have")


def write_site_map(site_map: SiteMap, out: Path) -> Path:
    """Write `site_map` to `out` atomically; returns the path."""
    _check_fields(Path(out), site_map.feature, site_map.max_features, site_map.calibration)
    _check_scale(Path(out), site_map.scale)
    _check_shapes(Path(out), site_map.arrays, site_map.feature)
    entries = {f"{name}.npy": _npy_bytes(site_map.arrays[name]) for name in ARRAYS}
    header: dict[str, Any] = {
        "format": MAP_FORMAT,
        "model_sha256": site_map.model_sha256,
        "camera": site_map.camera.to_dict(),
        **({"distortion": site_map.distortion.to_dict()} if site_map.distortion.model != "none" else {}),
        "feature": site_map.feature,
        "max_features": site_map.max_features,
        "calibration": site_map.calibration,
        "build": site_map.build,
        **({"scale": site_map.scale} if site_map.scale else {}),
        "arrays": {
            name: [str(site_map.arrays[name].dtype), list(site_map.arrays[name].shape)] for name in ARRAYS
        },
        "entry_bytes": {name: len(data) for name, data in entries.items()},
    }
    header["contents_sha256"] = _contents_sha256(header, entries)

    def save(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as archive:
            archive.writestr(HEADER, json.dumps(header, indent=2))
            for name, data in entries.items():
                archive.writestr(name, data)

    return write_atomically(Path(out), save)


def _read_header(path: Path, archive: zipfile.ZipFile) -> dict[str, Any]:
    try:
        info = archive.getinfo(HEADER)
    except KeyError:
        raise NeuroLocError(f"{path}: not a site map (no {HEADER})") from None
    if info.file_size > MAX_HEADER_BYTES:
        raise NeuroLocError(f"{path}: site map header of {info.file_size} bytes (at most {MAX_HEADER_BYTES})")
    try:
        header = json.loads(archive.read(info))
    except (ValueError, UnicodeDecodeError) as exc:
        raise NeuroLocError(f"{path}: site map header is not JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != MAP_FORMAT:
        raise NeuroLocError(f"{path}: not a site map (format is not {MAP_FORMAT!r})")
    return header


def _check_fields(path: Path, feature: object, max_features: object, calibration: object) -> None:
    if feature not in DESCRIPTOR_BYTES:
        raise NeuroLocError(
            f"{path}: site map feature {feature!r} is not one of {', '.join(DESCRIPTOR_BYTES)}"
        )
    if (
        isinstance(max_features, bool)
        or not isinstance(max_features, int)
        or not 1 <= max_features <= MAX_FEATURES
    ):
        raise NeuroLocError(
            f"{path}: site map max_features {max_features!r} is not an integer in 1..{MAX_FEATURES}"
        )
    if not isinstance(calibration, dict) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        for v in calibration.values()
    ):
        raise NeuroLocError(f"{path}: site map calibration is not a mapping of finite numbers")
    for scale in ("position_scale", "rotation_scale"):
        if not calibration.get(scale, 1.0) > 0.0:
            raise NeuroLocError(f"{path}: site map calibration {scale} {calibration[scale]!r} is not > 0")


def _check_scale(path: Path, scale: object) -> None:
    """A map's `scale`: empty (older maps), or every SCALE_FIELDS number, each finite and in range."""
    if scale == {}:
        return
    if not isinstance(scale, dict) or not all(isinstance(k, str) for k in scale):
        raise NeuroLocError(f"{path}: site map scale is not a mapping")
    for name in SCALE_FIELDS:
        if name not in scale:
            raise NeuroLocError(f"{path}: site map scale has no {name}")
    for name, value in scale.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise NeuroLocError(f"{path}: site map scale {name} {value!r} is not a finite number")
        if not 0.0 <= value <= MAX_SCALE_VALUE:
            raise NeuroLocError(f"{path}: site map scale {name} {value!r} is outside 0..{MAX_SCALE_VALUE:g}")
    for name in ("camera_extent", "scene_extent", "spacing"):
        if not scale[name] > 0.0:
            raise NeuroLocError(f"{path}: site map scale {name} {scale[name]!r} is not > 0")


def _read_entries(path: Path, archive: zipfile.ZipFile, header: dict[str, Any]) -> dict[str, bytes]:
    declared = header.get("entry_bytes")
    if not isinstance(declared, dict) or set(declared) != {f"{n}.npy" for n in ARRAYS}:
        raise NeuroLocError(f"{path}: site map header does not list its arrays")
    entries: dict[str, bytes] = {}
    for name, size in declared.items():
        info = archive.getinfo(name)
        if info.compress_type != zipfile.ZIP_STORED:
            raise NeuroLocError(f"{path}: site map entry {name} is compressed (maps store their arrays)")
        if not isinstance(size, int) or info.file_size != size or info.compress_size != size:
            raise NeuroLocError(f"{path}: site map entry {name} is not the size its header declares")
        entries[name] = archive.read(info)
    return entries


def read_site_map(path: Path) -> SiteMap:
    """Read and check a site map; NeuroLocError with one line naming the file and the problem."""
    path = Path(path)
    if path.is_dir() or (path.exists() and not path.is_file()):
        raise NeuroLocError(f"{path}: not a regular file, not a site map")
    if not path.is_file():
        raise NeuroLocError(f"{path}: no such site map file")
    if path.stat().st_size > MAX_MAP_BYTES:
        raise NeuroLocError(f"{path}: site map of {path.stat().st_size} bytes (at most {MAX_MAP_BYTES})")
    try:
        with zipfile.ZipFile(path) as archive:
            header = _read_header(path, archive)
            entries = _read_entries(path, archive, header)
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, NotImplementedError) as exc:
        raise NeuroLocError(f"{path}: site map is corrupt or truncated ({exc})") from None
    if _contents_sha256(header, entries) != header.get("contents_sha256"):
        raise NeuroLocError(f"{path}: site map contents do not match their sha256 (a corrupted file?)")
    feature, max_features, calibration = (
        header.get("feature"),
        header.get("max_features"),
        header.get("calibration"),
    )
    _check_fields(path, feature, max_features, calibration if calibration is not None else {})
    scale = header.get("scale", {})
    _check_scale(path, scale)
    arrays: dict[str, NDArray[Any]] = {}
    for name in ARRAYS:
        try:
            arrays[name] = np.lib.format.read_array(
                io.BytesIO(entries.pop(f"{name}.npy")), allow_pickle=False
            )
        except ValueError as exc:
            raise NeuroLocError(f"{path}: site map array {name} is unreadable ({exc})") from None
    _check_shapes(path, arrays, str(feature))
    camera_fields, build = header.get("camera"), header.get("build")
    if not isinstance(camera_fields, dict) or not isinstance(build, dict | None):
        raise NeuroLocError(f"{path}: site map camera or build is not a mapping")
    lens = header.get("distortion", {"model": "none", "coefficients": []})
    if not isinstance(lens, dict):
        raise NeuroLocError(f"{path}: site map distortion is not a mapping")
    try:
        camera = PinholeCamera.from_dict(camera_fields)
        distortion = Distortion.from_dict(lens)
        check_distortion(camera, distortion)
    except (CameraInfoError, OverflowError) as exc:
        raise NeuroLocError(f"{path}: site map {exc}") from None
    return SiteMap(
        model_sha256=str(header.get("model_sha256", "")),
        camera=camera,
        feature=str(feature),
        max_features=int(str(max_features)),
        arrays=arrays,
        calibration={str(k): float(v) for k, v in (calibration or {}).items()},
        build=dict(build or {}),
        contents_sha256=str(header["contents_sha256"]),
        scale={str(k): float(v) for k, v in scale.items()},
        distortion=distortion,
    )
