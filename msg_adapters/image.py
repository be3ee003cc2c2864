"""sensor_msgs Image / CompressedImage fields <-> (H, W, 3) uint8 RGB arrays (numpy + OpenCV).

Conventions, as cv_bridge reads them:
- `8UC1` is `mono8`; `8UC3` is three channels in OpenCV order, that is `bgr8`.
- `mono16` maps to 8 bit by keeping the high byte (value >> 8), so 0..65535 becomes 0..255;
  `rgb_to_image` writes gray * 257 (little-endian), which maps back exactly.
- Gray output replicates the one channel; gray input from RGB uses OpenCV's BT.601 weights.
- Bayer images are demosaiced with OpenCV's bilinear method; ROS `bayer_rggb8` is OpenCV's
  `BayerBG` (OpenCV names the pattern by the second row's two middle pixels).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]
Buffer = bytes | bytearray | memoryview | np.ndarray

ENCODINGS: tuple[str, ...] = (
    "rgb8",
    "bgr8",
    "rgba8",
    "bgra8",
    "mono8",
    "mono16",
    "8UC1",
    "8UC3",
    "bayer_rggb8",
    "bayer_bggr8",
    "bayer_gbrg8",
    "bayer_grbg8",
)

# encoding -> (channels, bytes per channel)
_LAYOUT: dict[str, tuple[int, int]] = {
    "rgb8": (3, 1),
    "bgr8": (3, 1),
    "rgba8": (4, 1),
    "bgra8": (4, 1),
    "mono8": (1, 1),
    "mono16": (1, 2),
    "8UC1": (1, 1),
    "8UC3": (3, 1),
    "bayer_rggb8": (1, 1),
    "bayer_bggr8": (1, 1),
    "bayer_gbrg8": (1, 1),
    "bayer_grbg8": (1, 1),
}

_TO_RGB: dict[str, int] = {
    "bgr8": cv2.COLOR_BGR2RGB,
    "8UC3": cv2.COLOR_BGR2RGB,
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    "mono8": cv2.COLOR_GRAY2RGB,
    "8UC1": cv2.COLOR_GRAY2RGB,
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}

_FROM_RGB: dict[str, int] = {
    "bgr8": cv2.COLOR_RGB2BGR,
    "8UC3": cv2.COLOR_RGB2BGR,
    "rgba8": cv2.COLOR_RGB2RGBA,
    "bgra8": cv2.COLOR_RGB2BGRA,
    "mono8": cv2.COLOR_RGB2GRAY,
    "8UC1": cv2.COLOR_RGB2GRAY,
    "mono16": cv2.COLOR_RGB2GRAY,
}

# Bayer pattern -> RGB channel of the 2x2 cell's pixels (0,0), (0,1), (1,0), (1,1).
_BAYER_CELL: dict[str, tuple[int, int, int, int]] = {
    "bayer_rggb8": (0, 1, 1, 2),
    "bayer_bggr8": (2, 1, 1, 0),
    "bayer_gbrg8": (1, 2, 0, 1),
    "bayer_grbg8": (1, 0, 2, 1),
}


class ImageConversionError(ValueError):
    """An image message whose fields cannot be read as an image; the message names the problem."""


def _check_encoding(encoding: str) -> tuple[int, int]:
    try:
        return _LAYOUT[encoding]
    except KeyError:
        raise ImageConversionError(
            f"unsupported encoding {encoding!r} (supported: {', '.join(ENCODINGS)})"
        ) from None


def _as_bytes(data: Buffer) -> NDArray[np.uint8]:
    """A flat uint8 view of any buffer (bytes, array.array, memoryview, ndarray); no copy if possible."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    return np.frombuffer(data, dtype=np.uint8)


def image_to_rgb(  # noqa: PLR0917 (the Image message's fields, in its order)
    encoding: str, height: int, width: int, step: int, is_bigendian: bool | int, data: Buffer
) -> Image:
    """A new contiguous (height, width, 3) uint8 RGB array from sensor_msgs/Image fields.

    Raises ImageConversionError for an unsupported encoding, a zero-sized image, a step smaller
    than width x bytes per pixel, or data whose length is not height x step.
    """
    channels, depth = _check_encoding(encoding)
    if height <= 0 or width <= 0:
        raise ImageConversionError(f"image size {width}x{height} is empty")
    row_bytes = width * channels * depth
    if step < row_bytes:
        raise ImageConversionError(
            f"step {step} is smaller than width {width} x {channels * depth} bytes per pixel"
        )
    buf = _as_bytes(data)
    if buf.size != height * step:
        raise ImageConversionError(f"data length {buf.size} does not fit height {height} x step {step}")
    rows = buf.reshape(height, step)[:, :row_bytes]
    if encoding == "mono16":
        high = rows[:, 0::2] if is_bigendian else rows[:, 1::2]
        return cv2.cvtColor(np.ascontiguousarray(high), cv2.COLOR_GRAY2RGB)
    pixels = rows.reshape(height, width, channels) if channels > 1 else rows
    if encoding == "rgb8":
        return pixels.copy()
    if encoding.startswith("bayer_"):
        # Demosaicing reads neighbours across rows, so give OpenCV contiguous rows.
        pixels = np.ascontiguousarray(pixels)
    return cv2.cvtColor(pixels, _TO_RGB[encoding])


def rgb_to_image(rgb: Image, encoding: str = "rgb8") -> tuple[int, bytes]:
    """(step, data) of a sensor_msgs/Image holding `rgb` (H, W, 3 uint8) in `encoding`, unpadded.

    mono16 is written little-endian (is_bigendian = 0); Bayer encodings sample the pattern.
    """
    channels, depth = _check_encoding(encoding)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ImageConversionError(f"expected an (H, W, 3) uint8 array, got {rgb.shape} {rgb.dtype}")
    rgb = np.ascontiguousarray(rgb)
    if encoding == "rgb8":
        out = rgb
    elif encoding in _BAYER_CELL:
        out = np.empty(rgb.shape[:2], dtype=np.uint8)
        cell = _BAYER_CELL[encoding]
        for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            out[dy::2, dx::2] = rgb[dy::2, dx::2, cell[k]]
    else:
        out = cv2.cvtColor(rgb, _FROM_RGB[encoding])
        if encoding == "mono16":
            out = out.astype("<u2") * np.uint16(257)
    return rgb.shape[1] * channels * depth, out.tobytes()


def _compressed_kind(fmt: str) -> str:
    """'jpeg' or 'png' from a CompressedImage format string such as 'rgb8; jpeg compressed bgr8'."""
    lowered = fmt.lower()
    if "compresseddepth" in lowered:
        raise ImageConversionError(f"unsupported compressed format {fmt!r} (depth images)")
    if "jpeg" in lowered or "jpg" in lowered:
        return "jpeg"
    if "png" in lowered:
        return "png"
    raise ImageConversionError(f"unsupported compressed format {fmt!r} (expected jpeg or png)")


def compressed_to_rgb(fmt: str, data: Buffer) -> Image:
    """A (H, W, 3) uint8 RGB array from sensor_msgs/CompressedImage fields (JPEG or PNG)."""
    kind = _compressed_kind(fmt)
    buf = _as_bytes(data)
    if buf.size == 0:
        raise ImageConversionError(f"empty {kind} data")
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageConversionError(f"could not decode {buf.size} bytes of {kind} data")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def rgb_to_compressed(rgb: Image, fmt: str = "jpeg", quality: int = 90) -> tuple[str, bytes]:
    """(format, data) of a sensor_msgs/CompressedImage holding `rgb`; `quality` applies to JPEG.

    The format string is the one image_transport writes for an rgb8 source, e.g.
    'rgb8; jpeg compressed bgr8'.
    """
    kind = _compressed_kind(fmt)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ImageConversionError(f"expected an (H, W, 3) uint8 array, got {rgb.shape} {rgb.dtype}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if kind == "jpeg" else []
    ok, encoded = cv2.imencode(
        f".{'jpg' if kind == 'jpeg' else 'png'}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params
    )
    if not ok:
        raise ImageConversionError(f"OpenCV could not encode a {rgb.shape} image as {kind}")
    return f"rgb8; {kind} compressed bgr8", encoded.tobytes()
