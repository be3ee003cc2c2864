"""The ONNX Runtime session of `Localizer`: load a NeuroLoc ONNX file, check it, run batches.

The file's weights are checked against the sha256 in its metadata before a session is made, and
the session is called once on a black image, its outputs checked (contract.check_outputs); a
model the installed runtime cannot run (a newer opset or IR version, an unknown operator) is one
line naming the runtime's version and the file's opset. `nchw-float` files get the preprocessing
of neuroloc_ros.model.preprocess here, so that every file takes uint8 RGB through `Localizer`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.model.preprocess import preprocess
from neuroloc_ros.modelfile.contract import check_outputs, onnx_weights_sha256, output_names_of

__all__ = ["OnnxModel", "session_options"]


def session_options(num_threads: int) -> Any:
    """ONNX Runtime session options: `num_threads` per operator, one operator at a time, errors only.

    Idle threads sleep rather than spin: spinning threads would take the CPU from the node's other
    work, and from torch in the same process.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = num_threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


class OnnxModel:
    """One ONNX Runtime session of a NeuroLoc file; `run` maps uint8 RGB batches to named outputs."""

    def __init__(self, path: Path, metadata: dict[str, Any], device: str, num_threads: int) -> None:
        import onnx
        import onnxruntime as ort

        self.path = Path(path)
        try:
            model = onnx.load(str(self.path))
        except Exception as exc:  # protobuf's DecodeError, OSError, onnx's own errors
            raise NeuroLocError(f"{self.path}: not an ONNX file ({first_line(exc)})") from None
        if onnx_weights_sha256(model) != metadata.get("weights_sha256"):
            raise NeuroLocError(
                f"{self.path}: the weights do not match the sha256 in its metadata (a corrupted file?)"
            )
        opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)
        options = session_options(num_threads)
        providers = {"cpu": ["CPUExecutionProvider"], "cuda": ["CUDAExecutionProvider"]}.get(device)
        if providers is None or providers[0] not in ort.get_available_providers():
            raise NeuroLocError(
                f"{self.path}: ONNX Runtime {ort.__version__} here cannot run on {device} "
                f"(providers: {', '.join(ort.get_available_providers())})"
            )
        self._serialized, self._providers = model.SerializeToString(), providers
        self.num_threads = num_threads
        try:
            self.session = ort.InferenceSession(self._serialized, options, providers=providers)
        except Exception as exc:  # onnxruntime's own exception types; any of them means: cannot run it
            raise NeuroLocError(
                f"{self.path}: ONNX Runtime {ort.__version__} cannot run this model (opset {opset}, "
                f"IR version {model.ir_version}): {first_line(exc)}"
            ) from None
        self.input_name = self.session.get_inputs()[0].name
        self.names = [o.name for o in self.session.get_outputs()]
        missing = sorted(set(output_names_of(metadata)) - set(self.names))
        if missing:
            raise NeuroLocError(f"{self.path}: not a NeuroLoc model (no output {', '.join(missing)})")
        self.preprocessed = metadata.get("onnx_input") == "nchw-float"
        norm = metadata.get("normalization") or {}
        self.size = int(metadata["input_size"])
        self.mean = torch.tensor(norm.get("mean", [0.0] * 3), dtype=torch.float32)
        self.std = torch.tensor(norm.get("std", [1.0] * 3), dtype=torch.float32)
        try:
            outputs = self.run(np.zeros((1, self.size, self.size, 3), np.uint8))
        except RuntimeError as exc:
            raise NeuroLocError(f"{self.path}: not a NeuroLoc model (its test call failed: {exc})") from None
        check_outputs(self.path, outputs, 1)

    def set_threads(self, num_threads: int) -> None:
        """Run on `num_threads` per operator from now on (a new session: its options are fixed)."""
        import onnxruntime as ort

        if num_threads != self.num_threads:
            options = session_options(num_threads)
            self.session = ort.InferenceSession(self._serialized, options, providers=self._providers)
            self.num_threads = num_threads

    def run(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """uint8 RGB (B, H, W, 3) -> {output name: array}; RuntimeError with the runtime's reason."""
        feed = np.ascontiguousarray(batch)
        if self.preprocessed:
            with torch.inference_mode():
                feed = preprocess(torch.from_numpy(feed), self.size, self.mean, self.std).numpy()
        try:
            outputs = self.session.run(None, {self.input_name: feed})
        except Exception as exc:  # onnxruntime raises its own types (Fail, InvalidArgument, ...)
            raise RuntimeError(first_line(exc)) from None
        return dict(zip(self.names, outputs, strict=True))
