"""The precision and the thread count a loaded model runs with, chosen for the CPU at load.

`precision` (Localizer's argument, the node's parameter, the CLI's --precision):

- `auto` (default): the file's precision, except a bf16 file on a CPU that does not compute bf16
  natively (neuroloc_ros.modelfile.cpu), which runs in float32: an unfrozen file's weights are cast
  in memory and the module frozen (the file is never changed). A frozen bf16 file's weights are
  graph constants: it runs as stored, with a WARN (export it as fp32 for such CPUs).
- `fp32` / `bf16`: that precision (an unfrozen TorchScript file is cast at load; a frozen one or an
  ONNX file only runs in its own, else it is refused).
- `as-stored`: the file exactly as written.

Threads: an explicit count is used as given (above the core count with a WARN). Without one, and
without OMP_NUM_THREADS in the environment, `probe_threads` times the model (TorchScript or ONNX
Runtime) on 1, 2, 4 ... up to the core count and takes the fewest threads within THREAD_MARGIN of
the fastest.

Importing this module imports no torch (the CLI adds --precision with `add_precision_argument`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.contract import ONLINE_MEMORY_METHOD, PRECISIONS, is_onnx_path
from neuroloc_ros.modelfile.cpu import CpuInfo

if TYPE_CHECKING:
    import torch

__all__ = [
    "AS_STORED",
    "AUTO",
    "PRECISION_CHOICES",
    "PROBE_RUNS",
    "THREAD_MARGIN",
    "add_precision_argument",
    "cast_torchscript",
    "check_precision",
    "median_ms",
    "medians_ms",
    "probe_threads",
    "run_precision",
    "stored_precision",
    "thread_candidates",
]

AUTO = "auto"
AS_STORED = "as-stored"
PRECISION_CHOICES = (AUTO, "fp32", "bf16", AS_STORED)
PROBE_RUNS = 5
"""Timed runs per candidate (after one warm-up run) of the load-time probes."""
THREAD_MARGIN = 0.10
"""More threads are taken only when they are more than 10 % faster than fewer."""


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """--precision, as the node's parameter `precision`."""
    parser.add_argument(
        "--precision",
        choices=PRECISION_CHOICES,
        default=AUTO,
        help="auto: a bf16 file runs in fp32 on a CPU without native bf16 (cast at load); fp32 / bf16: "
        "that precision; as-stored: the file as written (%(default)s)",
    )


def check_precision(value: str) -> str:
    """`value` if it is one of PRECISION_CHOICES, else NeuroLocError listing them."""
    if value not in PRECISION_CHOICES:
        raise NeuroLocError(f"precision {value!r} is not one of {', '.join(PRECISION_CHOICES)}")
    return value


def stored_precision(path: Path, metadata: dict[str, Any]) -> str:
    """The precision the file's metadata records; NeuroLocError (one line) for an unknown one."""
    stored = metadata.get("precision")
    if stored not in PRECISIONS:
        raise NeuroLocError(
            f"{path}: metadata precision {stored!r} is not one of {', '.join(PRECISIONS)} (not a file to run)"
        )
    return str(stored)


def run_precision(
    path: Path, requested: str, stored: str, *, castable: bool, cpu: CpuInfo
) -> tuple[str, str | None]:
    """(the precision to run, why it differs from the request or None).

    `castable`: the file is an unfrozen TorchScript file, whose weights can be cast at load.
    """
    check_precision(requested)
    if requested == AS_STORED:
        return stored, None
    if requested == AUTO:
        if stored == "bf16" and not cpu.native_bf16:
            if castable:
                return "fp32", None
            return stored, (
                f"{path.name} is a frozen bf16 file and this CPU ({cpu.describe()}) has no native bf16: "
                "it runs emulated, several times slower than fp32 (export it with --precision fp32)"
            )
        return stored, None
    if requested != stored and (not castable or stored == "int8"):
        kind = "an ONNX" if is_onnx_path(path) else "a frozen TorchScript"
        raise NeuroLocError(
            f"{path}: precision {requested} asked for, but this is {kind} file in {stored}, whose weights "
            f"cannot be cast at load (use precision auto or as-stored, or export it in {requested})"
        )
    return requested, None


def cast_torchscript(module: torch.jit.ScriptModule, precision: str) -> torch.jit.ScriptModule:
    """An unfrozen NeuroLoc module with its network in `precision` (fp32 or bf16), then frozen.

    The module's `bf16` attribute (read by its forward, neuroloc_ros.model.exported) follows; so does
    `channels_last` where the file has it. bf16 keeps the Hebbian storage in float32, as the export
    does. `set_online_memory` is preserved through freezing, so the storage stays writable.
    """
    import torch

    bf16 = precision == "bf16"
    module.bf16 = bf16
    net = module.net
    if bf16:
        net.to(dtype=torch.bfloat16, memory_format=torch.channels_last)
        hebbian = getattr(net, "hebbian", None)
        if isinstance(hebbian, torch.nn.Module):
            hebbian.float()
    else:
        net.float()
        if hasattr(module, "channels_last"):
            module.channels_last = True
            net.to(memory_format=torch.channels_last)
    preserved = [ONLINE_MEMORY_METHOD] if hasattr(module, ONLINE_MEMORY_METHOD) else []
    frozen: torch.jit.ScriptModule = torch.jit.freeze(module.eval(), preserved_attrs=preserved)
    return frozen


def median_ms(run: Callable[[], object], runs: int = PROBE_RUNS) -> float:
    """Median milliseconds of `runs` calls of `run`, after one warm-up call."""
    return medians_ms([run], runs)[0]


def medians_ms(calls: Sequence[Callable[[], object]], runs: int = PROBE_RUNS) -> list[float]:
    """Median milliseconds of each of `calls`, timed in alternation over `runs` rounds after a warm-up one.

    Alternation lets a change in the machine's load favour none of them.
    """
    for call in calls:
        call()
    times: list[list[float]] = [[] for _ in calls]
    for _ in range(runs):
        for call, kept in zip(calls, times, strict=True):
            start = time.perf_counter()
            call()
            kept.append(time.perf_counter() - start)
    return [1e3 * sorted(kept)[len(kept) // 2] for kept in times]


def thread_candidates(cores: int) -> list[int]:
    """1, 2, 4, ... below the core count, and the core count itself."""
    candidates, n = [], 1
    while n < cores:
        candidates.append(n)
        n *= 2
    return [*candidates, max(cores, 1)]


def probe_threads(
    run: Callable[[], object], cores: int, apply: Callable[[int], None] | None = None
) -> tuple[int, dict[int, float]]:
    """(the thread count to use, median ms per candidate): the fewest within THREAD_MARGIN of the fastest.

    `apply` sets a thread count for `run` (default: torch's); it is left at the chosen one.
    """
    import torch

    apply = apply or torch.set_num_threads
    timings = {}
    for threads in thread_candidates(cores):
        apply(threads)
        timings[threads] = median_ms(run)
    fastest = min(timings.values())
    chosen = min(n for n, ms in timings.items() if ms <= fastest * (1.0 + THREAD_MARGIN))
    apply(chosen)
    return chosen, timings
