"""The machine a benchmark ran on: every bench JSON carries it under "machine".

CPU model, core count, machine type, torch's capability string and the bf16 / AMX / VNNI flags
(neuroloc_ros.modelfile.cpu), so that a figure is never read as holding on another kind of CPU.
"""

from __future__ import annotations

import json
from typing import Any

from neuroloc_ros.modelfile.cpu import cpu_info

__all__ = ["bench_json", "machine"]


def machine() -> dict[str, Any]:
    """The "machine" entry of a bench JSON."""
    return cpu_info().to_json()


def bench_json(result: dict[str, Any], indent: int | None = None) -> str:
    """`result` with its "machine", as the JSON line (or block, with `indent`) a benchmark prints."""
    return json.dumps({**result, "machine": machine()}, indent=indent)
