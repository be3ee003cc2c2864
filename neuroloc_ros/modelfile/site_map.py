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
from neuroloc_ros.errors import NeuroLocError, first_line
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
CALIBRATION_SCALES = (1e-6, 1e6)
"""The range of the calibration's position_scale and rotation_scale (the covariance's factor over
NeuroLoc's own errors): outside it a forged map would claim every pose exact or every pose useless."""
MAX_CALIBRATION_FIELDS = 64
MAX_HEADER_DEPTH = 16
"""How deeply the header's JSON may nest (a written map nests 4 levels)."""
MAX_HASH_CHARS = 128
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
MAX_ENTRIES = len(ARRAYS) + 1
"""A map's zip holds its header and one entry per array, nothing else."""
MAX_DIRECTORY_BYTES = 1 << 16
_EOCD_BYTES = 22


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


def _zip_entry_count(path: Path) -> None:
    """Refuse a zip whose central directory holds more than the map's entries, from its end record.

    zipfile reads the whole central directory into memory when it opens a file; a forged map can
    list millions of entries there, so their count and size are read from the file's tail first.
    """
    size = path.stat().st_size
    with path.open("rb") as handle:
        tail_at = max(0, size - (_EOCD_BYTES + 0xFFFF))
        handle.seek(tail_at)
        tail = handle.read()
        at = tail.rfind(b"PK\x05\x06")
        if at < 0 or len(tail) - at < _EOCD_BYTES:
            raise NeuroLocError(f"{path}: site map is corrupt or truncated (no zip end record)")
        entries = int.from_bytes(tail[at + 10 : at + 12], "little")
        directory = int.from_bytes(tail[at + 12 : at + 16], "little")
        locator = tail[at - 20 : at] if at >= 20 else b""
        if locator[:4] == b"PK\x06\x07":  # zip64: the counts are in the zip64 end record
            handle.seek(int.from_bytes(locator[8:16], "little"))
            record = handle.read(56)
            if len(record) < 56 or record[:4] != b"PK\x06\x06":
                raise NeuroLocError(f"{path}: site map is corrupt or truncated (bad zip64 end record)")
            entries = max(entries, int.from_bytes(record[32:40], "little"))
            directory = max(directory, int.from_bytes(record[40:48], "little"))
    if entries > MAX_ENTRIES or directory > MAX_DIRECTORY_BYTES:
        raise NeuroLocError(
            f"{path}: site map zip lists {entries} entries in a {directory}-byte directory "
            f"(a map has {MAX_ENTRIES} entries, at most {MAX_DIRECTORY_BYTES} bytes of directory)"
        )


def _depth(value: object) -> int:
    """How deeply JSON containers nest in `value` (iterative: no recursion on a forged header)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, level)
            if level <= MAX_HEADER_DEPTH:
                stack.extend(
                    (child, level + 1) for child in (item.values() if isinstance(item, dict) else item)
                )
    return deepest


def _read_header(path: Path, archive: zipfile.ZipFile) -> dict[str, Any]:
    try:
        info = archive.getinfo(HEADER)
    except KeyError:
        raise NeuroLocError(f"{path}: not a site map (no {HEADER})") from None
    if info.file_size > MAX_HEADER_BYTES:
        raise NeuroLocError(f"{path}: site map header of {info.file_size} bytes (at most {MAX_HEADER_BYTES})")
    try:
        header = json.loads(archive.read(info))
    except RecursionError:
        raise NeuroLocError(f"{path}: site map header is nested too deeply to read") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise NeuroLocError(f"{path}: site map header is not JSON ({first_line(exc)})") from None
    if not isinstance(header, dict) or header.get("format") != MAP_FORMAT:
        raise NeuroLocError(f"{path}: not a site map (format is not {MAP_FORMAT!r})")
    if _depth(header) > MAX_HEADER_DEPTH:
        raise NeuroLocError(f"{path}: site map header nests deeper than {MAX_HEADER_DEPTH} levels")
    for name in ("model_sha256", "contents_sha256"):
        value = header.get(name)
        if not isinstance(value, str) or not 0 < len(value) <= MAX_HASH_CHARS:
            raise NeuroLocError(
                f"{path}: site map {name} is not a string of at most {MAX_HASH_CHARS} characters"
            )
    return header


def _number(value: object) -> float | None:
    """`value` as a finite float, or None (a bool, a string, an int too large for a float, inf, NaN)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def _check_fields(path: Path, feature: object, max_features: object, calibration: object) -> None:
    if not isinstance(feature, str) or feature not in DESCRIPTOR_BYTES:
        shown = repr(feature) if isinstance(feature, str | int | float | None) else type(feature).__name__
        raise NeuroLocError(
            f"{path}: site map feature {shown[:80]} is not one of {', '.join(DESCRIPTOR_BYTES)}"
        )
    if (
        isinstance(max_features, bool)
        or not isinstance(max_features, int)
        or not 1 <= max_features <= MAX_FEATURES
    ):
        shown = (
            repr(max_features) if isinstance(max_features, int | float | str) else type(max_features).__name__
        )
        raise NeuroLocError(
            f"{path}: site map max_features {shown[:80]} is not an integer in 1..{MAX_FEATURES}"
        )
    if (
        not isinstance(calibration, dict)
        or len(calibration) > MAX_CALIBRATION_FIELDS
        or not all(isinstance(k, str) and len(k) <= 64 for k in calibration)
    ):
        raise NeuroLocError(f"{path}: site map calibration is not a mapping of finite numbers")
    for name, value in calibration.items():
        number = _number(value)
        if number is None or abs(number) > MAX_SCALE_VALUE:
            raise NeuroLocError(
                f"{path}: site map calibration {name} is not a finite number within +-{MAX_SCALE_VALUE:g}"
            )
    low, high = CALIBRATION_SCALES
    for scale in ("position_scale", "rotation_scale"):
        value = float(calibration.get(scale, 1.0))
        if not value > 0.0:
            raise NeuroLocError(f"{path}: site map calibration {scale} {calibration[scale]!r} is not > 0")
        if not low <= value <= high:
            raise NeuroLocError(
                f"{path}: site map calibration {scale} {calibration[scale]!r} is outside {low:g}..{high:g} "
                "(the covariance's scale against NeuroLoc's errors)"
            )


def _check_scale(path: Path, scale: object) -> None:
    """A map's `scale`: empty (older maps), or every SCALE_FIELDS number, each finite and in range."""
    if scale == {}:
        return
    if not isinstance(scale, dict) or not all(isinstance(k, str) for k in scale):
        raise NeuroLocError(f"{path}: site map scale is not a mapping")
    for name in SCALE_FIELDS:
        if name not in scale:
            raise NeuroLocError(f"{path}: site map scale has no {name}")
    if len(scale) > MAX_CALIBRATION_FIELDS:
        raise NeuroLocError(
            f"{path}: site map scale has {len(scale)} fields (at most {MAX_CALIBRATION_FIELDS})"
        )
    for name, value in scale.items():
        if _number(value) is None:
            shown = repr(value) if isinstance(value, float | str) else type(value).__name__
            raise NeuroLocError(f"{path}: site map scale {name[:64]} {shown[:80]} is not a finite number")
        if not 0.0 <= value <= MAX_SCALE_VALUE:
            raise NeuroLocError(f"{path}: site map scale {name} {value!r} is outside 0..{MAX_SCALE_VALUE:g}")
    for name in ("camera_extent", "scene_extent", "spacing"):
        if not scale[name] > 0.0:
            raise NeuroLocError(f"{path}: site map scale {name} {scale[name]!r} is not > 0")


def _read_entries(path: Path, archive: zipfile.ZipFile, header: dict[str, Any]) -> dict[str, bytes]:
    declared = header.get("entry_bytes")
    expected = {f"{n}.npy" for n in ARRAYS}
    if not isinstance(declared, dict) or set(declared) != expected:
        raise NeuroLocError(f"{path}: site map header does not list its arrays")
    extra = sorted(set(archive.namelist()) - expected - {HEADER})
    if extra:
        raise NeuroLocError(f"{path}: site map holds entries its format does not name ({extra[0][:80]!r})")
    entries: dict[str, bytes] = {}
    for name, size in declared.items():
        info = archive.getinfo(name)
        if info.compress_type != zipfile.ZIP_STORED:
            raise NeuroLocError(f"{path}: site map entry {name} is compressed (maps store their arrays)")
        if (
            isinstance(size, bool)
            or not isinstance(size, int)
            or info.file_size != size
            or info.compress_size != size
        ):
            raise NeuroLocError(f"{path}: site map entry {name} is not the size its header declares")
        entries[name] = archive.read(info)
    return entries


def _declared_shapes(path: Path, header: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """The header's `arrays`: each ARRAYS name with its dtype and a shape of non-negative ints."""
    declared = header.get("arrays")
    if not isinstance(declared, dict) or set(declared) != set(ARRAYS):
        raise NeuroLocError(f"{path}: site map header does not declare its arrays")
    shapes: dict[str, tuple[int, ...]] = {}
    for name, (dtype, dims) in ARRAYS.items():
        entry = declared[name]
        if (
            not isinstance(entry, list)
            or len(entry) != 2
            or entry[0] != dtype
            or not isinstance(entry[1], list)
            or len(entry[1]) != len(dims)
            or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 1 << 40 for n in entry[1])
        ):
            raise NeuroLocError(
                f"{path}: site map header declares array {name} as not {dtype} of {len(dims)} sizes"
            )
        shapes[name] = tuple(entry[1])
    return shapes


def _read_array(path: Path, name: str, data: bytes, shape: tuple[int, ...]) -> NDArray[Any]:
    """One `.npy` entry, its own header checked against the map's header and its size first."""
    dtype = np.dtype(ARRAYS[name][0])
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            stored, fortran, stored_dtype = np.lib.format.read_array_header_1_0(stream)
        elif version in {(2, 0), (3, 0)}:
            stored, fortran, stored_dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise ValueError(f"npy format version {version}")
    except (ValueError, SyntaxError, TypeError, OverflowError, MemoryError) as exc:
        raise NeuroLocError(f"{path}: site map array {name} is unreadable ({first_line(exc)})") from None
    if stored_dtype != dtype or fortran or tuple(stored) != shape:
        raise NeuroLocError(
            f"{path}: site map array {name} is stored as {stored_dtype} {tuple(stored)}, "
            f"its header declares {dtype} {shape}"
        )
    offset = stream.tell()
    if len(data) - offset != math.prod(shape) * dtype.itemsize:
        raise NeuroLocError(
            f"{path}: site map array {name} of shape {shape} does not fit its {len(data) - offset} bytes"
        )
    return np.frombuffer(data, dtype=dtype, offset=offset).reshape(shape).copy()


def read_site_map(path: Path) -> SiteMap:
    """Read and check a site map; NeuroLocError with one line naming the file and the problem.

    Any other error while reading (a bug the checks missed, a full memory) is one line too.
    """
    path = Path(path)
    try:
        return _read_site_map(path)
    except NeuroLocError:
        raise
    except (MemoryError, RecursionError, OverflowError, ValueError, TypeError, KeyError, OSError) as exc:
        raise NeuroLocError(
            f"{path}: site map is unreadable ({type(exc).__name__}: {first_line(exc)})"
        ) from None


def _read_site_map(path: Path) -> SiteMap:
    if path.is_dir() or (path.exists() and not path.is_file()):
        raise NeuroLocError(f"{path}: not a regular file, not a site map")
    if not path.is_file():
        raise NeuroLocError(f"{path}: no such site map file")
    if path.stat().st_size > MAX_MAP_BYTES:
        raise NeuroLocError(f"{path}: site map of {path.stat().st_size} bytes (at most {MAX_MAP_BYTES})")
    try:
        _zip_entry_count(path)
        with zipfile.ZipFile(path) as archive:
            header = _read_header(path, archive)
            entries = _read_entries(path, archive, header)
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, NotImplementedError) as exc:
        raise NeuroLocError(f"{path}: site map is corrupt or truncated ({first_line(exc)})") from None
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
    shapes = _declared_shapes(path, header)
    arrays: dict[str, NDArray[Any]] = {}
    for name in ARRAYS:
        arrays[name] = _read_array(path, name, entries.pop(f"{name}.npy"), shapes[name])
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
    except (CameraInfoError, OverflowError, TypeError, ValueError) as exc:
        raise NeuroLocError(f"{path}: site map {first_line(exc)}") from None
    return SiteMap(
        model_sha256=str(header["model_sha256"]),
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
