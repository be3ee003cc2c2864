"""The model the node serves: loaded through Localizer, test-run once before it may serve."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from msg_adapters.camera import PinholeCamera
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.inference import Localizer
from neuroloc_ros.node.params import NodeSettings

__all__ = ["ServingModel", "load_model"]


@dataclass(frozen=True)
class ServingModel:
    """A loaded model and the file it came from."""

    localizer: Localizer
    path: str

    @property
    def camera(self) -> PinholeCamera | None:
        """The camera the model was trained with (None: not recorded)."""
        return self.localizer.camera

    @property
    def has_uncertainty(self) -> bool:
        """The file's outputs include a calibrated per-frame covariance and confidence."""
        return bool(self.localizer.metadata.get("uncertainty"))


def load_model(settings: NodeSettings) -> ServingModel:
    """Load settings.model_path on settings.device and run it once; NeuroLocError if it fails."""
    device = settings.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    localizer = Localizer(settings.model_path, device=device, num_threads=settings.num_threads or None)
    size = localizer.input_size
    localizer.set_online_memory(False)
    try:
        localizer.predict(np.zeros((size, size, 3), np.uint8))
    except Exception as exc:  # any failure of a test run means the file cannot serve
        raise NeuroLocError(f"{settings.model_path}: test inference failed ({first_line(exc)})") from None
    localizer.set_online_memory(settings.online_memory)
    return ServingModel(localizer, settings.model_path)
