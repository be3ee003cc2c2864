import array
import json
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

import msg_adapters.image
from msg_adapters.image import (
    DEFAULT_LIMITS,
    ENCODINGS,
    ImageConversionError,
    ImageLimits,
    check_size,
    compressed_size,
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


def test_compressed_matches_opencv_decoding_of_a_real_jpeg(sample_data: Path):
    path = sample_data / "7scenes-sample/stairs/seq-01"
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
        # The node's test of corrupt compressed input matches "could not decode".
        ("jpeg", b"\xff\xd8 definitely not a jpeg", "could not decode 24 bytes of jpeg data: invalid"),
    ],
)
def test_bad_compressed_data_raises(fmt, data, message):
    with pytest.raises(ImageConversionError, match=message):
        compressed_to_rgb(fmt, data)


# --- decoding limits (image bombs) ---------------------------------------------------------------


def encode(img: np.ndarray, ext: str, params: list[int] | None = None) -> bytes:
    ok, data = cv2.imencode(ext, img, params or [])
    assert ok
    return data.tobytes()


def small_jpeg(params: list[int] | None = None) -> bytes:
    return encode(random_rgb(48, 64), ".jpg", params)


def small_png() -> bytes:
    return encode(random_rgb(48, 64), ".png")


def with_sof_size(jpeg: bytes, width: int, height: int) -> bytes:
    """`jpeg` whose SOF0/SOF2 marker claims width x height (the entropy data is left as it is)."""
    out = bytearray(jpeg)
    at = max(out.find(b"\xff\xc0"), out.find(b"\xff\xc2"))
    assert at > 0
    out[at + 5 : at + 9] = struct.pack(">HH", height, width)
    return bytes(out)


def with_ihdr_size(png: bytes, width: int, height: int, fix_crc: bool = True) -> bytes:
    """`png` whose IHDR claims width x height, with its CRC recomputed or left wrong."""
    out = bytearray(png)
    assert out[12:16] == b"IHDR"
    out[16:24] = struct.pack(">II", width, height)
    if fix_crc:
        out[29:33] = struct.pack(">I", zlib.crc32(bytes(out[12:29])))
    return bytes(out)


@pytest.fixture(scope="module")
def png_bomb() -> bytes:
    """A real 8000x8000 all-zero PNG: a few tens of kB that decode to 192 MB of BGR (twice)."""
    data = encode(np.zeros((8000, 8000), np.uint8), ".png")
    assert len(data) < 100_000
    return data


def test_limits_defaults():
    assert ImageLimits() == DEFAULT_LIMITS == (16_000_000, 10.0)
    assert DEFAULT_LIMITS.max_pixels == 16_000_000
    assert DEFAULT_LIMITS.max_aspect_ratio == 10.0
    assert {"ImageLimits", "DEFAULT_LIMITS", "check_size", "compressed_size"} <= set(
        msg_adapters.image.__all__
    )
    assert all(hasattr(msg_adapters.image, name) for name in msg_adapters.image.__all__)


@pytest.mark.parametrize(
    ("width", "height", "limits", "message"),
    [
        (8000, 8000, DEFAULT_LIMITS, r"^image 8000x8000 \(64.0 MP\) exceeds max_image_pixels 16000000$"),
        (1, 16000, DEFAULT_LIMITS, r"^image 1x16000 has aspect ratio 16000.0, above the maximum 10.0$"),
        (1001, 100, DEFAULT_LIMITS, r"^image 1001x100 has aspect ratio 10.01, above the maximum 10.0$"),
        (20, 20, ImageLimits(max_pixels=100), r"^image 20x20 \(0.0 MP\) exceeds max_image_pixels 100$"),
        (30, 10, ImageLimits(max_aspect_ratio=2.5), "aspect ratio 3.0, above the maximum 2.5"),
        (0, 10, DEFAULT_LIMITS, "image size 0x10 is empty"),
    ],
)
def test_check_size_rejects_with_the_numbers(width, height, limits, message):
    with pytest.raises(ImageConversionError, match=message):
        check_size(width, height, limits)


@pytest.mark.parametrize(
    ("width", "height", "limits"),
    [(4000, 4000, DEFAULT_LIMITS), (1000, 100, DEFAULT_LIMITS), (10, 10, ImageLimits(max_pixels=100))],
)
def test_check_size_accepts_sizes_at_the_limits(width, height, limits):
    check_size(width, height, limits)


def test_check_size_refuses_nonsense_limits():
    with pytest.raises(ValueError, match="max_aspect_ratio"):
        check_size(10, 10, ImageLimits(max_aspect_ratio=0.5))
    with pytest.raises(ValueError, match="max_pixels"):
        check_size(10, 10, ImageLimits(max_pixels=0))


def test_real_png_bomb_is_rejected_before_decoding(png_bomb):
    assert compressed_size("png", png_bomb) == (8000, 8000)
    started = time.perf_counter()
    with pytest.raises(ImageConversionError, match=r"image 8000x8000 \(64.0 MP\) exceeds max_image_pixels"):
        compressed_to_rgb("png", png_bomb)
    assert time.perf_counter() - started < 0.2  # decoding takes over a second


@pytest.mark.parametrize(
    ("fmt", "data", "message"),
    [
        ("png", lambda: with_ihdr_size(small_png(), 30000, 30000), r"30000x30000 \(900.0 MP\) exceeds"),
        ("png", lambda: with_ihdr_size(small_png(), 30000, 30000, fix_crc=False), "30000x30000"),
        ("png", lambda: with_ihdr_size(small_png(), 16000, 1), "aspect ratio 16000.0"),
        ("jpeg", lambda: with_sof_size(small_jpeg(), 12000, 12000), r"12000x12000 \(144.0 MP\) exceeds"),
        ("jpeg", lambda: with_sof_size(small_jpeg(), 65500, 65500), r"65500x65500 \(4290.2 MP\) exceeds"),
        (
            "jpeg",
            lambda: with_sof_size(small_jpeg([cv2.IMWRITE_JPEG_PROGRESSIVE, 1]), 9000, 9000),
            "9000x9000",
        ),
    ],
)
def test_header_claims_beyond_the_limits_are_rejected(fmt, data, message):
    with pytest.raises(ImageConversionError, match=message) as info:
        compressed_to_rgb(fmt, data())
    assert "\n" not in str(info.value)


def test_short_data_for_the_declared_size_is_rejected_as_corrupt():
    # libjpeg would only warn ("Corrupt JPEG data") and decode 144 MP of gray filler.
    claim = with_sof_size(small_jpeg(), 12000, 12000)
    big = ImageLimits(max_pixels=200_000_000)
    with pytest.raises(
        ImageConversionError, match=r"jpeg data is truncated or corrupt: \d+ bytes cannot hold"
    ):
        compressed_to_rgb("jpeg", claim, big)
    png_claim = with_ihdr_size(small_png(), 12000, 12000)
    with pytest.raises(ImageConversionError, match="png data is truncated or corrupt"):
        compressed_to_rgb("png", png_claim, big)


@pytest.mark.parametrize(
    ("ext", "params"),
    [
        (".jpg", []),
        (".jpg", [cv2.IMWRITE_JPEG_OPTIMIZE, 1]),
        (".jpg", [cv2.IMWRITE_JPEG_OPTIMIZE, 1, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, 0x111111]),
        (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_OPTIMIZE, 1]),
        (".png", [cv2.IMWRITE_PNG_COMPRESSION, 9]),
    ],
)
def test_the_shortness_bound_accepts_maximally_compressed_images(ext, params):
    # A uniform image compresses as well as its format allows: the bound sits just below it.
    flat = np.full((1024, 2048, 3), 77, np.uint8)
    fmt = ext[1:]
    out = compressed_to_rgb(fmt, encode(flat, ext, params))
    assert out.shape == (1024, 2048, 3)
    assert np.abs(out.astype(int) - 77).max() <= 1


@pytest.mark.parametrize("cut", [1, 2, 100])
def test_truncated_jpeg_is_rejected(cut):
    with pytest.raises(ImageConversionError, match=r"^jpeg data is truncated: no end-of-image marker"):
        compressed_to_rgb("jpeg", small_jpeg()[:-cut])


@pytest.mark.parametrize("cut", [1, 12, 100])
def test_truncated_png_is_rejected(cut):
    with pytest.raises(ImageConversionError, match=r"^png data is truncated: it does not end with an IEND"):
        compressed_to_rgb("png", small_png()[:-cut])


@pytest.mark.parametrize(("fmt", "data"), [("jpeg", small_jpeg), ("png", small_png)])
def test_trailing_zero_padding_is_tolerated(fmt, data):
    expected = compressed_to_rgb(fmt, data())
    np.testing.assert_array_equal(compressed_to_rgb(fmt, data() + bytes(10_000)), expected)
    with pytest.raises(ImageConversionError, match="truncated"):
        compressed_to_rgb(fmt, data() + b"\x01" + bytes(10))


def test_extreme_aspect_ratio_raw_image_is_rejected_before_reading_data():
    # Valid fields, 48 kB of data: the model's resize would blow it up.
    with pytest.raises(
        ImageConversionError, match=r"^image 1x16000 has aspect ratio 16000\.0, above the maximum"
    ):
        image_to_rgb("rgb8", 16000, 1, 3, 0, bytes(48_000))
    # Sizes are checked before the data (which here does not even match the fields).
    with pytest.raises(ImageConversionError, match="exceeds max_image_pixels"):
        image_to_rgb("rgb8", 65500, 65500, 3 * 65500, 0, b"")
    assert image_to_rgb(
        "rgb8", 16000, 1, 3, 0, bytes(48_000), limits=ImageLimits(1 << 20, 20000.0)
    ).shape == (
        16000,
        1,
        3,
    )


@pytest.mark.parametrize("encoding", ["rgb8", "mono16", "bayer_rggb8"])
def test_custom_limits_apply_to_raw_images(encoding):
    rgb = gray_rgb(20, 20) if encoding == "mono16" else random_rgb(20, 20)
    step, data = rgb_to_image(rgb, encoding)
    assert image_to_rgb(encoding, 20, 20, step, 0, data).shape == (20, 20, 3)
    with pytest.raises(ImageConversionError, match=r"^image 20x20 \(0.0 MP\) exceeds max_image_pixels 100$"):
        image_to_rgb(encoding, 20, 20, step, 0, data, limits=ImageLimits(max_pixels=100))


@pytest.mark.parametrize("kind", ["jpeg", "png"])
def test_custom_limits_apply_to_compressed_images(kind):
    fmt, data = rgb_to_compressed(random_rgb(20, 20), kind)
    assert compressed_to_rgb(fmt, data).shape == (20, 20, 3)
    with pytest.raises(ImageConversionError, match=r"^image 20x20 \(0.0 MP\) exceeds max_image_pixels 100$"):
        compressed_to_rgb(fmt, data, ImageLimits(max_pixels=100))
    _, wide = rgb_to_compressed(random_rgb(10, 30), kind)
    with pytest.raises(
        ImageConversionError, match=r"^image 30x10 has aspect ratio 3\.0, above the maximum 2\.0$"
    ):
        compressed_to_rgb(fmt, wide, ImageLimits(max_aspect_ratio=2.0))
    _, at_limit = rgb_to_compressed(random_rgb(10, 20), kind)
    assert compressed_to_rgb(fmt, at_limit, ImageLimits(max_aspect_ratio=2.0)).shape == (10, 20, 3)


SIZES = [(1, 1), (7, 3), (64, 48), (640, 480), (37, 333), (1000, 1000)]
WRITERS = {
    "png": (".png", []),
    "png gray": (".png", []),
    "jpeg": (".jpg", []),
    "jpeg gray": (".jpg", []),
    "jpeg progressive": (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
    "jpeg 4:4:4 optimized": (
        ".jpg",
        [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, 0x111111, cv2.IMWRITE_JPEG_OPTIMIZE, 1],
    ),
}


@pytest.mark.parametrize("writer", list(WRITERS))
@pytest.mark.parametrize(("width", "height"), SIZES)
def test_compressed_size_reads_the_header_and_valid_images_decode_as_opencv_does(writer, width, height):
    ext, params = WRITERS[writer]
    img = random_rgb(height, width, seed=width + height)
    if "gray" in writer:
        img = img[..., 0].copy()
    data = encode(img, ext, params)
    fmt = ext[1:]
    assert compressed_size(fmt, data) == (width, height)
    expected = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    out = compressed_to_rgb(fmt, data)
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, expected)


def exif_orientation_6(jpeg: bytes) -> bytes:
    """`jpeg` with an APP1 Exif segment saying 'rotate 90 degrees clockwise'."""
    tiff = b"MM\x00*\x00\x00\x00\x08" + struct.pack(">HHHIHH", 1, 0x0112, 3, 1, 6, 0) + bytes(4)
    app1 = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def test_exif_rotated_jpeg_still_decodes_as_opencv_does():
    data = exif_orientation_6(small_jpeg())
    assert compressed_size("jpeg", data) == (64, 48)  # the stored size
    expected = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    out = compressed_to_rgb("jpeg", data)
    assert out.shape == expected.shape
    np.testing.assert_array_equal(out, expected)


def test_compressed_size_walks_fill_bytes_and_standalone_markers():
    jpeg = small_jpeg()
    # TEM, an RST marker, then fill bytes before the next (APP0) marker.
    odd = jpeg[:2] + b"\xff\x01\xff\xd3\xff\xff\xff" + jpeg[2:]
    assert compressed_size("jpeg", odd) == (64, 48)
    # An extra APP segment whose payload looks like a SOF marker is skipped whole.
    decoy = b"\xff\xe5\x00\x09" + b"\xff\xc0\x00\x11\x08\x7f\xff"
    assert compressed_size("jpeg", jpeg[:2] + decoy + jpeg[2:]) == (64, 48)
    np.testing.assert_array_equal(
        compressed_to_rgb("jpeg", jpeg[:2] + decoy + jpeg[2:]), compressed_to_rgb("jpeg", jpeg)
    )


def test_compressed_size_accepts_buffer_types():
    data = small_png()
    for buf in (bytearray(data), memoryview(data), np.frombuffer(data, np.uint8), array.array("B", data)):
        assert compressed_size("rgb8; png compressed bgr8", buf) == (64, 48)


def jpeg_without_sof() -> bytes:
    jpeg = small_jpeg()
    at = jpeg.find(b"\xff\xc0")
    return jpeg[:at]


@pytest.mark.parametrize(
    ("fmt", "data", "message"),
    [
        ("png", b"GIF89a" + bytes(40), "not png data: no PNG signature"),
        ("png", lambda: small_png()[:20], "truncated png header: 20 bytes, an IHDR needs 33"),
        (
            "png",
            lambda: small_png()[:12] + b"IDAT" + small_png()[16:],
            "the first chunk is not a 13-byte IHDR",
        ),
        ("png", lambda: small_png()[:25] + b"\x07" + small_png()[26:], "bit depth 8, colour type 7"),
        ("jpeg", small_png, "not jpeg data: no SOI marker"),
        ("jpeg", b"\xff\xd8", "truncated jpeg header: no SOF marker"),
        ("jpeg", lambda: small_jpeg()[:10], "truncated jpeg header: no SOF marker"),
        ("jpeg", jpeg_without_sof, "truncated jpeg header: no SOF marker"),
        ("jpeg", lambda: jpeg_without_sof() + b"\xff\xc0\x00\x11\x08", "the SOF segment is cut off"),
        ("jpeg", b"\xff\xd8\xff\xda\x00\x08" + bytes(8), "SOS at byte 2 before any SOF"),
        ("jpeg", b"\xff\xd8\xff\xd9", "EOI at byte 2 before any SOF"),
        ("jpeg", b"\xff\xd8\xff\xe0\x00\x01", "marker 0xe0 has length 1"),
        ("jpeg", lambda: with_sof_size(small_jpeg(), 64, 0), "height 0 in the SOF marker"),
    ],
)
def test_unparsable_headers_name_the_problem(fmt, data, message):
    raw = data() if callable(data) else data
    with pytest.raises(ImageConversionError, match=message):
        compressed_size(fmt, raw)
    with pytest.raises(
        ImageConversionError, match=f"could not decode {len(raw)} bytes of {fmt} data: .*{message}"
    ):
        compressed_to_rgb(fmt, raw)


MEMORY_PROBE = """
import json, re, sys
from pathlib import Path
from msg_adapters.image import ImageConversionError, compressed_to_rgb, image_to_rgb

def peak_mb():
    # VmHWM, this process's peak resident set: ru_maxrss would carry over the parent's peak,
    # since subprocess starts the child by vfork + exec.
    status = Path("/proc/self/status").read_text()
    return int(re.search(r"VmHWM:\\s+(\\d+) kB", status).group(1)) / 1024

files = [Path(p) for p in sys.argv[1:]]
blobs = [(p.suffix[1:], p.read_bytes()) for p in files]
before = peak_mb()
for (fmt, data), path in zip(blobs, files):
    try:
        compressed_to_rgb(fmt, data)
    except ImageConversionError:
        continue
    sys.exit(f"{path.name} was decoded")
try:
    image_to_rgb("rgb8", 16000, 1, 3, 0, bytes(48000))
    sys.exit("the 1x16000 image was converted")
except ImageConversionError:
    pass
print(json.dumps({"before": before, "after": peak_mb()}))
"""


def test_rejecting_bombs_does_not_allocate(png_bomb, tmp_path):
    bombs = {
        "bomb.png": png_bomb,
        "claim30000.png": with_ihdr_size(small_png(), 30000, 30000),
        "claim12000.jpeg": with_sof_size(small_jpeg(), 12000, 12000),
        "claim65500.jpeg": with_sof_size(small_jpeg(), 65500, 65500),
        "truncated.jpeg": encode(np.zeros((4000, 4000, 3), np.uint8), ".jpg")[:-100],
    }
    for name, data in bombs.items():
        (tmp_path / name).write_bytes(data)
    proc = subprocess.run(
        [sys.executable, "-c", MEMORY_PROBE, *sorted(str(p) for p in tmp_path.iterdir())],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    peak = json.loads(proc.stdout)
    assert peak["after"] < 400, peak
    assert peak["after"] - peak["before"] < 20, peak  # an 8000x8000 decode alone would add 192 MB
