"""What every NeuroLoc model file agrees on: format names, metadata, inputs and outputs, hashes, writes.

The lowest floor of neuroloc_ros.modelfile; it imports neither torch nor onnx when imported (they
are imported inside the hash functions), so `neuroloc --help` and `neuroloc info` stay quick.

A model file is TorchScript (`.pt`, format TORCHSCRIPT_FORMAT, its metadata JSON in the extra file
METADATA_FILE) or ONNX (`.onnx`, format ONNX_FORMAT, the same JSON in the model's `metadata_props`
under METADATA_FILE). Its `weights_sha256` covers the weights: the state dict of an unfrozen
file's `net` (`weights_sha256`), the tensor constants and state of a frozen one
(neuroloc_ros.modelfile.torchscript), the initializers and Constant tensors of an ONNX file
(`onnx_weights_sha256`). Its `metadata_sha256` covers the metadata itself (`seal_metadata`):
files written before it existed have none and are read as the older format, their weights hash
still checked at load. Neither hash is a signature (whoever edits a file can recompute both): they
catch damage, and what a file may ask for is bounded by the reader (METADATA_LIMIT, INPUT_SIZES).

Files are written atomically with the mode a plain `open` gives (0o666 less the umask).
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.files import file_mode

if TYPE_CHECKING:
    import numpy as np
    import onnx
    import torch
    from torch import nn

__all__ = [
    "FILE_FORMATS",
    "INPUT_NAMES",
    "INPUT_SIZES",
    "METADATA_FILE",
    "METADATA_LIMIT",
    "ONLINE_MEMORY_METHOD",
    "ONNX_FORMAT",
    "ONNX_INPUTS",
    "POSE_OUTPUTS",
    "PRECISIONS",
    "TORCHSCRIPT_FORMAT",
    "UNCERTAINTY_OUTPUTS",
    "ExportOptions",
    "check_free_space",
    "check_outputs",
    "file_mode",
    "file_sha256",
    "is_onnx_path",
    "metadata_sha256",
    "onnx_weights_sha256",
    "output_names_of",
    "seal_metadata",
    "tensors_sha256",
    "weights_sha256",
    "write_atomically",
]

TORCHSCRIPT_FORMAT = "neuroloc_ros/torchscript/1"
ONNX_FORMAT = "neuroloc_ros/onnx/1"
METADATA_FILE = "metadata.json"
PRECISIONS = ("fp32", "bf16", "int8")
FILE_FORMATS = ("torchscript", "onnx")
ONNX_INPUTS = ("uint8-rgb", "nchw-float")
INPUT_NAMES = {"uint8-rgb": "rgb", "nchw-float": "image"}
"""The name of an ONNX file's input, by its `onnx_input`."""
POSE_OUTPUTS = ("position", "orientation_wxyz", "grid_center", "grid_index")
UNCERTAINTY_OUTPUTS = ("covariance", "confidence")
ONLINE_MEMORY_METHOD = "set_online_memory"
"""The method of a TorchScript file whose Hebbian storage can keep writing at inference."""
METADATA_LIMIT = 1 << 20
"""Bytes of metadata JSON a file may carry (a trained model's is a few kB)."""
INPUT_SIZES = (32, 4096)
"""The network input sizes S a file may ask for (S x S pixels: 4096 is larger than any camera needs)."""
_OUTPUT_SHAPES = {
    "position": (3,),
    "orientation_wxyz": (4,),
    "grid_center": (3,),
    "grid_index": (),
    "covariance": (6, 6),
    "confidence": (),
}


@dataclass(frozen=True)
class ExportOptions:
    """How the file is written; the defaults are the Python API's (an unfrozen TorchScript file).

    `neuroloc export` freezes by default (neuroloc_ros.export.cli_options). `online_memory` keeps a
    frozen file's Hebbian storage writable (an unfrozen file's always is). `calibration` holds the
    uint8 RGB training images an int8 file is calibrated on, `calibration_source` what the
    metadata says of them.
    """

    file_format: str = "torchscript"
    frozen: bool = False
    online_memory: bool = False
    onnx_input: str = "uint8-rgb"
    calibration: list[np.ndarray] | None = None
    calibration_source: dict[str, Any] | None = None


def is_onnx_path(path: Path) -> bool:
    """Whether a model file is ONNX (by its suffix, `.onnx`) rather than TorchScript."""
    return Path(path).suffix.lower() == ".onnx"


def output_names_of(metadata: dict[str, Any]) -> list[str]:
    """The outputs a NeuroLoc ONNX file's metadata promises (at least the four pose outputs)."""
    promised = metadata.get("outputs")
    return [str(n) for n in promised] if isinstance(promised, list) else list(POSE_OUTPUTS)


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def tensors_sha256(items: Iterable[tuple[str, torch.Tensor]]) -> str:
    """sha256 over (name, tensor) pairs in the given order: each name, then the tensor's raw bytes."""
    import torch

    digest = hashlib.sha256()
    for name, tensor in items:
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def weights_sha256(module: nn.Module) -> str:
    """sha256 over the state dict (names in order and raw tensor bytes): an unfrozen file's hash."""
    return tensors_sha256(sorted(module.state_dict().items()))


def _constant_tensors(model: onnx.ModelProto) -> Iterator[tuple[str, np.ndarray]]:
    from onnx import numpy_helper

    for init in model.graph.initializer:
        yield f"initializer:{init.name}", numpy_helper.to_array(init)
    for node in model.graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    yield f"constant:{node.output[0]}", numpy_helper.to_array(attr.t)


def onnx_weights_sha256(model: onnx.ModelProto) -> str:
    """sha256 over the graph's initializers and Constant tensors (sorted by name: name, dtype, bytes)."""
    import numpy as np

    digest = hashlib.sha256()
    for name, array in sorted(_constant_tensors(model), key=lambda item: item[0]):
        digest.update(name.encode())
        digest.update(str(array.dtype).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def metadata_sha256(metadata: dict[str, Any]) -> str:
    """sha256 of the metadata's canonical JSON (sorted keys, no spaces) without `metadata_sha256`."""
    rest = {k: v for k, v in metadata.items() if k != "metadata_sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def seal_metadata(metadata: dict[str, Any]) -> str:
    """The metadata as the file stores it: JSON with its own `metadata_sha256`."""
    return json.dumps({**metadata, "metadata_sha256": metadata_sha256(metadata)}, indent=2)


def check_outputs(path: Path, outputs: Any, batch: int) -> None:
    """NeuroLocError unless `outputs` are a NeuroLoc model's for `batch` images: their names and shapes.

    `outputs` maps names to arrays; the pose outputs must be there and every output of the known
    names must have its shape. This is how a loaded model's interface is checked: by what one call
    returns. Its values are the prediction's to check, per frame (localizer.non_finite_frames).
    """
    import numpy as np

    if not isinstance(outputs, dict):
        raise NeuroLocError(f"{path}: not a NeuroLoc model (its test call returned {type(outputs).__name__})")
    missing = [name for name in POSE_OUTPUTS if name not in outputs]
    if missing:
        raise NeuroLocError(f"{path}: not a NeuroLoc model (no output {', '.join(missing)})")
    for name, shape in _OUTPUT_SHAPES.items():
        if name in outputs and np.shape(outputs[name]) != (batch, *shape):
            raise NeuroLocError(
                f"{path}: not a NeuroLoc model (output {name} has shape {np.shape(outputs[name])}, "
                f"not {(batch, *shape)})"
            )


FREE_SPACE_MARGIN = 16 << 20
"""Room kept free beyond a file's estimated size (its code, metadata and the file system's own)."""


def check_free_space(out: Path, expected_bytes: int) -> None:
    """NeuroLocError naming `out` when its folder's file system has no room for `expected_bytes`."""
    out = Path(out)
    folder = next((p for p in (out.parent, *out.parent.parents) if p.exists()), Path())
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # nothing to measure: the write itself reports
    if free < expected_bytes + FREE_SPACE_MARGIN:
        raise NeuroLocError(
            f"{out}: not enough free space ({free / 1e6:.1f} MB free in {folder}, the file needs about "
            f"{(expected_bytes + FREE_SPACE_MARGIN) / 1e6:.1f} MB); nothing written"
        )


def write_atomically(out: Path, save: Callable[[Path], None], expected_bytes: int = 0) -> Path:
    """Call save(tmp) on a temporary file beside `out`, then rename it to `out` (never half a file).

    The temporary file is private (0600) while it is written; `out` gets `file_mode()`, as a file
    written in place would. `expected_bytes` (an estimate of the file's size) is checked against the
    free space first; a disk that fills while writing is one line naming `out`, the temporary file
    removed.
    """
    out = Path(out)
    if out.is_dir():
        raise NeuroLocError(f"{out}: is a directory, not a model file to write")
    if expected_bytes:
        check_free_space(out, expected_bytes)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as handle:
        tmp = Path(handle.name)
    try:
        save(tmp)
        tmp.chmod(file_mode())
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in {errno.ENOSPC, errno.EDQUOT}:
            raise NeuroLocError(
                f"{out}: {exc.strerror or 'no space left on device'}; nothing written"
            ) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out
