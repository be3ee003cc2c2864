import array
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.image import (
    ENCODINGS,
    ImageConversionError,
    compressed_to_rgb,
    image_to_rgb,
    rgb_to_compressed,
    rgb_to_image,
)

BAYER = [e for e in ENCODINGS if e.startswith("bayer_")]
GRAY = ("mono8", "8UC1", "mono16")
EXACT = ("rgb8", "bgr8", "rgba8", "bgra8", "8UC3")


def random_rgb(h: int = 12, w: int = 10, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def gray_rgb(h: int = 12, w: int = 10, seed: int = 0) -> np.ndarray:
    g = np.random.default_rng(seed).integers(0, 256, (h, w, 1), dtype=np.uint8)
    return np.repeat(g, 3, axis=2)


@pytest.mark.parametrize("encoding", EXACT)
def test_colour_encodings_round_trip_exactly(encoding):
    rgb = random_rgb()
    step, data = rgb_to_image(rgb, encoding)
    out = image_to_rgb(encoding, 12, 10, step, False, data)
    assert out.shape == (12, 10, 3)
    assert out.dtype == np.uint8
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb)


def test_channel_order_is_honoured():
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[..., 0] = 200  # pure red
    _, bgr = rgb_to_image(rgb, "bgr8")
    assert bgr[:3] == bytes([0, 0, 200])
    _, rgba = rgb_to_image(rgb, "rgba8")
    assert rgba[:4] == bytes([200, 0, 0, 255])
    # 8UC3 is read like cv_bridge reads it: OpenCV's BGR order.
    np.testing.assert_array_equal(image_to_rgb("8UC3", 2, 2, 6, 0, bgr), rgb)


@pytest.mark.parametrize("encoding", GRAY)
def test_gray_encodings_round_trip_gray_images(encoding):
    rgb = gray_rgb()
    step, data = rgb_to_image(rgb, encoding)
    np.testing.assert_array_equal(image_to_rgb(encoding, 12, 10, step, 0, data), rgb)


def test_mono16_keeps_the_high_byte_in_either_byte_order():
    values = np.array([[0, 255, 256, 65535]], dtype=np.uint16)
    expected = np.repeat((values >> 8).astype(np.uint8)[..., None], 3, axis=2)
    little = values.astype("<u2").tobytes()
    big = values.astype(">u2").tobytes()
    np.testing.assert_array_equal(image_to_rgb("mono16", 1, 4, 8, False, little), expected)
    np.testing.assert_array_equal(image_to_rgb("mono16", 1, 4, 8, True, big), expected)
    assert not np.array_equal(image_to_rgb("mono16", 1, 4, 8, True, little), expected)


@pytest.mark.parametrize("encoding", BAYER)
def test_bayer_demosaics_to_the_right_colours(encoding):
    for channel in range(3):
        rgb = np.zeros((8, 8, 3), np.uint8)
        rgb[..., channel] = 180
        rgb[..., (channel + 1) % 3] = 40
        step, data = rgb_to_image(rgb, encoding)
        assert step == 8
        np.testing.assert_array_equal(image_to_rgb(encoding, 8, 8, step, 0, data), rgb)


@pytest.mark.parametrize("encoding", BAYER)
def test_bayer_of_a_smooth_image_is_close(encoding):
    y, x = np.mgrid[0:32, 0:32]
    rgb = np.stack([x * 6, y * 6, (x + y) * 3], axis=-1).astype(np.uint8)
    step, data = rgb_to_image(rgb, encoding)
    out = image_to_rgb(encoding, 32, 32, step, 0, data).astype(int)
    assert np.abs(out - rgb.astype(int))[2:-2, 2:-2].max() <= 2


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_row_padding_is_ignored(encoding):
    rgb = gray_rgb() if encoding in GRAY else random_rgb()
    step, data = rgb_to_image(rgb, encoding)
    rows = np.frombuffer(data, np.uint8).reshape(12, step)
    padded = np.concatenate([rows, np.full((12, 7), 99, np.uint8)], axis=1)
    unpadded = image_to_rgb(encoding, 12, 10, step, 0, data)
    np.testing.assert_array_equal(image_to_rgb(encoding, 12, 10, step + 7, 0, padded.tobytes()), unpadded)


@pytest.mark.parametrize(
    "data", [bytearray, memoryview, lambda b: array.array("B", b), lambda b: np.frombuffer(b, np.uint8)]
)
def test_buffer_types(data):
    rgb = random_rgb()
    step, raw = rgb_to_image(rgb, "rgb8")
    np.testing.assert_array_equal(image_to_rgb("rgb8", 12, 10, step, 0, data(raw)), rgb)


def test_output_is_writable_even_from_bytes():
    step, raw = rgb_to_image(random_rgb(), "rgb8")
    out = image_to_rgb("rgb8", 12, 10, step, 0, raw)
    out[0, 0] = 1  # would raise on a read-only view of `raw`


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("yuv422", 2, 2, 4, 0, bytes(8)), "unsupported encoding 'yuv422'"),
        (("rgb8", 2, 2, 6, 0, bytes(11)), "data length 11 does not fit height 2 x step 6"),
        (("rgb8", 2, 2, 6, 0, bytes(13)), "data length 13 does not fit height 2 x step 6"),
        (("rgb8", 2, 2, 5, 0, bytes(10)), "step 5 is smaller than width 2 x 3 bytes per pixel"),
        (("mono16", 2, 2, 3, 0, bytes(6)), "step 3 is smaller than width 2 x 2 bytes per pixel"),
        (("mono8", 0, 2, 2, 0, b""), "image size 2x0 is empty"),
    ],
)
def test_bad_fields_raise_one_line_errors(args, message):
    with pytest.raises(ImageConversionError, match=message) as info:
        image_to_rgb(*args)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, ValueError)


def test_rgb_to_image_rejects_non_rgb_arrays():
    with pytest.raises(ImageConversionError, match="expected an"):
        rgb_to_image(np.zeros((4, 4), np.uint8))
    with pytest.raises(ImageConversionError, match="unsupported encoding"):
        rgb_to_image(random_rgb(), "rgb16")


def test_png_round_trips_exactly():
    rgb = random_rgb(20, 30)
    fmt, data = rgb_to_compressed(rgb, "png")
    assert fmt == "rgb8; png compressed bgr8"
    np.testing.assert_array_equal(compressed_to_rgb(fmt, data), rgb)


@pytest.mark.parametrize("fmt", ["jpeg", "rgb8; jpeg compressed bgr8", "bgr8; jpeg compressed bgr8", "jpg"])
def test_jpeg_formats_decode_close(fmt):
    y, x = np.mgrid[0:48, 0:64]
    rgb = np.stack([x * 4, y * 5, np.full_like(x, 128)], axis=-1).astype(np.uint8)
    _, data = rgb_to_compressed(rgb, "jpeg", quality=95)
    out = compressed_to_rgb(fmt, data)
    assert out.shape == (48, 64, 3)
    assert np.abs(out.astype(int) - rgb.astype(int)).mean() < 3


def test_compressed_matches_opencv_decoding_of_a_real_jpeg():
    path = Path(__file__).resolve().parents[2] / "shared/data/7scenes-sample/stairs/seq-01"
    jpg = sorted(path.glob("*.color.jpg"))[0]
    expected = cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(compressed_to_rgb("jpeg", jpg.read_bytes()), expected)


@pytest.mark.parametrize(
    ("fmt", "data", "message"),
    [
        ("tiff", b"abc", "unsupported compressed format 'tiff'"),
        ("16UC1; compressedDepth png", b"abc", "depth images"),
        ("jpeg", b"", "empty jpeg data"),
        ("png", b"not a png at all", "could not decode 16 bytes of png data"),
    ],
)
def test_bad_compressed_data_raises(fmt, data, message):
    with pytest.raises(ImageConversionError, match=message):
        compressed_to_rgb(fmt, data)
