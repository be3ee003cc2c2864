"""The model file: what it is, how it is written, read and run. One concept per file, floors only down.

- `contract.py` (floor 0): format names, the metadata file, precisions, ONNX inputs and outputs,
  ExportOptions, the hashes (file, tensors, state dict, ONNX initializers) and atomic writes.
- `torchscript.py`, `int8.py`, `onnx_runtime.py`, `reader.py` (floor 1): the TorchScript file
  (written unfrozen or frozen, loaded and checked); int8 quantization of the ONNX network; the
  ONNX Runtime session; reading a file's metadata without its model (`ModelFile`, `read_metadata`).
- `onnx_file.py`, `onednn.py` (floor 2): the ONNX writer (preprocessing nodes, named outputs,
  metadata_props); a frozen module's single-frame form with fused oneDNN convolutions.
- `build.py`, `localizer.py` (floor 3): from a network or a training checkpoint to a file
  (`export_checkpoint`, `export_untrained`); `Localizer`, which runs either file on RGB arrays
  (`Prediction`).

The commands over it are `neuroloc export` / `neuroloc info` (neuroloc_ros.export). The wing
imports nothing from the node, the bag tools, training, evaluation or the dataset formats.
The names below are resolved on first use (PEP 562), so importing `contract` imports no torch.
"""

import importlib
from typing import Any

_WHERE = {
    "Localizer": "localizer",
    "ModelFile": "reader",
    "Prediction": "localizer",
    "export_checkpoint": "build",
    "export_untrained": "build",
    "read_metadata": "reader",
}
__all__ = ["Localizer", "ModelFile", "Prediction", "export_checkpoint", "export_untrained", "read_metadata"]


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
