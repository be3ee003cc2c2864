"""What every NeuroLoc model file agrees on: format names, metadata, inputs and outputs, hashes, writes.

The lowest floor of neuroloc_ros.modelfile; it imports neither torch nor onnx when imported (they
are imported inside the hash functions), so `neuroloc --help` and `neuroloc info` stay quick.

A model file is TorchScript (`.pt`, format TORCHSCRIPT_FORMAT, its metadata JSON in the extra file
METADATA_FILE) or ONNX (`.onnx`, format ONNX_FORMAT, the same JSON in the model's `metadata_props`
under METADATA_FILE). Its `weights_sha256` covers the weights: the state dict of an unfrozen
file's `net` (`weights_sha256`), the tensor constants and state of a frozen one
(neuroloc_ros.modelfile.torchscript), the initializers and Constant tensors of an ONNX file
(`onnx_weights_sha256`).
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroloc_ros.errors import NeuroLocError

if TYPE_CHECKING:
    import numpy as np
    import onnx
    import torch
    from torch import nn

__all__ = [
    "FILE_FORMATS",
    "INPUT_NAMES",
    "METADATA_FILE",
    "ONLINE_MEMORY_METHOD",
    "ONNX_FORMAT",
    "ONNX_INPUTS",
    "POSE_OUTPUTS",
    "PRECISIONS",
    "TORCHSCRIPT_FORMAT",
    "UNCERTAINTY_OUTPUTS",
    "ExportOptions",
    "file_sha256",
    "is_onnx_path",
    "onnx_weights_sha256",
    "output_names_of",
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


def write_atomically(out: Path, save: Callable[[Path], None]) -> Path:
    """Call save(tmp) on a temporary file beside `out`, then rename it to `out` (never half a file)."""
    out = Path(out)
    if out.is_dir():
        raise NeuroLocError(f"{out}: is a directory, not a model file to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as handle:
        tmp = Path(handle.name)
    try:
        save(tmp)
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out
