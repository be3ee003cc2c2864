"""Reading a model file without loading its model: the metadata of both formats, `ModelFile`, reports.

The TorchScript file's metadata is read from its zip archive, the ONNX file's from its
`metadata_props` (without external data); both are checked for the format of
neuroloc_ros.modelfile.contract. `ModelFile` is what every caller sizes from: the input size, the
grid and the training camera, each field checked.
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
    METADATA_FILE,
    ONNX_FORMAT,
    TORCHSCRIPT_FORMAT,
    file_sha256,
    is_onnx_path,
)

__all__ = [
    "FALLBACK_COVARIANCE_DIAGONAL",
    "ModelFile",
    "model_meta",
    "read_metadata",
    "training_camera",
    "validation_variances",
]

FALLBACK_COVARIANCE_DIAGONAL = (1.0, 1.0, 1.0, 0.09, 0.09, 0.09)
"""Variances of a pose whose model records no validation errors: 1 m^2 and 0.09 rad^2 (17 deg)."""


def read_metadata(path: Path) -> dict[str, Any]:
    """The metadata of an exported file (read from the file, without loading the model)."""
    path = Path(path)
    if path.is_dir():
        raise NeuroLocError(f"{path}: is a directory, not a model file")
    if not path.is_file():
        raise NeuroLocError(f"{path}: no such model file")
    metadata = _read_onnx(path) if is_onnx_path(path) else _read_torchscript(path)
    expected = ONNX_FORMAT if is_onnx_path(path) else TORCHSCRIPT_FORMAT
    if not isinstance(metadata, dict) or metadata.get("format") != expected:
        raise NeuroLocError(f"{path}: not a NeuroLoc model (metadata format is not {expected!r})")
    return metadata


def _read_torchscript(path: Path) -> Any:
    """The JSON of the TorchScript archive's extra file METADATA_FILE."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n.endswith(f"/extra/{METADATA_FILE}")]
            if not names:
                raise NeuroLocError(
                    f"{path}: not a NeuroLoc model (TorchScript file without {METADATA_FILE})"
                )
            return json.loads(archive.read(names[0]))
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise NeuroLocError(f"{path}: not a TorchScript file (corrupt or truncated: {exc})") from None
    except (ValueError, zipfile.LargeZipFile) as exc:
        raise NeuroLocError(f"{path}: unreadable metadata ({exc})") from None


def _read_onnx(path: Path) -> Any:
    """The JSON in an ONNX file's metadata_props under METADATA_FILE."""
    import onnx
    from google.protobuf.message import DecodeError

    try:
        model = onnx.load(str(path), load_external_data=False)
    except (DecodeError, OSError, ValueError, RuntimeError) as exc:
        raise NeuroLocError(f"{path}: not an ONNX file (corrupt or truncated: {first_line(exc)})") from None
    props = {p.key: p.value for p in model.metadata_props}
    if METADATA_FILE not in props:
        raise NeuroLocError(
            f"{path}: not a NeuroLoc model (ONNX file without {METADATA_FILE} in its metadata)"
        )
    try:
        return json.loads(props[METADATA_FILE])
    except ValueError as exc:
        raise NeuroLocError(f"{path}: unreadable metadata ({exc})") from None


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
        if isinstance(size, bool) or not isinstance(size, int) or size < 32:
            raise NeuroLocError(f"{path}: metadata input_size {size!r} is not an integer >= 32")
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
