"""What the CPU computes natively: its model, cores, torch's capability string and the flags that matter.

bf16 pays off only where the CPU computes in it: AMX-BF16 or AVX512-BF16 on x86 (Sapphire Rapids,
Zen 4 and later), the BF16 extension on Arm (`bf16` in /proc/cpuinfo's Features, Neoverse V1/N2,
Graviton 3). Elsewhere PyTorch converts every bf16 operand to float32 and back (4-5x slower than
float32 on an AVX2-only EPYC). int8 (the ONNX Runtime QDQ file) needs no special instructions:
MLAS runs it on plain AVX2 (or Arm NEON), faster with AVX512-VNNI / AVX-VNNI, AMX-INT8 or Arm's
dot product (`asimddp`) / `i8mm`.

Importing this module imports no torch; `cpu_info()` reads /proc/cpuinfo once (no file elsewhere:
no flags, so no native bf16 is assumed) and asks torch for its capability string.
"""

from __future__ import annotations

import functools
import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["BF16_FLAGS", "INT8_FLAGS", "CpuInfo", "cpu_info", "read_cpuinfo"]

CPUINFO = Path("/proc/cpuinfo")
BF16_FLAGS = ("amx_bf16", "avx512_bf16", "bf16")
"""Flags of a CPU that computes bf16 natively (x86 AMX / AVX512; `bf16` is Arm's Features name)."""
INT8_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni", "asimddp", "i8mm")
"""Flags of a CPU with int8 dot-product instructions (VNNI, AMX-INT8, Arm dot product / i8mm)."""
REPORTED_FLAGS = ("avx2", "avx512f", *BF16_FLAGS, *INT8_FLAGS)


@dataclass(frozen=True)
class CpuInfo:
    """The machine a model runs on, as far as the choice of precision and threads goes."""

    model: str
    cores: int
    """CPUs this process may run on (its affinity mask; cgroup limits aside)."""
    capability: str
    """torch.backends.cpu.get_cpu_capability(): DEFAULT, AVX2, AVX512, SVE256, ..."""
    flags: frozenset[str]
    machine: str

    @property
    def native_bf16(self) -> bool:
        """The CPU computes bf16 (AMX-BF16, AVX512-BF16 or Arm BF16)."""
        return any(flag in self.flags for flag in BF16_FLAGS)

    @property
    def native_int8(self) -> bool:
        """The CPU has int8 dot-product instructions (VNNI, AMX-INT8, Arm dot product / i8mm)."""
        return any(flag in self.flags for flag in INT8_FLAGS)

    def describe(self) -> str:
        """One phrase for log lines: model, cores, capability."""
        return f"{self.model}, {self.cores} cores, {self.capability}"

    def to_json(self) -> dict[str, Any]:
        """What every bench JSON says of its machine."""
        return {
            "model": self.model,
            "cores": self.cores,
            "machine": self.machine,
            "torch_capability": self.capability,
            "flags": {flag: flag in self.flags for flag in REPORTED_FLAGS},
            "native_bf16": self.native_bf16,
            "native_int8": self.native_int8,
        }


def read_cpuinfo(text: str) -> tuple[str, frozenset[str]]:
    """(model name, flags) of /proc/cpuinfo's text: x86 `model name` / `flags`, Arm `Features`."""
    model, flags = "", frozenset[str]()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = frozenset(value.split())
    return model, flags


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@functools.lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """The CpuInfo of the machine this process runs on (read once per process)."""
    import torch

    try:
        text = CPUINFO.read_text(errors="replace")
    except OSError:
        text = ""
    model, flags = read_cpuinfo(text)
    return CpuInfo(
        model=model or platform.processor() or platform.machine() or "unknown",
        cores=_cores(),
        capability=str(torch.backends.cpu.get_cpu_capability()),
        flags=flags,
        machine=platform.machine(),
    )
