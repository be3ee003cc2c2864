"""What `neuroloc bench model` times: the exported model in every form, beside its bare backbone.

The bare backbone is the ResNet encoder with a 1000-way fc (torchvision's), in the same runtime
and precision as the model it is compared with.

| name | the model | its bare backbone |
|---|---|---|
| `fp32` | TorchScript, not frozen (the Python API's default) | `backbone_fp32`: scripted, contiguous |
| `fp32_frozen` | TorchScript, frozen, channels-last (`neuroloc export`) | `backbone_fp32_frozen` |
| `bf16` | TorchScript, frozen, bfloat16 (only on CPUs with AVX512-BF16/AMX) | `backbone_bf16` |
| `ort_fp32` | ONNX, ONNX Runtime | `backbone_ort_fp32` |
| `int8` | ONNX int8 (QDQ), ONNX Runtime | `backbone_ort_int8` (quantized the same way) |

Every model runs through `Localizer.predict` on one uint8 image of the input size (batch 1), the
backbones on the normalised tensor.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neuroloc_ros.modelfile.build import export_checkpoint, export_untrained, weights_of
from neuroloc_ros.modelfile.contract import ExportOptions
from neuroloc_ros.modelfile.localizer import Localizer

__all__ = ["BACKBONE_OF", "Candidate", "backbones", "exported_models", "model_gflop"]

BACKBONE_OF = {
    "fp32": "backbone_fp32",
    "fp32_frozen": "backbone_fp32_frozen",
    "bf16": "backbone_bf16",
    "ort_fp32": "backbone_ort_fp32",
    "int8": "backbone_ort_int8",
    "fp32_frozen_uncertainty": "backbone_fp32_frozen",
}
FORMS: dict[str, tuple[str, ExportOptions]] = {
    "fp32": ("fp32", ExportOptions()),
    "fp32_frozen": ("fp32", ExportOptions(frozen=True)),
    "bf16": ("bf16", ExportOptions(frozen=True)),
    "ort_fp32": ("fp32", ExportOptions(file_format="onnx")),
    "int8": ("int8", ExportOptions(file_format="onnx")),
    "fp32_frozen_uncertainty": ("fp32", ExportOptions(frozen=True)),
}
# A calibration for timing the uncertainty outputs (the dropout-mask passes); its values do not
# change the cost.
TIMING_UNCERTAINTY = {"coefficients": [30.0, 0.05, 30.0, 0.02], "tau": [0.2, 0.05]}


@dataclass(frozen=True)
class Candidate:
    """One thing to time: a call on one image (batch 1)."""

    run: Callable[[], object]


def exported_models(
    folder: Path,
    checkpoint: Path | None,
    untrained: dict[str, Any],
    calibration: list[np.ndarray],
    *,
    threads: int,
    bf16: bool,
) -> dict[str, Localizer]:
    """Each form of FORMS (bf16 only when the CPU has it), written into `folder` and loaded.

    `calibration`: uint8 RGB images for the int8 file; `untrained`: export_untrained's arguments
    (backbone, feat_dim, input_size) when there is no checkpoint.
    """
    ckpt = weights_of(checkpoint) if checkpoint else None
    models = {}
    for name, (precision, form) in FORMS.items():
        if name == "bf16" and not bf16:
            continue
        options = ExportOptions(file_format="onnx", calibration=calibration) if precision == "int8" else form
        out = folder / f"{name}.{'onnx' if options.file_format == 'onnx' else 'pt'}"
        uncertainty = TIMING_UNCERTAINTY if name == "fp32_frozen_uncertainty" else None
        if ckpt is not None:
            timed = replace(ckpt, uncertainty=ckpt.uncertainty or uncertainty) if uncertainty else ckpt
            export_checkpoint(timed, out, precision, options=options)
        else:
            export_untrained(out, precision=precision, options=options, uncertainty=uncertainty, **untrained)
        models[name] = Localizer(out, num_threads=threads, log=_to_stderr)
    return models


def _to_stderr(level: int, line: str) -> None:
    """What a Localizer says at load goes to stderr (stdout holds the table or the JSON); WARN marked."""
    print(f"WARN: {line}" if level >= logging.WARNING else line, file=sys.stderr)


def _frozen(module: torch.nn.Module) -> torch.jit.ScriptModule:
    return torch.jit.freeze(torch.jit.script(module.eval()))


def backbones(
    backbone: str, normalised: torch.Tensor, calibration: list[np.ndarray], *, threads: int, bf16: bool
) -> dict[str, Candidate]:
    """The bare encoder (fc to 1000) in each runtime and precision, on normalised (1, 3, S, S).

    `calibration`: normalised float32 (1, 3, S, S) images for the int8 encoder's activation ranges.
    """
    import onnxruntime as ort

    from neuroloc_ros.model.resnet import ResNetEncoder
    from neuroloc_ros.modelfile.int8 import encoder_nodes, quantize_static_onnx
    from neuroloc_ros.modelfile.onnx_file import torch_to_onnx
    from neuroloc_ros.modelfile.onnx_runtime import session_options

    def encoder() -> ResNetEncoder:
        torch.manual_seed(0)
        return ResNetEncoder(backbone, 1000).eval()

    channels_last = normalised.contiguous(memory_format=torch.channels_last)
    scripted = torch.jit.script(encoder())
    frozen = _frozen(encoder().to(memory_format=torch.channels_last))
    out: dict[str, Candidate] = {
        "backbone_fp32": Candidate(lambda: scripted(normalised)),
        "backbone_fp32_frozen": Candidate(lambda: frozen(channels_last)),
    }
    if bf16:
        half = _frozen(encoder().to(dtype=torch.bfloat16, memory_format=torch.channels_last))
        half_input = channels_last.to(torch.bfloat16)
        out["backbone_bf16"] = Candidate(lambda: half(half_input))
    fp32_onnx = torch_to_onnx(encoder(), normalised, ["features"])
    int8_onnx = quantize_static_onnx(fp32_onnx, calibration, encoder_nodes(fp32_onnx, None, ("fc",)))
    feed = {"image": normalised.numpy()}
    for name, model in (("backbone_ort_fp32", fp32_onnx), ("backbone_ort_int8", int8_onnx)):
        session = ort.InferenceSession(model.SerializeToString(), session_options(threads))
        out[name] = Candidate(lambda session=session: session.run(None, feed))
    return out


def model_gflop(variant_config: dict[str, Any], backbone: str, size: int) -> dict[str, float]:
    """GFLOP (2 x multiply-adds) of one image through the full network and through the bare backbone."""
    from torch.utils.flop_counter import FlopCounterMode

    from neuroloc_ros.model.config import ModelConfig
    from neuroloc_ros.model.network import build_model
    from neuroloc_ros.model.resnet import ResNetEncoder

    x = torch.zeros(1, 3, size, size)
    counts = {}
    for name, module in (
        ("full", build_model(ModelConfig.from_dict(variant_config)).eval()),
        ("backbone", ResNetEncoder(backbone, 1000).eval()),
    ):
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            module(x)
        counts[name] = counter.get_total_flops() / 1e9
    return counts
