"""The ONNX model file: the exported network behind its preprocessing nodes, with the file contract.

Two inputs (`--onnx-input`):

- `uint8-rgb` (default): `rgb`, uint8 RGB [B, H, W, 3] of any size; the preprocessing of
  neuroloc_ros.model.preprocess is ONNX nodes in front of the network (short side resized to S by
  antialiased bilinear `Resize`, centre crop, / 255, normalised with the file's mean and std).
  ONNX fixes the rank of an input (onnx.checker requires it), so a single image is B = 1.
- `nchw-float`: `image`, float32 [B, 3, S, S], already preprocessed as above (the pipeline of
  TensorRT or isaac_ros does it); every output is float32 or int64 there, since TensorRT has no
  float64.

Outputs, with the batch dimension: `position`, `orientation_wxyz`, `grid_center`, `grid_index` and,
for calibrated models, `covariance` and `confidence`, as in neuroloc_ros.model.exported (float64
metres with `uint8-rgb`, like the TorchScript file). The network part is exported by
`torch.onnx.export` (dynamo, opset 20) from `ExportedNeuroLoc.pose`; the Hebbian storage is a
constant (no online memory). The metadata is the TorchScript file's JSON in the model's
`metadata_props` under `metadata.json`, with `format` neuroloc_ros/onnx/1 and `weights_sha256`
over the initializers and constant tensors.
"""

from __future__ import annotations

import copy
import hashlib
import io
import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor, nn

from neuroloc_ros import __version__
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.modelfile.contract import (
    INPUT_NAMES,
    METADATA_FILE,
    ONNX_FORMAT,
    ONNX_INPUTS,
    POSE_OUTPUTS,
    UNCERTAINTY_OUTPUTS,
    ExportOptions,
    onnx_weights_sha256,
    seal_metadata,
    write_atomically,
)
from neuroloc_ros.modelfile.int8 import quantize_network

if TYPE_CHECKING:
    import onnx

    from neuroloc_ros.model.exported import ExportedNeuroLoc

__all__ = [
    "IR_VERSION",
    "OPSET",
    "add_preprocessing",
    "export_network",
    "output_names",
    "torch_to_onnx",
    "write_onnx",
]

OPSET = 20
IR_VERSION = 10
"""ONNX IR version 10 (onnx 1.16): the onnx package writes a newer one by default, which ONNX
Runtime releases lag behind; opset 20 needs IR >= 9."""
PREFIX = "neuroloc_preprocess/"


def output_names(module: ExportedNeuroLoc) -> list[str]:
    """The named outputs of the file, in order."""
    return list(POSE_OUTPUTS) + (list(UNCERTAINTY_OUTPUTS) if module.has_uncertainty else [])


class _PoseOutputs(nn.Module):
    """ExportedNeuroLoc.pose with its outputs as a tuple in `output_names` order (what ONNX names)."""

    def __init__(self, module: ExportedNeuroLoc) -> None:
        super().__init__()
        self.module = module
        self.names = output_names(module)

    def forward(self, image: Tensor) -> tuple[Tensor, ...]:
        out = self.module.pose(image)
        return tuple(out[name] for name in self.names)


@contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence torch.onnx's warning per missing torchvision op and torch.export's FutureWarnings.

    Neither is the user's to act on: we have no torchvision, and the tree specs are torch's own.
    """
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        logger.setLevel(level)


_LAST_EXPORT: dict[str, onnx.ModelProto] = {}
"""The latest network exported in this process, by the sha256 of the pickled module (and `float32`):
the fp32 and int8 files of one network (bench model, export twice) trace it once."""


def _identity(module: nn.Module, float32: bool) -> str | None:
    """The key of `module` in _LAST_EXPORT; None (not cached) when it does not pickle."""
    pickled = io.BytesIO()
    try:
        torch.save(module, pickled)
    except Exception:  # a hook or attribute pickle refuses: export it anew each time
        return None
    return hashlib.sha256(pickled.getvalue() + bytes([float32])).hexdigest()


def export_network(module: ExportedNeuroLoc, *, float32: bool) -> onnx.ModelProto:
    """`module.pose` as ONNX: input `image` float32 [B, 3, S, S] (B dynamic) -> the named outputs.

    `float32` computes the metric part in float32 too (a copy of the module with float32 buffers).
    The same module exported again in this process is a copy of the graph exported before.
    """
    import onnx

    if module.bf16:
        raise NeuroLocError("an ONNX file is exported from the float32 network, not from bf16")
    identity = _identity(module.eval(), float32)
    if identity is None or identity not in _LAST_EXPORT:
        if float32:
            module = copy.deepcopy(module)._apply(lambda t: t.float() if t.dtype == torch.float64 else t)
        wrapper = _PoseOutputs(module.eval()).eval()
        size = module.input_size
        exported = torch_to_onnx(wrapper, torch.zeros(2, 3, size, size), wrapper.names)
        _LAST_EXPORT.clear()
        if identity is None:
            return exported
        _LAST_EXPORT[identity] = exported
    model = onnx.ModelProto()
    model.CopyFrom(_LAST_EXPORT[identity])
    return model


def torch_to_onnx(module: nn.Module, example: Tensor, outputs: list[str]) -> onnx.ModelProto:
    """`module` (one input, `image`) through torch.onnx.export: dynamo, opset OPSET, IR_VERSION.

    The input's first dimension stays dynamic (`batch`).
    """
    batch = torch.export.Dim("batch", min=1)
    if example.shape[0] == 1:  # torch.export specialises a dimension of size 1 to a constant
        example = example.expand(2, *example.shape[1:]).contiguous()
    with _quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(
            module,
            (example,),
            dynamo=True,
            input_names=["image"],
            output_names=outputs,
            dynamic_shapes=({0: batch},),
            opset_version=OPSET,
            optimize=True,
            verbose=False,
        )
    model = program.model_proto
    model.ir_version = IR_VERSION
    return model


def _preprocessing_nodes(size: int, mean: list[float], std: list[float]) -> tuple[list[Any], list[Any]]:
    """Nodes rgb (uint8 [B, H, W, 3]) -> image (float32 [B, 3, S, S]), and their initializers.

    The same arithmetic as neuroloc_ros.model.preprocess.preprocess: new size
    max(S, (side * S + short // 2) // short) per side, centre crop at (new - S) // 2.
    """
    from onnx import TensorProto, helper, numpy_helper

    def const(name: str, value: Any, dtype: Any) -> Any:
        return numpy_helper.from_array(np.asarray(value, dtype=dtype), PREFIX + name)

    def node(op: str, inputs: list[str], output: str, **attrs: Any) -> Any:
        names = [i if i in ("rgb", "image", "") else PREFIX + i for i in inputs]
        out = output if output == "image" else PREFIX + output
        return helper.make_node(op, names, [out], name=PREFIX + output, **attrs)

    initializers = [
        const("255", 255.0, np.float32),
        const("mean", np.reshape(mean, (1, 3, 1, 1)), np.float32),
        const("std", np.reshape(std, (1, 3, 1, 1)), np.float32),
        const("size", [size], np.int64),
        const("crop", [size, size], np.int64),
        const("two", [2], np.int64),
        const("i0", [0], np.int64),
        const("i2", [2], np.int64),
        const("i3", [3], np.int64),
        const("i4", [4], np.int64),
        const("axes_hw", [2, 3], np.int64),
    ]
    nodes = [
        node("Cast", ["rgb"], "float", to=TensorProto.FLOAT),
        node("Transpose", ["float"], "nchw", perm=[0, 3, 1, 2]),
        node("Div", ["nchw", "255"], "unit"),
        node("Shape", ["unit"], "shape"),
        node("Slice", ["shape", "i0", "i2"], "bc"),
        node("Slice", ["shape", "i2", "i3"], "h"),
        node("Slice", ["shape", "i3", "i4"], "w"),
        node("Min", ["h", "w"], "short"),
        node("Div", ["short", "two"], "half"),
    ]
    for side in ("h", "w"):
        nodes += [
            node("Mul", [side, "size"], f"{side}_scaled"),
            node("Add", [f"{side}_scaled", "half"], f"{side}_rounded"),
            node("Div", [f"{side}_rounded", "short"], f"{side}_fit"),
            node("Max", [f"{side}_fit", "size"], f"{side}_new"),
            node("Sub", [f"{side}_new", "size"], f"{side}_spare"),
            node("Div", [f"{side}_spare", "two"], f"{side}_start"),
        ]
    nodes += [
        node("Concat", ["bc", "h_new", "w_new"], "sizes", axis=0),
        node(
            "Resize",
            ["unit", "", "", "sizes"],
            "resized",
            mode="linear",
            antialias=1,
            exclude_outside=1,  # PyTorch's antialias renormalises the weights at the borders
            coordinate_transformation_mode="half_pixel",
        ),
        node("Concat", ["h_start", "w_start"], "starts", axis=0),
        node("Add", ["starts", "crop"], "ends"),
        node("Slice", ["resized", "starts", "ends", "axes_hw"], "cropped"),
        node("Sub", ["cropped", "mean"], "centred"),
        node("Div", ["centred", "std"], "image"),
    ]
    return nodes, initializers


def add_preprocessing(
    network: onnx.ModelProto, size: int, mean: list[float], std: list[float]
) -> onnx.ModelProto:
    """`network` (input `image`) behind the preprocessing nodes: input `rgb` uint8 [B, H, W, 3]."""
    from onnx import TensorProto, helper

    model = copy.deepcopy(network)
    graph = model.graph
    (image,) = [i for i in graph.input if i.name == "image"]
    graph.input.remove(image)
    graph.input.insert(
        0, helper.make_tensor_value_info("rgb", TensorProto.UINT8, ["batch", "height", "width", 3])
    )
    nodes, initializers = _preprocessing_nodes(size, mean, std)
    existing = list(graph.node)
    del graph.node[:]
    graph.node.extend(nodes + existing)
    graph.initializer.extend(initializers)
    return model


def _strip_node_metadata(model: onnx.ModelProto) -> None:
    """Drop the exporter's per-node provenance (stack traces with the exporting machine's paths)."""
    for node in model.graph.node:
        del node.metadata_props[:]


def write_onnx(module: ExportedNeuroLoc, metadata: dict[str, Any], out: Path, options: ExportOptions) -> Path:
    """Write the ONNX file of `module` (fp32, or int8 with `options.calibration`), checked by onnx.checker."""
    import onnx

    if options.onnx_input not in ONNX_INPUTS:
        raise NeuroLocError(f"onnx input {options.onnx_input!r} is not one of {', '.join(ONNX_INPUTS)}")
    if Path(out).is_dir():
        raise NeuroLocError(f"{out}: is a directory, not a model file to write")
    raw = options.onnx_input == "uint8-rgb"
    model = export_network(module, float32=not raw)
    extra: dict[str, Any] = {}
    if metadata.get("precision") == "int8":
        model, extra = quantize_network(model, module, options.calibration or [])
        extra["calibration"] = {**(options.calibration_source or {}), **extra.get("calibration", {})}
    _strip_node_metadata(model)
    if raw:
        model = add_preprocessing(
            model, module.input_size, module.image_mean.tolist(), module.image_std.tolist()
        )
    metadata = {
        **metadata,
        **extra,
        "format": ONNX_FORMAT,
        "package_version": __version__,
        "onnx_input": options.onnx_input,
        "input_name": INPUT_NAMES[options.onnx_input],
        "outputs": output_names(module),
        "opset": OPSET,
        "frozen": True,
        "online_memory": False,
        "weights_sha256": onnx_weights_sha256(model),
    }
    model.producer_name = "neuroloc_ros"
    model.producer_version = __version__
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, {METADATA_FILE: seal_metadata(metadata)})
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise NeuroLocError(
            f"{out}: the exported ONNX model does not pass onnx.checker ({first_line(exc)})"
        ) from None
    return write_atomically(out, lambda tmp: onnx.save(model, str(tmp)))
