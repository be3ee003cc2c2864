"""Reading a model file without loading its model: the metadata of both formats, `ModelFile`, reports.

The TorchScript file's metadata is read from its zip archive, the ONNX file's from its
`metadata_props` (without external data); both are checked for the format of
neuroloc_ros.modelfile.contract. `ModelFile` is what every caller sizes from: the input size, the
grid and the training camera, each field checked.

Nothing is trusted before it is bounded: the path must be a regular file; a TorchScript archive
whose zip header promises a metadata entry over METADATA_LIMIT, or a compressed entry that would
inflate to more than COMPRESSED_ENTRY_LIMIT, or more than ENTRY_LIMIT entries, is refused from
the header, without inflating anything; an ONNX file over ONNX_FILE_LIMIT likewise from its size.
The metadata's JSON is bounded (strings STRING_LIMIT characters, lists LIST_LIMIT items, nesting
DEPTH_LIMIT) and must match its own `metadata_sha256` where it has one (files written before it
existed have none: the older format, read on the strength of the weights hash checked at load).
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from msg_adapters.camera import CameraInfoError, PinholeCamera
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.modelfile.contract import (
    INPUT_SIZES,
    METADATA_FILE,
    METADATA_LIMIT,
    ONNX_FORMAT,
    TORCHSCRIPT_FORMAT,
    file_sha256,
    is_onnx_path,
    metadata_sha256,
)

__all__ = [
    "COMPRESSED_ENTRY_LIMIT",
    "ENTRY_LIMIT",
    "FALLBACK_COVARIANCE_DIAGONAL",
    "ONNX_FILE_LIMIT",
    "ModelFile",
    "check_regular_file",
    "model_meta",
    "read_metadata",
    "training_camera",
    "validation_variances",
]

COMPRESSED_ENTRY_LIMIT = 16 << 20
"""torch.jit.save stores weights uncompressed; only its code and debug records (kB) are deflated."""
ENTRY_LIMIT = 100_000
ONNX_FILE_LIMIT = 2 << 30
"""protobuf's own limit on one message."""
STRING_LIMIT = 4096
LIST_LIMIT = 4096
DEPTH_LIMIT = 8


def check_regular_file(path: Path, kind: str = "model file") -> None:
    """NeuroLocError unless `path` is a regular file (after symlinks): a folder, a device, a FIFO are not."""
    if path.is_dir():
        raise NeuroLocError(f"{path}: is a directory, not a {kind}")
    if path.exists() and not path.is_file():
        raise NeuroLocError(f"{path}: not a regular file (a device, FIFO or socket), not a {kind}")
    if not path.is_file():
        raise NeuroLocError(f"{path}: no such {kind}")


FALLBACK_COVARIANCE_DIAGONAL = (1.0, 1.0, 1.0, 0.09, 0.09, 0.09)
"""Variances of a pose whose model records no validation errors: 1 m^2 and 0.09 rad^2 (17 deg)."""


def read_metadata(path: Path) -> dict[str, Any]:
    """The metadata of an exported file (read from the file, without loading the model)."""
    path = Path(path)
    check_regular_file(path)
    text = _read_onnx(path) if is_onnx_path(path) else _read_torchscript(path)
    if len(text) > METADATA_LIMIT:
        raise NeuroLocError(f"{path}: metadata of {len(text)} bytes (at most {METADATA_LIMIT})")
    try:
        metadata = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise NeuroLocError(f"{path}: unreadable metadata ({first_line(exc)})") from None
    expected = ONNX_FORMAT if is_onnx_path(path) else TORCHSCRIPT_FORMAT
    if not isinstance(metadata, dict) or metadata.get("format") != expected:
        raise NeuroLocError(f"{path}: not a NeuroLoc model (metadata format is not {expected!r})")
    problem = _unbounded(metadata, "metadata", 0)
    if problem:
        raise NeuroLocError(f"{path}: {problem}")
    sealed = metadata.get("metadata_sha256")
    if sealed is not None and sealed != metadata_sha256(metadata):
        raise NeuroLocError(f"{path}: the metadata does not match its metadata_sha256 (an edited file?)")
    return metadata


def _unbounded(value: Any, where: str, depth: int) -> str | None:
    """What in a JSON value is beyond the bounds of a model file's metadata (None: nothing)."""
    if depth > DEPTH_LIMIT:
        return f"{where} is nested deeper than {DEPTH_LIMIT} levels"
    if isinstance(value, str) and len(value) > STRING_LIMIT:
        return f"{where} is a string of {len(value)} characters (at most {STRING_LIMIT})"
    if isinstance(value, list | dict) and len(value) > LIST_LIMIT:
        return f"{where} has {len(value)} items (at most {LIST_LIMIT})"
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, item in items:
        problem = _unbounded(item, f"{where}.{key}" if isinstance(key, str) else f"{where}[{key}]", depth + 1)
        if problem:
            return problem
    return None


def _read_torchscript(path: Path) -> bytes:
    """The bytes of the TorchScript archive's extra file METADATA_FILE, bounded by the zip header."""
    try:
        with zipfile.ZipFile(path) as archive:
            entries = archive.infolist()
            _check_entries(path, entries)
            names = [e for e in entries if e.filename.endswith(f"/extra/{METADATA_FILE}")]
            if not names:
                raise NeuroLocError(
                    f"{path}: not a NeuroLoc model (TorchScript file without {METADATA_FILE})"
                )
            if names[0].file_size > METADATA_LIMIT:
                raise NeuroLocError(
                    f"{path}: {METADATA_FILE} of {names[0].file_size} bytes (at most {METADATA_LIMIT})"
                )
            with archive.open(names[0]) as handle:
                return handle.read(METADATA_LIMIT + 1)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise NeuroLocError(f"{path}: not a TorchScript file (corrupt or truncated: {exc})") from None
    except (ValueError, zipfile.LargeZipFile, NotImplementedError) as exc:
        raise NeuroLocError(f"{path}: unreadable metadata ({first_line(exc)})") from None


def _check_entries(path: Path, entries: list[zipfile.ZipInfo]) -> None:
    """Refuse, from the zip header alone, an archive whose entries would inflate beyond the bounds."""
    if len(entries) > ENTRY_LIMIT:
        raise NeuroLocError(
            f"{path}: a TorchScript archive of {len(entries)} entries (at most {ENTRY_LIMIT})"
        )
    for entry in entries:
        stored = entry.compress_type == zipfile.ZIP_STORED
        if stored and entry.file_size != entry.compress_size:
            raise NeuroLocError(f"{path}: zip entry {entry.filename} claims two sizes (a damaged file?)")
        if not stored and entry.file_size > COMPRESSED_ENTRY_LIMIT:
            raise NeuroLocError(
                f"{path}: zip entry {entry.filename} would inflate to {entry.file_size} bytes "
                f"(compressed entries of a model file are at most {COMPRESSED_ENTRY_LIMIT})"
            )


def _read_onnx(path: Path) -> str:
    """The text in an ONNX file's metadata_props under METADATA_FILE (a file over the limit unread)."""
    size = path.stat().st_size
    if size > ONNX_FILE_LIMIT:
        raise NeuroLocError(f"{path}: an ONNX file of {size} bytes (at most {ONNX_FILE_LIMIT})")
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf's DecodeError, OSError, onnx's own errors
        raise NeuroLocError(f"{path}: not an ONNX file (corrupt or truncated: {first_line(exc)})") from None
    props = {p.key: p.value for p in model.metadata_props}
    if METADATA_FILE not in props:
        raise NeuroLocError(
            f"{path}: not a NeuroLoc model (ONNX file without {METADATA_FILE} in its metadata)"
        )
    return str(props[METADATA_FILE])


def model_meta(path: Path, metadata: dict[str, Any], sha256: str | None = None) -> dict[str, Any]:
    """What a report says of the exported model that made it."""
    return {
        "model": str(path),
        "model_sha256": sha256 or file_sha256(Path(path)),
        "variant": metadata.get("variant"),
        "backbone": metadata.get("backbone"),
        "input_size": metadata.get("input_size"),
    }


def training_camera(path: Path, metadata: dict[str, Any]) -> PinholeCamera | None:
    """The camera the model was trained with, from its metadata (None: not recorded)."""
    recorded = metadata.get("camera")
    if recorded is None:
        return None
    if not isinstance(recorded, dict):
        raise NeuroLocError(f"{path}: metadata camera {recorded!r} is not a mapping")
    try:
        return PinholeCamera.from_dict(recorded)
    except CameraInfoError as exc:
        raise NeuroLocError(f"{path}: metadata {exc}") from None


@dataclass(frozen=True)
class ModelFile:
    """What an exported file's metadata says, each field checked: for every caller of the file."""

    path: Path
    metadata: dict[str, Any]
    input_size: int
    grid: GridSpec
    camera: PinholeCamera | None

    @classmethod
    def read(cls, path: Path) -> ModelFile:
        """The file's metadata, checked without loading the model; NeuroLocError naming the field."""
        path = Path(path)
        metadata: dict[str, Any] = read_metadata(path)
        size = metadata.get("input_size")
        low, high = INPUT_SIZES
        if isinstance(size, bool) or not isinstance(size, int) or not low <= size <= high:
            raise NeuroLocError(
                f"{path}: metadata input_size {size!r} is not an integer >= {low} and <= {high}"
            )
        _check_normalization(path, metadata.get("normalization"))
        try:
            grid = GridSpec.from_dict(metadata.get("grid") or {})
        except NeuroLocError as exc:
            raise NeuroLocError(f"{path}: metadata {exc}") from None
        return cls(path, metadata, size, grid, training_camera(path, metadata))


def validation_variances(metadata: dict[str, Any]) -> tuple[float, ...]:
    """The model's constant pose variances (x y z m^2, rotation rad^2): its validation RMS errors squared.

    FALLBACK_COVARIANCE_DIAGONAL when the metadata records none (or unusable ones).
    """
    validation = metadata.get("validation") or {}
    try:
        rmse = [*validation["position_rmse_m"], *validation["orientation_rmse_rad"]]
        variances = tuple(float(v) ** 2 for v in rmse)
    except (KeyError, TypeError, ValueError):
        return FALLBACK_COVARIANCE_DIAGONAL
    if len(variances) != 6 or not all(math.isfinite(v) and v > 0 for v in variances):
        return FALLBACK_COVARIANCE_DIAGONAL
    return variances


def _check_normalization(path: Path, normalization: Any) -> None:
    """The image mean and std the file normalises with: 3 finite numbers each, the stds positive."""
    if normalization is None:
        return
    ok = isinstance(normalization, dict)
    for key in ("mean", "std"):
        values = normalization.get(key) if ok else None
        ok = ok and (
            isinstance(values, list)
            and len(values) == 3
            and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values
            )
            and (key == "mean" or all(v > 0 for v in values))
        )
    if not ok:
        raise NeuroLocError(
            f"{path}: metadata normalization {normalization!r} is not 3 means and 3 positive stds"
        )
