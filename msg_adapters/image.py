"""sensor_msgs Image / CompressedImage fields <-> (H, W, 3) uint8 RGB arrays (numpy + OpenCV).

Conventions, as cv_bridge reads them:
- `8UC1` is `mono8`; `8UC3` is three channels in OpenCV order, that is `bgr8`.
- `mono16` maps to 8 bit by keeping the high byte (value >> 8), so 0..65535 becomes 0..255;
  `rgb_to_image` writes gray * 257 (little-endian), which maps back exactly.
- Gray output replicates the one channel; gray input from RGB uses OpenCV's BT.601 weights.
- Bayer images are demosaiced with OpenCV's bilinear method; ROS `bayer_rggb8` is OpenCV's
  `BayerBG` (OpenCV names the pattern by the second row's two middle pixels).

Decoding limits (image bombs): sizes are checked against `ImageLimits` before any pixel memory is
allocated. Compressed images are sized from their header (PNG IHDR, JPEG SOFn) and must be
structurally complete (PNG ends with IEND, JPEG with EOI, trailing 0x00 padding allowed); data
too short for the pixels its header declares is refused as corrupt (libjpeg would only warn
"Corrupt JPEG data" and decode gray filler).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol, cast

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_LIMITS",
    "ENCODINGS",
    "Buffer",
    "CompressedImageFields",
    "Image",
    "ImageConversionError",
    "ImageFields",
    "ImageLimits",
    "check_size",
    "compressed_size",
    "compressed_to_rgb",
    "image_to_rgb",
    "message_to_rgb",
    "rgb_to_compressed",
    "rgb_to_image",
]

Image = NDArray[np.uint8]
Buffer = bytes | bytearray | memoryview | np.ndarray


class ImageLimits(NamedTuple):
    """The largest image a conversion accepts: width x height, and long side / short side."""

    max_pixels: int = 16_000_000
    max_aspect_ratio: float = 10.0


DEFAULT_LIMITS = ImageLimits()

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


def check_size(width: int, height: int, limits: ImageLimits = DEFAULT_LIMITS) -> None:
    """Raise ImageConversionError unless a width x height image is non-empty and within `limits`."""
    if limits.max_pixels < 1 or limits.max_aspect_ratio < 1.0:
        raise ValueError(f"invalid {limits!r}: max_pixels must be >= 1 and max_aspect_ratio >= 1")
    if height <= 0 or width <= 0:
        raise ImageConversionError(f"image size {width}x{height} is empty")
    pixels = width * height
    if pixels > limits.max_pixels:
        raise ImageConversionError(
            f"image {width}x{height} ({pixels / 1e6:.1f} MP) exceeds max_image_pixels {limits.max_pixels}"
        )
    ratio = max(width, height) / min(width, height)
    if ratio > limits.max_aspect_ratio:
        shown = next(
            (t for t in (f"{ratio:.{n}f}" for n in range(1, 7)) if float(t) > limits.max_aspect_ratio),
            repr(ratio),
        )
        raise ImageConversionError(
            f"image {width}x{height} has aspect ratio {shown}, "
            f"above the maximum {float(limits.max_aspect_ratio)!r}"
        )


def _as_bytes(data: Buffer) -> NDArray[np.uint8]:
    """A flat uint8 view of any buffer (bytes, array.array, memoryview, ndarray); no copy if possible."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    return np.frombuffer(data, dtype=np.uint8)


def image_to_rgb(  # noqa: PLR0917 (the Image message's fields, in its order)
    encoding: str,
    height: int,
    width: int,
    step: int,
    is_bigendian: bool | int,
    data: Buffer,
    *,
    limits: ImageLimits = DEFAULT_LIMITS,
) -> Image:
    """A new contiguous (height, width, 3) uint8 RGB array from sensor_msgs/Image fields.

    Raises ImageConversionError for an unsupported encoding, an empty image or one beyond `limits`
    (see check_size), a step smaller than width x bytes per pixel, or data whose length is not
    height x step.
    """
    channels, depth = _check_encoding(encoding)
    check_size(width, height, limits)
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
        return cast(Image, cv2.cvtColor(np.ascontiguousarray(high), cv2.COLOR_GRAY2RGB))
    pixels = rows.reshape(height, width, channels) if channels > 1 else rows
    if encoding == "rgb8":
        return pixels.copy()
    if encoding.startswith("bayer_"):
        # Demosaicing reads neighbours across rows, so give OpenCV contiguous rows.
        pixels = np.ascontiguousarray(pixels)
    return cast(Image, cv2.cvtColor(pixels, _TO_RGB[encoding]))


def rgb_to_image(rgb: Image, encoding: str = "rgb8") -> tuple[int, bytes]:
    """(step, data) of a sensor_msgs/Image holding `rgb` (H, W, 3 uint8) in `encoding`, unpadded.

    mono16 is written little-endian (is_bigendian = 0); Bayer encodings sample the pattern.
    """
    channels, depth = _check_encoding(encoding)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ImageConversionError(f"expected an (H, W, 3) uint8 array, got {rgb.shape} {rgb.dtype}")
    rgb = np.ascontiguousarray(rgb)
    out: NDArray[np.uint8] | NDArray[np.uint16]
    if encoding == "rgb8":
        out = rgb
    elif encoding in _BAYER_CELL:
        out = np.empty(rgb.shape[:2], dtype=np.uint8)
        cell = _BAYER_CELL[encoding]
        for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            out[dy::2, dx::2] = rgb[dy::2, dx::2, cell[k]]
    else:
        gray = cast(Image, cv2.cvtColor(rgb, _FROM_RGB[encoding]))
        out = gray.astype("<u2") * np.uint16(257) if encoding == "mono16" else gray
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


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# PNG colour type -> samples per pixel.
_PNG_SAMPLES: dict[int, int] = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
# Deflate codes at best 258 bytes in 2 bits (a 1-bit length code and a 1-bit distance code).
_DEFLATE_MAX_RATIO = 1032
# SOFn markers: C0..CF except DHT (C4), JPG (C8) and DAC (CC).
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Huffman-coded SOFn that libjpeg decodes (baseline, extended, progressive, lossless).
_JPEG_HUFFMAN_SOF = frozenset((0xC0, 0xC1, 0xC2, 0xC3))
_JPEG_SEQUENTIAL_SOF = frozenset((0xC0, 0xC1))
# Markers without a length field: TEM and RST0..RST7.
_JPEG_STANDALONE = frozenset((0x01, *range(0xD0, 0xD8)))


class _Header(NamedTuple):
    width: int
    height: int
    min_bytes: int  # the fewest bytes that can hold the declared image (0: no bound)


def _png_header(buf: memoryview) -> _Header:
    if bytes(buf[:8]) != _PNG_SIGNATURE:
        raise ImageConversionError(f"not png data: no PNG signature (starts with {bytes(buf[:8]).hex()})")
    if buf.nbytes < 33:
        raise ImageConversionError(f"truncated png header: {buf.nbytes} bytes, an IHDR needs 33")
    length = int.from_bytes(buf[8:12], "big")
    if bytes(buf[12:16]) != b"IHDR" or length != 13:
        raise ImageConversionError("invalid png header: the first chunk is not a 13-byte IHDR")
    width = int.from_bytes(buf[16:20], "big")
    height = int.from_bytes(buf[20:24], "big")
    depth, colour = buf[24], buf[25]
    if colour not in _PNG_SAMPLES or depth not in {1, 2, 4, 8, 16}:
        raise ImageConversionError(f"invalid png header: bit depth {depth}, colour type {colour}")
    raw_bits = width * height * _PNG_SAMPLES[colour] * depth
    return _Header(width, height, raw_bits // 8 // _DEFLATE_MAX_RATIO)


def _jpeg_frame(buf: memoryview, marker: int, at: int, length: int) -> _Header:
    """The header of the SOFn segment whose length field starts at `at`."""
    if at + length > buf.nbytes:
        raise ImageConversionError("truncated jpeg header: the SOF segment is cut off")
    components = buf[at + 7] if length >= 8 else 0
    if components == 0 or length != 8 + 3 * components:
        raise ImageConversionError(f"invalid jpeg header: SOF segment of {length} bytes")
    height = int.from_bytes(buf[at + 3 : at + 5], "big")
    width = int.from_bytes(buf[at + 5 : at + 7], "big")
    if height == 0:
        raise ImageConversionError("unsupported jpeg: height 0 in the SOF marker (set by a later DNL)")
    sampling = [(buf[at + 9 + 3 * k] >> 4, buf[at + 9 + 3 * k] & 15) for k in range(components)]
    if any(not (1 <= h <= 4 and 1 <= v <= 4) for h, v in sampling):
        raise ImageConversionError(f"invalid jpeg header: sampling factors {sampling}")
    if marker not in _JPEG_HUFFMAN_SOF:
        return _Header(width, height, 0)
    h_max = max(h for h, _ in sampling)
    v_max = max(v for _, v in sampling)
    blocks = [
        math.ceil(math.ceil(width * h / h_max) / 8) * math.ceil(math.ceil(height * v / v_max) / 8)
        for h, v in sampling
    ]
    # Huffman coding spends at least one bit per code. A sequential frame codes every block of
    # every component with a DC code and an AC code (EOB at least); a progressive or lossless one
    # at least one bit per block of one component.
    bits = 2 * sum(blocks) if marker in _JPEG_SEQUENTIAL_SOF else min(blocks)
    return _Header(width, height, bits // 8)


def _jpeg_header(buf: memoryview) -> _Header:
    if bytes(buf[:2]) != b"\xff\xd8":
        raise ImageConversionError(f"not jpeg data: no SOI marker (starts with {bytes(buf[:8]).hex()})")
    i, n = 2, buf.nbytes
    while True:
        if i >= n:
            raise ImageConversionError("truncated jpeg header: no SOF marker")
        if buf[i] != 0xFF:
            raise ImageConversionError(f"invalid jpeg header: byte {i} is 0x{buf[i]:02x}, not a marker")
        while i < n and buf[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            raise ImageConversionError("truncated jpeg header: no SOF marker")
        marker = buf[i]
        i += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in {0x00, 0xD8, 0xD9, 0xDA}:
            name = {0x00: "a stuffed 0x00", 0xD8: "a second SOI", 0xD9: "EOI", 0xDA: "SOS"}[marker]
            raise ImageConversionError(f"invalid jpeg header: {name} at byte {i - 2} before any SOF")
        if i + 2 > n:
            raise ImageConversionError("truncated jpeg header: no SOF marker")
        length = int.from_bytes(buf[i : i + 2], "big")
        if length < 2:
            raise ImageConversionError(f"invalid jpeg header: marker 0x{marker:02x} has length {length}")
        if marker in _JPEG_SOF:
            return _jpeg_frame(buf, marker, i, length)
        i += length


def _header(kind: str, buf: NDArray[np.uint8]) -> _Header:
    view = memoryview(buf.data)
    return _png_header(view) if kind == "png" else _jpeg_header(view)


def compressed_size(fmt: str, data: Buffer) -> tuple[int, int]:
    """(width, height) of CompressedImage data, read from its header without decoding.

    PNG: the IHDR chunk; JPEG: the first SOFn marker. Raises ImageConversionError naming the
    problem for data that is not of the format's kind or whose header cannot be parsed.
    """
    header = _header(_compressed_kind(fmt), _as_bytes(data))
    return header.width, header.height


def _without_padding(buf: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """`buf` less trailing 0x00 bytes, which some drivers append (searched from the end in chunks)."""
    end = buf.size
    while end > 0:
        start = max(0, end - 4096)
        nonzero = np.flatnonzero(buf[start:end])
        if nonzero.size:
            return buf[: start + int(nonzero[-1]) + 1]
        end = start
    return buf[:0]


def compressed_to_rgb(fmt: str, data: Buffer, limits: ImageLimits = DEFAULT_LIMITS) -> Image:
    """A (H, W, 3) uint8 RGB array from sensor_msgs/CompressedImage fields (JPEG or PNG).

    Before decoding, the header's size must pass check_size(limits), and the data must be whole:
    a PNG ends with IEND, a JPEG with EOI (trailing 0x00 bytes are ignored), and either must be
    long enough to code the pixels it declares. Raises ImageConversionError otherwise, or when the
    data cannot be decoded to the header's size.
    """
    kind = _compressed_kind(fmt)
    buf = _as_bytes(data)
    if buf.size == 0:
        raise ImageConversionError(f"empty {kind} data")
    try:
        header = _header(kind, buf)
    except ImageConversionError as exc:
        raise ImageConversionError(f"could not decode {buf.size} bytes of {kind} data: {exc}") from None
    check_size(header.width, header.height, limits)
    buf = _without_padding(buf)
    if kind == "png" and bytes(buf[-12:]) != _PNG_IEND:
        raise ImageConversionError("png data is truncated: it does not end with an IEND chunk")
    if kind == "jpeg" and bytes(buf[-2:]) != b"\xff\xd9":
        raise ImageConversionError("jpeg data is truncated: no end-of-image marker (FFD9) at the end")
    if buf.size < header.min_bytes:
        raise ImageConversionError(
            f"{kind} data is truncated or corrupt: {buf.size} bytes cannot hold the "
            f"{header.width}x{header.height} image its header declares (at least {header.min_bytes})"
        )
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageConversionError(f"could not decode {buf.size} bytes of {kind} data")
    # OpenCV applies EXIF orientation, which may swap the sides.
    if bgr.shape[:2] not in {(header.height, header.width), (header.width, header.height)}:
        raise ImageConversionError(
            f"{kind} decoded to {bgr.shape[1]}x{bgr.shape[0]}, "
            f"not the {header.width}x{header.height} of its header"
        )
    return cast(Image, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=bgr))


class ImageFields(Protocol):
    """The sensor_msgs/Image fields read here (rclpy's message and rosbags' typestore one alike)."""

    encoding: str
    height: int
    width: int
    step: int
    is_bigendian: int
    data: Buffer


class CompressedImageFields(Protocol):
    """The sensor_msgs/CompressedImage fields read here."""

    format: str
    data: Buffer


def message_to_rgb(msg: ImageFields | CompressedImageFields, limits: ImageLimits = DEFAULT_LIMITS) -> Image:
    """The RGB image of an Image or CompressedImage message (told apart by their fields)."""
    if hasattr(msg, "encoding"):
        raw = cast(ImageFields, msg)
        return image_to_rgb(
            raw.encoding, raw.height, raw.width, raw.step, raw.is_bigendian, raw.data, limits=limits
        )
    return compressed_to_rgb(msg.format, msg.data, limits)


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
