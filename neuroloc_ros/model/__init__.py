"""The NeuroLoc network in pure torch (no ROS): encoder, Hebbian storage, attention, grid, loss.

Names are resolved on first use (PEP 562), so importing `neuroloc_ros.model.config` for the CLI
does not import torch.
"""

import importlib
from typing import Any

_WHERE = {
    "BACKBONES": "config",
    "VARIANTS": "config",
    "ModelConfig": "config",
    "GridSpec": "grid",  # defined in neuroloc_ros.gridspec (numpy)
    "NeuroLocLoss": "loss",
    "NeuroLocNet": "network",
    "build_model": "network",
    "load_backbone_weights": "network",
}
__all__ = list(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
