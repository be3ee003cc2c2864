"""The int8 ONNX file: post-training static quantization of the ONNX network, calibrated on training images.

ONNX Runtime's QDQ quantization (`quantize_static`): the encoder's operators (the convolutions,
their residual additions, the pooling) get int8 weights, per output channel, and uint8
activations whose ranges are the minimum and maximum seen on the calibration images (MinMax, the
images preprocessed as the file does it; `neuroloc export` picks them from a training set). The
feature vector's path after the encoder (its `fc`, the Hebbian storage, the attention and the
three heads) stays float32: it is a few matrix-vector products per image, where int8 buys little
time and costs accuracy. ONNX Runtime fuses the QDQ pairs into integer kernels (VNNI / AMX on
x86, dot-product instructions on Arm) when the session is created.
"""

from __future__ import annotations

import ast
import logging
import re
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.model.preprocess import preprocess

if TYPE_CHECKING:
    import onnx

    from neuroloc_ros.model.exported import ExportedNeuroLoc

__all__ = [
    "MIN_CALIBRATION_FRAMES",
    "encoder_nodes",
    "network_inputs",
    "quantize_network",
    "quantize_static_onnx",
]

MIN_CALIBRATION_FRAMES = 16
"""Fewer frames than this give activation ranges of a handful of views, not of the scene."""
ENCODER_SCOPE = "net.encoder"
UNQUANTIZED_SCOPES = ("net.encoder.fc",)
SCOPE_KEY = "pkg.torch.onnx.name_scopes"


def network_inputs(
    images: list[np.ndarray], size: int, mean: list[float], std: list[float]
) -> list[np.ndarray]:
    """Each uint8 RGB image preprocessed as the file does it: float32 (1, 3, size, size)."""
    mean_t, std_t = torch.tensor(mean, dtype=torch.float32), torch.tensor(std, dtype=torch.float32)
    with torch.inference_mode():
        return [
            preprocess(torch.from_numpy(np.ascontiguousarray(rgb))[None], size, mean_t, std_t).numpy()
            for rgb in images
        ]


def _scopes(node: Any) -> list[str]:
    """The module paths the exporter recorded for a node, innermost last ("module.net.encoder", ...)."""
    text = next((p.value for p in node.metadata_props if p.key == SCOPE_KEY), "[]")
    try:
        scopes = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return []
    return [str(s) for s in scopes] if isinstance(scopes, list) else []


def _in_scope(scopes: list[str], scope: str) -> bool:
    """Whether one of the module paths lies inside `scope` ("net.encoder" holds "x.net.encoder.fc")."""
    pattern = re.compile(rf"(^|\.){re.escape(scope)}(\.|$)")
    return any(pattern.search(s) for s in scopes)


def encoder_nodes(
    model: onnx.ModelProto,
    scope: str | None = ENCODER_SCOPE,
    excluded: tuple[str, ...] = UNQUANTIZED_SCOPES,
) -> list[str]:
    """Names of the nodes the exporter attributes to `scope` (None: any) and to none of `excluded`."""
    names = []
    for node in model.graph.node:
        scopes = _scopes(node)
        inside = scope is None or _in_scope(scopes, scope)
        if inside and not any(_in_scope(scopes, s) for s in excluded):
            names.append(node.name)
    return names


def quantize_network(
    model: onnx.ModelProto, module: ExportedNeuroLoc, images: list[np.ndarray]
) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """The int8 (QDQ) network of `export_network`'s float32 one, and what the metadata says of it."""
    if len(images) < MIN_CALIBRATION_FRAMES:
        raise NeuroLocError(
            f"int8 calibration needs at least {MIN_CALIBRATION_FRAMES} training images, got {len(images)}"
        )
    nodes = encoder_nodes(model)
    if not nodes:
        raise NeuroLocError("int8: the exported network has no encoder nodes to quantize")
    inputs = network_inputs(images, module.input_size, module.image_mean.tolist(), module.image_std.tolist())
    quantized = quantize_static_onnx(model, inputs, nodes)
    info = {
        "quantization": {
            "method": "onnxruntime quantize_static, QDQ, MinMax calibration",
            "weights": "int8, per output channel, symmetric",
            "activations": "uint8, per tensor",
            "quantized": "the encoder's convolutions, residual additions and pooling; fc, storage, "
            "attention and heads stay float32",
            "nodes": len(nodes),
        },
        "calibration": {"frames": len(images)},
    }
    return quantized, info


def quantize_static_onnx(
    model: onnx.ModelProto, inputs: list[np.ndarray], nodes: list[str]
) -> onnx.ModelProto:
    """ONNX Runtime's static QDQ quantization of `nodes`, calibrated on `inputs` (fed as `image`)."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.items = iter(inputs)

        def get_next(self) -> dict[str, np.ndarray] | None:
            item = next(self.items, None)
            return None if item is None else {"image": item}

    with tempfile.TemporaryDirectory(prefix="neuroloc_int8_") as tmp:
        source, target = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(model, str(source))
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # it advises its pre-processing (shape inference): ours has shapes
        try:
            quantize_static(
                str(source),
                str(target),
                Reader(),
                quant_format=QuantFormat.QDQ,
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                nodes_to_quantize=nodes,
                calibrate_method=CalibrationMethod.MinMax,
                extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
            )
        except Exception as exc:  # onnxruntime.quantization raises plain and runtime exceptions alike
            raise NeuroLocError(f"int8 quantization failed ({first_line(exc)})") from None
        finally:
            root.setLevel(level)
        quantized = onnx.load(str(target))
    quantized.ir_version = model.ir_version
    return quantized
