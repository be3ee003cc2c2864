"""The camera contract: the live camera_info against the camera the model was trained with.

The node keeps the newest usable CameraInfo; each frame is then passed as it is (intrinsics within
`intrinsics_tolerance`, or no camera to compare), warped to the training camera
(`adapt_intrinsics`), or passed with an ERROR status. A CameraInfo whose warp to the training camera
would move a corner of the image by more than the image's width (MAX_CORNER_SHIFT) is ignored like
one that describes no camera. Shared by the node and the bag tools.
"""

from __future__ import annotations

import functools
import threading
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import (
    CameraInfoError,
    CameraInfoFields,
    PinholeCamera,
    camera_difference,
    warp_to_camera,
)

__all__ = ["MAX_CORNER_SHIFT", "CameraContract", "CameraVerdict"]

# The largest warp used: a corner of the image moved by the image's width lands beyond the image.
MAX_CORNER_SHIFT = 1.0


@functools.lru_cache(maxsize=8)
def _difference(live: PinholeCamera, training: PinholeCamera) -> float:
    """camera_difference, once per pair of cameras rather than once per frame."""
    return camera_difference(live, training)


def _too_far(difference: float) -> str:
    return (
        f"the warp to the training camera would move the image's corners by {difference:.0%} of its "
        f"width, beyond the image (at most {MAX_CORNER_SHIFT:.0%})"
    )


class CameraVerdict(NamedTuple):
    """What was done to one frame, in words for /diagnostics; `error` when it is served unfit."""

    status: str
    error: bool = False


class CameraContract:
    """The newest valid live camera and the last image size, thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._live: PinholeCamera | None = None
        self._image_size: tuple[int, int] | None = None

    def update(self, msg: CameraInfoFields, training: PinholeCamera | None = None) -> str:
        """Take a CameraInfo; "" when kept, else why it was ignored (the old one stays)."""
        try:
            camera = PinholeCamera.from_info(msg)
        except CameraInfoError as exc:
            return str(exc)
        if training is not None and (difference := _difference(camera, training)) > MAX_CORNER_SHIFT:
            return _too_far(difference)
        with self._lock:
            if self._image_size is not None and self._image_size != (camera.width, camera.height):
                w, h = self._image_size
                return f"camera_info size {camera.width}x{camera.height} does not match the images' {w}x{h}"
            self._live = camera
        return ""

    @property
    def live(self) -> PinholeCamera | None:
        """The newest valid camera_info's camera (None before one arrived)."""
        with self._lock:
            return self._live

    def apply(
        self, rgb: NDArray[np.uint8], training: PinholeCamera | None, adapt: bool, tolerance: float
    ) -> tuple[NDArray[np.uint8], CameraVerdict]:
        """The frame as the model should see it, and what was done."""
        height, width = rgb.shape[:2]
        with self._lock:
            self._image_size = (width, height)
            live = self._live
        if training is None:
            return rgb, CameraVerdict("training camera unknown (the model file records none)")
        if live is None:
            return rgb, CameraVerdict("no camera_info received: intrinsics not checked")
        if (live.width, live.height) != (width, height):
            problem = f"camera_info {live.width}x{live.height} does not match the image {width}x{height}"
            return rgb, CameraVerdict(problem, error=True)
        difference = _difference(live, training)
        if difference > MAX_CORNER_SHIFT:  # kept before a model swap brought another training camera
            return rgb, CameraVerdict(_too_far(difference), error=True)
        if difference <= tolerance:
            return rgb, CameraVerdict(f"matches the training camera ({difference:.1%} of the width)")
        if adapt:
            adapted = warp_to_camera(rgb, live, training)
            return adapted, CameraVerdict(f"adapted to the training camera ({difference:.1%} of the width)")
        problem = (
            f"differs from the training camera by {difference:.1%} of the width; adapt_intrinsics is false"
        )
        return rgb, CameraVerdict(problem, error=True)
