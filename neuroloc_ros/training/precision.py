"""Training precision: `fp32`, or `bf16` where the hardware computes bfloat16 natively.

bf16 is autocast + channels-last; the Hebbian storage and the loss stay float32.
"""

from __future__ import annotations

import contextlib
import platform
from pathlib import Path

import torch

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.cpu import BF16_FLAGS, read_cpuinfo


def cpu_has_bf16(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether the CPU computes bfloat16 natively (per its /proc/cpuinfo flags)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return False
    _, flags = read_cpuinfo(text)
    return any(flag in flags for flag in BF16_FLAGS)


def check_precision(precision: str, device: torch.device, cpuinfo: Path = Path("/proc/cpuinfo")) -> None:
    """Refuse a precision the device cannot run, in one line that names the alternative."""
    if precision != "bf16":
        return
    if device.type == "cuda":
        if not torch.cuda.is_bf16_supported():
            raise NeuroLocError(
                "train config: precision bf16: this GPU has no bfloat16 support; use precision fp32"
            )
    elif device.type == "cpu" and not cpu_has_bf16(cpuinfo):
        raise NeuroLocError(
            f"train config: precision bf16 needs a CPU with AVX512-BF16, AMX or Arm BF16 "
            f"({platform.processor() or platform.machine()} has none); use precision fp32"
        )


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager[object]:
    """The context a forward pass runs in: bf16 autocast, or nothing for fp32."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
