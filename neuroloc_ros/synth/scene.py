"""The scene: an axis-aligned room (world frame z up, metres), box objects, wall markers, textures.

The room spans [0, Lx] x [0, Ly] x [0, Lz]. Boxes stand on the floor between the walls and the
central camera region, and are lower than the cameras fly, so nothing hides a wall marker
(markers hang above the cameras' lowest height): every marker in the view is visible.
"""

from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.synth import textures

# Faces of the room, in the renderer's order: the wall at x = 0, at x = Lx, y = 0, y = Ly, floor, ceiling.
FACES = ("wall_x0", "wall_x1", "wall_y0", "wall_y1", "floor", "ceiling")
TEXTURE_SIZE = 1024
TEXELS_PER_M = 128.0
CAMERA_HEIGHT = (1.05, 1.55)
BOX_MAX_HEIGHT = 0.95
MARKER_HEIGHT = (1.7, 2.2)
# Saturated marker colours (RGB), distinct in hue from each other and from every texture.
MARKER_COLOURS = ((255, 0, 0), (0, 200, 0), (0, 0, 255), (255, 0, 255), (255, 210, 0), (0, 220, 255))


@dataclass(frozen=True)
class Box:
    """An axis-aligned box from corner lo to corner hi, textured with material index `material`."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    material: int


@dataclass(frozen=True)
class Marker:
    """A flat disc on a wall face (index into FACES), centred at `centre`, in a saturated colour."""

    centre: tuple[float, float, float]
    face: int
    radius: float
    colour: tuple[int, int, int]


@dataclass(frozen=True)
class Lighting:
    """One point light: position (m), diffuse intensity, ambient term and an RGB tint."""

    position: tuple[float, float, float]
    intensity: float
    ambient: float
    tint: tuple[float, float, float]


@dataclass(frozen=True)
class SceneOptions:
    """The paper's hard cases (repeated wall texture, textureless room surfaces), or photo-like detail.

    photo_texture adds the fine grain of real surfaces to every texture (textures.photo_detail), for
    what local features need: structure from motion and the site map. It is drawn after everything
    else from the scene's stream, so the room, boxes, markers, light and paths stay those of the seed.
    """

    repeated_texture: bool = False
    textureless: bool = False
    photo_texture: bool = False
    boxes: int = 8
    markers: int = 6


@dataclass
class Scene:
    """Geometry, materials and the texture atlas (materials x T x T x 3, uint8)."""

    size: tuple[float, float, float]
    face_materials: tuple[int, ...]
    boxes: tuple[Box, ...]
    markers: tuple[Marker, ...]
    camera_region: tuple[float, float, float, float]  # x_min, x_max, y_min, y_max
    atlas: NDArray[np.uint8] = field(repr=False)
    texels_per_m: float = TEXELS_PER_M

    def describe(self) -> dict:
        """The scene's parameters as JSON-ready data (everything except the texture pixels)."""
        return {
            "size_m": list(self.size),
            "faces": dict(zip(FACES, self.face_materials, strict=True)),
            "boxes": [asdict(b) for b in self.boxes],
            "markers": [asdict(m) for m in self.markers],
            "camera_region": list(self.camera_region),
            "camera_height": list(CAMERA_HEIGHT),
            "materials": int(self.atlas.shape[0]),
            "texels_per_m": self.texels_per_m,
        }


def _room_textures(rng: np.random.Generator, options: SceneOptions) -> list[NDArray[np.uint8]]:
    """Textures for the six room faces (index = face)."""
    size = TEXTURE_SIZE
    if options.textureless:
        walls = [textures.flat(rng, size)] * 4
        return [*walls, textures.flat(rng, size), textures.flat(rng, size)]
    if options.repeated_texture:
        walls = [textures.repeated(rng, size, TEXELS_PER_M)] * 4
    else:
        walls = [textures.wall(rng, size, TEXELS_PER_M) for _ in range(4)]
    return [*walls, textures.floor(rng, size, TEXELS_PER_M), textures.ceiling(rng, size, TEXELS_PER_M)]


def _place_boxes(
    rng: np.random.Generator, room: NDArray, region: NDArray, count: int, first_material: int
) -> list[Box]:
    """Boxes on the floor, clear of each other and at least 0.4 m from the camera region."""
    keep_out = region + np.array([-0.4, 0.4, -0.4, 0.4])
    boxes: list[Box] = []
    for _ in range(200 * count):
        if len(boxes) == count:
            break
        extent = rng.uniform(0.3, 0.9, size=2)
        lo = rng.uniform([0.0, 0.0], room[:2] - extent)
        hi = lo + extent
        if lo[0] < keep_out[1] and hi[0] > keep_out[0] and lo[1] < keep_out[3] and hi[1] > keep_out[2]:
            continue
        if any(
            lo[0] < b.hi[0] + 0.1
            and hi[0] > b.lo[0] - 0.1
            and lo[1] < b.hi[1] + 0.1
            and hi[1] > b.lo[1] - 0.1
            for b in boxes
        ):
            continue
        height = rng.uniform(0.3, BOX_MAX_HEIGHT)
        boxes.append(
            Box(
                lo=(round(float(lo[0]), 4), round(float(lo[1]), 4), 0.0),
                hi=(round(float(hi[0]), 4), round(float(hi[1]), 4), round(float(height), 4)),
                material=first_material + len(boxes),
            )
        )
    return boxes


def _place_markers(rng: np.random.Generator, room: NDArray, count: int) -> list[Marker]:
    """Markers spread over the four walls, above the camera heights."""
    markers = []
    for i in range(count):
        face = i % 4
        axis = face // 2  # wall x0/x1 are perpendicular to x, y0/y1 to y
        along = 1 - axis
        centre = np.zeros(3)
        centre[axis] = room[axis] * (face % 2)
        centre[along] = rng.uniform(0.6, room[along] - 0.6)
        centre[2] = rng.uniform(*MARKER_HEIGHT)
        markers.append(
            Marker(
                centre=tuple(round(float(c), 4) for c in centre),
                face=face,
                radius=0.12,
                colour=MARKER_COLOURS[i % len(MARKER_COLOURS)],
            )
        )
    return markers


def build_scene(rng: np.random.Generator, options: SceneOptions) -> Scene:
    """A random room from the generator `rng` (same state, same scene)."""
    room = np.round(np.array([rng.uniform(5.5, 7.0), rng.uniform(4.5, 6.0), rng.uniform(2.6, 3.0)]), 4)
    half = 0.25 * room[:2]
    centre = 0.5 * room[:2]
    region = np.round(
        np.array([centre[0] - half[0], centre[0] + half[0], centre[1] - half[1], centre[1] + half[1]]), 4
    )
    room_textures = _room_textures(rng, options)
    boxes = _place_boxes(rng, room, region, options.boxes, first_material=len(room_textures))
    box_textures = [textures.box(rng, TEXTURE_SIZE, TEXELS_PER_M) for _ in boxes]
    markers = _place_markers(rng, room, options.markers)
    atlas = room_textures + box_textures
    if options.photo_texture:
        atlas = [textures.photo_detail(rng, texture) for texture in atlas]
    return Scene(
        size=tuple(float(v) for v in room),
        face_materials=tuple(range(len(FACES))),
        boxes=tuple(boxes),
        markers=tuple(markers),
        camera_region=tuple(float(v) for v in region),
        atlas=np.stack(atlas),
    )


def sequence_lighting(rng: np.random.Generator, scene: Scene, count: int, change: bool) -> list[Lighting]:
    """Lighting per sequence: one light for all, or with `change` a different light for each."""

    def draw(strong: bool) -> Lighting:
        x, y, z = scene.size
        position = (rng.uniform(0.3 * x, 0.7 * x), rng.uniform(0.3 * y, 0.7 * y), z - 0.2)
        if not strong:
            return Lighting(tuple(round(float(p), 4) for p in position), 0.85, 0.45, (1.0, 1.0, 1.0))
        tint = rng.uniform(0.8, 1.0, size=3)
        return Lighting(
            position=tuple(round(float(p), 4) for p in position),
            intensity=round(float(rng.uniform(0.35, 1.2)), 4),
            ambient=round(float(rng.uniform(0.2, 0.5)), 4),
            tint=tuple(round(float(t / tint.max()), 4) for t in tint),
        )

    if not change:
        return [draw(strong=False)] * count
    return [draw(strong=True) for _ in range(count)]
