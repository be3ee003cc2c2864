"""The TorchScript model file: written unfrozen or frozen for inference, loaded and checked.

`torch.jit.freeze` turns the parameters into constants of the graph and folds every BatchNorm into
the convolution before it; float32 models are also made channels-last (weights and input), the
layout oneDNN's convolutions run fastest in. With `online_memory` the method `set_online_memory`
and the Hebbian storage stay writable attributes; without it the file has no such method and
its storage is fixed (the prediction depends on the image alone).

A frozen module has no `net` whose state dict could be hashed, so its `weights_sha256` covers the
tensor constants of the frozen graph (by their names in the saved code) and the state that stays
(the storage): any changed weight byte in the file changes it. An unfrozen file's covers the
state dict of its `net` (neuroloc_ros.modelfile.contract.weights_sha256).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from neuroloc_ros import __version__
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.modelfile.contract import (
    METADATA_FILE,
    ONLINE_MEMORY_METHOD,
    TORCHSCRIPT_FORMAT,
    ExportOptions,
    check_outputs,
    seal_metadata,
    tensors_sha256,
    weights_sha256,
    write_atomically,
)

if TYPE_CHECKING:
    from neuroloc_ros.model.exported import ExportedNeuroLoc

__all__ = [
    "freeze_for_inference",
    "frozen_weights_sha256",
    "load_torchscript",
    "round_trip",
    "write_torchscript",
]


def write_torchscript(
    module: ExportedNeuroLoc, metadata: dict[str, Any], out: Path, options: ExportOptions
) -> Path:
    """The TorchScript file, frozen or not; the metadata says which and whether it can write its storage."""
    if Path(out).is_dir():
        raise NeuroLocError(f"{out}: is a directory, not a model file to write")
    if options.frozen:
        scripted = freeze_for_inference(module, online_memory=options.online_memory)
        sha = frozen_weights_sha256(scripted)
    else:
        scripted = torch.jit.script(module)
        sha = weights_sha256(module.net)
    metadata = {**metadata, "format": TORCHSCRIPT_FORMAT, "package_version": __version__}
    metadata["frozen"] = options.frozen
    metadata["online_memory"] = options.online_memory or not options.frozen
    metadata["weights_sha256"] = sha
    extra = {METADATA_FILE: seal_metadata(metadata)}
    return write_atomically(out, lambda tmp: torch.jit.save(scripted, str(tmp), _extra_files=extra))


def freeze_for_inference(module: ExportedNeuroLoc, *, online_memory: bool) -> torch.jit.ScriptModule:
    """Script `module` (eval mode) and freeze it; float32 networks become channels-last first."""
    if not module.bf16:
        module.net.to(memory_format=torch.channels_last)
        module.channels_last = True
    # A freshly scripted module keeps its @torch.jit.export methods through freezing, a loaded one
    # only the preserved ones: load it first, so that without online_memory the method is gone.
    scripted = round_trip(torch.jit.script(module.eval()))
    preserved = [ONLINE_MEMORY_METHOD] if online_memory else []
    # The module freeze returns shows no state dict in Python; after a round trip it is the module
    # every loader of the file sees, so its hash is the one they compute.
    return round_trip(torch.jit.freeze(scripted, preserved_attrs=preserved))


def round_trip(module: torch.jit.ScriptModule) -> torch.jit.ScriptModule:
    """An independent copy of `module`, saved and loaded in memory (what every loader of a file sees)."""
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


def load_torchscript(path: Path, metadata: dict[str, Any], device: torch.device) -> torch.jit.ScriptModule:
    """torch.jit.load with the checks of a NeuroLoc file: its weights' sha256, then one test call.

    A frozen file's sha256 covers its graph's constants; an unfrozen one's the state dict of its
    `net` (the metadata's `frozen` picks which: a wrong flag fails the hash). The module is then
    called on one black `input_size` image, its storage not writing, and what it returns checked
    (contract.check_outputs): its interface is what it does, not what its metadata says. Any
    failure is a NeuroLocError of one line.
    """
    expected = metadata.get("weights_sha256")
    if not isinstance(expected, str):
        raise NeuroLocError(f"{path}: not a NeuroLoc model (its metadata has no weights_sha256)")
    try:
        module = torch.jit.load(str(path), map_location=device)
    except Exception as exc:  # torch raises RuntimeError, ValueError, and others for a foreign archive
        raise NeuroLocError(f"{path}: cannot load the model on {device} ({first_line(exc)})") from None
    module.eval()
    frozen = bool(metadata.get("frozen"))
    if not frozen and not isinstance(getattr(module, "net", None), torch.jit.ScriptModule):
        raise NeuroLocError(f"{path}: not a NeuroLoc module (an unfrozen file without its net)")
    try:
        actual = frozen_weights_sha256(module) if frozen else weights_sha256(module.net)
    except Exception as exc:  # a module that is not ours can fail in many ways here
        raise NeuroLocError(f"{path}: not a NeuroLoc module ({first_line(exc)})") from None
    if actual != expected:
        raise NeuroLocError(
            f"{path}: the weights do not match the sha256 in its metadata (a corrupted file?)"
        )
    _test_call(path, module, int(metadata["input_size"]), device)
    return module


def _test_call(path: Path, module: torch.jit.ScriptModule, size: int, device: torch.device) -> None:
    """Call `module` once on a black size x size image (storage not writing) and check its outputs."""
    try:
        if hasattr(module, ONLINE_MEMORY_METHOD):
            getattr(module, ONLINE_MEMORY_METHOD)(False)
        with torch.inference_mode():
            out = module(torch.zeros((1, size, size, 3), dtype=torch.uint8, device=device))
            if isinstance(out, dict):
                out = {str(k): v.detach().float().cpu().numpy() for k, v in out.items()}
    except Exception as exc:  # whatever a foreign module raises: it cannot serve
        raise NeuroLocError(
            f"{path}: not a NeuroLoc module (its test call failed: {first_line(exc)})"
        ) from None
    check_outputs(path, out, 1)
