"""Freezing the exported module for inference, and the weights hash of a frozen file.

`torch.jit.freeze` turns the parameters into constants of the graph and folds every BatchNorm into
the convolution before it; float32 models are also made channels-last (weights and input), the
layout oneDNN's convolutions run fastest in. With `online_memory` the method `set_online_memory`
and the Hebbian storage stay writable attributes; without it the file has no such method and
its storage is fixed (the prediction depends on the image alone).

A frozen module has no `net` whose state dict could be hashed, so its `weights_sha256` covers the
tensor constants of the frozen graph (by their names in the saved code) and the state that stays
(the storage): any changed weight byte in the file changes it.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Iterable
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from neuroloc_ros.model.exported import ExportedNeuroLoc

__all__ = ["ONLINE_MEMORY_METHOD", "freeze_for_inference", "frozen_weights_sha256", "tensors_sha256"]

ONLINE_MEMORY_METHOD = "set_online_memory"


def tensors_sha256(items: Iterable[tuple[str, torch.Tensor]]) -> str:
    """sha256 over (name, tensor) pairs in the given order: each name, then the tensor's raw bytes."""
    digest = hashlib.sha256()
    for name, tensor in items:
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def freeze_for_inference(module: ExportedNeuroLoc, *, online_memory: bool) -> torch.jit.ScriptModule:
    """Script `module` (eval mode) and freeze it; float32 networks become channels-last first."""
    if not module.bf16:
        module.net.to(memory_format=torch.channels_last)
        module.channels_last = True
    # A freshly scripted module keeps its @torch.jit.export methods through freezing, a loaded one
    # only the preserved ones: load it first, so that without online_memory the method is gone.
    scripted = _round_trip(torch.jit.script(module.eval()))
    preserved = [ONLINE_MEMORY_METHOD] if online_memory else []
    # The module freeze returns shows no state dict in Python; after a round trip it is the module
    # every loader of the file sees, so its hash is the one they compute.
    return _round_trip(torch.jit.freeze(scripted, preserved_attrs=preserved))


def _round_trip(module: torch.jit.ScriptModule) -> torch.jit.ScriptModule:
    buffer = io.BytesIO()
    torch.jit.save(module, buffer)
    buffer.seek(0)
    return torch.jit.load(buffer)


def frozen_weights_sha256(module: torch.jit.ScriptModule) -> str:
    """sha256 of a frozen module's tensor constants (sorted by name) and its remaining state dict."""
    constants = module.code_with_constants[1].const_mapping
    tensors = sorted((f"constant:{k}", v) for k, v in constants.items() if isinstance(v, torch.Tensor))
    state = sorted((f"state:{k}", v) for k, v in module.state_dict().items())
    return tensors_sha256(tensors + state)
