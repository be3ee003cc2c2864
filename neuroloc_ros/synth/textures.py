"""Procedural textures (uint8 RGB squares) for walls, floor, ceiling and boxes.

Texture colours stay below saturation 0.6, so that the saturated wall markers of a scene
are the only strongly coloured things in it.
"""

import cv2
import numpy as np
from numpy.typing import NDArray

Texture = NDArray[np.uint8]

MAX_SATURATION = 0.6


def _colour(rng: np.random.Generator, saturation: tuple[float, float], value: tuple[float, float]) -> NDArray:
    """One RGB colour in [0, 1] with a random hue and saturation/value drawn from the ranges."""
    hsv = np.array(
        [[[rng.uniform(0.0, 360.0), rng.uniform(*saturation), rng.uniform(*value)]]], dtype=np.float32
    )
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64)


def _noise(rng: np.random.Generator, size: int, cells: int) -> NDArray:
    """Smooth value noise in [0, 1] of shape (size, size) from a cells x cells random grid."""
    grid = rng.random((cells, cells)).astype(np.float32)
    return cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC).clip(0.0, 1.0)


def _to_uint8(image: NDArray) -> Texture:
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _base(rng: np.random.Generator, size: int, colour: NDArray, contrast: float) -> NDArray:
    """A colour modulated by coarse and fine noise, float RGB (size, size, 3)."""
    shade = 1.0 + contrast * (_noise(rng, size, 6) - 0.5) + 0.25 * contrast * (_noise(rng, size, 48) - 0.5)
    return shade[..., None] * colour[None, None, :]


def _draw_posters(
    rng: np.random.Generator, image: NDArray, count: int, texels_per_m: float, rows: tuple[int, int]
) -> None:
    """Draw framed rectangles with stripes, discs or checks (posters, shelves, pictures) in place.

    They go between texture rows rows[0] and rows[1] (where the walls are, in texture space).
    """
    size = image.shape[0]
    for _ in range(count):
        w, h = np.minimum(rng.uniform(0.25, 0.9, size=2) * texels_per_m, (size // 2, rows[1] - rows[0] - 1))
        w, h = int(w), int(h)
        x0, y0 = rng.integers(0, size - w), rng.integers(rows[0], rows[1] - h)
        frame = _colour(rng, (0.0, 0.3), (0.05, 0.35))
        fill = _colour(rng, (0.2, MAX_SATURATION), (0.35, 0.95))
        other = _colour(rng, (0.1, MAX_SATURATION), (0.2, 1.0))
        cv2.rectangle(image, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), frame.tolist(), -1)
        border = max(2, int(0.03 * texels_per_m))
        inner = image[y0 + border : y0 + h - border, x0 + border : x0 + w - border]
        inner[:] = fill
        kind = rng.integers(3)
        ih, iw = inner.shape[:2]
        if kind == 0:
            period = int(rng.integers(6, 30))
            stripes = (np.arange(iw) // period) % 2 == 0
            inner[:, stripes] = other
        elif kind == 1:
            for _ in range(int(rng.integers(1, 5))):
                centre = (int(rng.integers(0, iw)), int(rng.integers(0, ih)))
                radius = int(rng.integers(4, max(5, min(ih, iw) // 2)))
                cv2.circle(
                    inner, centre, radius, _colour(rng, (0.1, MAX_SATURATION), (0.2, 1.0)).tolist(), -1
                )
        else:
            period = int(rng.integers(8, 24))
            yy, xx = np.mgrid[0:ih, 0:iw]
            inner[((yy // period + xx // period) % 2) == 0] = other


def wall(rng: np.random.Generator, size: int, texels_per_m: float) -> Texture:
    """A painted wall with noise and posters between 0.3 m and 2.5 m height (texture v = height)."""
    image = _base(rng, size, _colour(rng, (0.05, 0.4), (0.55, 0.9)), contrast=0.35)
    rows = (size - int(2.5 * texels_per_m), size - int(0.3 * texels_per_m))
    _draw_posters(rng, image, int(rng.integers(9, 15)), texels_per_m, rows)
    return _to_uint8(image)


def floor(rng: np.random.Generator, size: int, texels_per_m: float) -> Texture:
    """Wooden planks: stripes of random brightness and offset seams, so no two places look alike."""
    colour = _colour(rng, (0.25, 0.5), (0.35, 0.65))
    plank = max(4, int(0.18 * texels_per_m))
    rows = size // plank + 1
    brightness = rng.uniform(0.7, 1.3, size=rows)
    image = _base(rng, size, colour, contrast=0.3) * np.repeat(brightness, plank)[:size, None, None]
    for row in range(rows):
        y = row * plank
        image[y : y + 2] *= 0.45
        for x in rng.integers(0, size, size=2):
            image[y : y + plank, x : x + 2] *= 0.45
    return _to_uint8(image)


def ceiling(rng: np.random.Generator, size: int, texels_per_m: float) -> Texture:
    """A light ceiling with a few bright panels."""
    image = _base(rng, size, _colour(rng, (0.0, 0.1), (0.75, 0.9)), contrast=0.15)
    for _ in range(int(rng.integers(3, 6))):
        w, h = (rng.uniform(0.4, 1.2, size=2) * texels_per_m).astype(int)
        x0, y0 = int(rng.integers(0, size - w)), int(rng.integers(0, size - h))
        cv2.rectangle(image, (x0, y0), (x0 + w, y0 + h), (1.0, 1.0, 0.97), -1)
        cv2.rectangle(image, (x0, y0), (x0 + w, y0 + h), (0.3, 0.3, 0.3), 3)
    return _to_uint8(image)


def box(rng: np.random.Generator, size: int, texels_per_m: float) -> Texture:
    """An object surface: a saturated-ish colour with stripes, grid or dots."""
    image = _base(rng, size, _colour(rng, (0.3, MAX_SATURATION), (0.3, 0.9)), contrast=0.3)
    other = _colour(rng, (0.0, MAX_SATURATION), (0.1, 1.0))
    period = max(4, int(rng.uniform(0.05, 0.25) * texels_per_m))
    yy, xx = np.mgrid[0:size, 0:size]
    kind = rng.integers(3)
    if kind == 0:
        mask = (xx // period) % 2 == 0
    elif kind == 1:
        mask = ((xx % period) < period // 4) | ((yy % period) < period // 4)
    else:
        mask = (xx % period - period / 2) ** 2 + (yy % period - period / 2) ** 2 < (period / 3) ** 2
    image[mask] = 0.5 * image[mask] + 0.5 * other
    return _to_uint8(image)


def repeated(rng: np.random.Generator, size: int, texels_per_m: float, period_m: float = 1.0) -> Texture:
    """A wall pattern that repeats every period_m metres in both directions (the hard case)."""
    tile = max(8, int(period_m * texels_per_m))
    image = _base(rng, tile, _colour(rng, (0.05, 0.4), (0.55, 0.9)), contrast=0.4)
    _draw_posters(rng, image, 1, texels_per_m * min(1.0, 0.8 * period_m), (0, tile))
    reps = size // tile + 1
    return _to_uint8(np.tile(image, (reps, reps, 1))[:size, :size])


def photo_detail(rng: np.random.Generator, texture: Texture) -> Texture:
    """The texture with the fine detail of a real surface (plaster grain, stains, scuffs) on top.

    Painted walls and boards in photographs have structure at every scale down to the pixel, which
    is what SIFT and ORB find and match; the procedural layers above stop at about 17 cm. This
    multiplies in value noise of 2 to 16 texels (1.5 to 12 cm) and scatters small dark and light
    speckles, a few per 10 cm square, so that every patch of every surface is distinctive.
    """
    size = texture.shape[0]
    shade = np.ones((size, size), np.float32)
    for cells, weight in ((size // 16, 0.18), (size // 8, 0.16), (size // 4, 0.14), (size // 2, 0.12)):
        shade += weight * (_noise(rng, size, cells) - 0.5) * 2.0
    for sigma, count in ((0.8, size * size // 50), (1.6, size * size // 400)):
        speckles = np.zeros((size, size), np.float32)
        speckles[rng.integers(0, size, count), rng.integers(0, size, count)] = rng.uniform(-1.0, 0.8, count)
        shade += 3.0 * sigma**2 * cv2.GaussianBlur(speckles, (0, 0), sigma)
    return _to_uint8(texture.astype(np.float32) / 255.0 * shade.clip(0.3, 1.6)[..., None])


def flat(rng: np.random.Generator, size: int) -> Texture:
    """A uniform colour (the textureless hard case)."""
    colour = _colour(rng, (0.0, 0.15), (0.6, 0.85))
    return _to_uint8(np.broadcast_to(colour, (size, size, 3)))
