"""A vectorised CPU ray caster for a Scene: one ray per pixel, all pixels at once.

Camera model: pinhole K, OpenCV optical axes (x right, y down, z forward); the ray of pixel
(row v, column u) passes through the point ((u - cx) / fx, (v - cy) / fy, 1), so a 3D point
projects with K to the pixel it is drawn at. Rays hit the room's six planes (the nearest exit
of an axis-aligned box), then every box by the slab test; the nearest hit picks the material,
which is sampled at the hit's surface coordinates, then shaded by one point light.
"""

import cv2
import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.synth.scene import Lighting, Scene

FOCAL_AT_640 = 585.0  # the 7-Scenes Kinect focal length, in pixels at 640 x 480


def default_intrinsics(width: int, height: int) -> NDArray:
    """The 3 x 3 camera matrix for an image size: 7-Scenes' field of view, centred."""
    f = FOCAL_AT_640 * width / 640.0
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _pick(axis: NDArray, values: tuple[NDArray, NDArray, NDArray]) -> NDArray:
    """Per pixel, the component of `values` on that pixel's axis (0, 1 or 2)."""
    return np.where(axis == 0, values[0], np.where(axis == 1, values[1], values[2]))


class Renderer:
    """Renders a scene at one image size; set up once, then `render` per pose.

    Arrays are kept one plane per component, (3, H, W), so that every step is a flat
    element-wise numpy operation, and boxes are only tested on the pixels of their image rectangle.
    """

    def __init__(self, scene: Scene, K: NDArray, width: int, height: int) -> None:
        self.scene = scene
        self.K = np.asarray(K, dtype=np.float64)
        self.width, self.height = width, height
        v, u = np.mgrid[0:height, 0:width].astype(np.float32)
        self._rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)])
        self._room = np.asarray(scene.size, dtype=np.float32)
        self._face_material = np.asarray(scene.face_materials, dtype=np.int32)
        atlas = self._filtered_atlas(scene, float(K[0, 0]))
        # RGB packed into one uint32 per texel: a texture lookup is one gather.
        packed = np.concatenate([atlas, np.zeros((*atlas.shape[:3], 1), np.uint8)], axis=-1)
        self._atlas = packed.view(np.uint32).reshape(-1)
        self._size = atlas.shape[1]

    @staticmethod
    def _filtered_atlas(scene: Scene, focal: float) -> NDArray[np.uint8]:
        """The atlas low-passed to the texel footprint of a pixel at 2.5 m (cheap anti-aliasing)."""
        sigma = 0.5 * scene.texels_per_m * 2.5 / focal
        if sigma < 0.5:
            return scene.atlas
        return np.stack([cv2.GaussianBlur(t, (0, 0), sigma) for t in scene.atlas])

    def _box_window(
        self, lo: NDArray, hi: NDArray, rotation: NDArray, origin: NDArray
    ) -> tuple[slice, slice] | None:
        """The image rectangle a box can cover (None: out of view); the whole image if it straddles z = 0."""
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        camera = (corners - origin) @ rotation
        z = camera[:, 2]
        if np.all(z <= 1e-3):
            return None
        if np.any(z <= 1e-3):
            return slice(0, self.height), slice(0, self.width)
        u = self.K[0, 0] * camera[:, 0] / z + self.K[0, 2]
        v = self.K[1, 1] * camera[:, 1] / z + self.K[1, 2]
        c0, c1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, self.width)
        r0, r1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, self.height)
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), slice(c0, c1)

    def render(self, rotation: NDArray, position: NDArray, lighting: Lighting) -> NDArray[np.uint8]:
        """RGB image (H, W, 3) seen by a camera with camera-to-world rotation and position."""
        rotation = np.asarray(rotation, dtype=np.float64)
        origin64 = np.asarray(position, dtype=np.float64)
        rays = (rotation.astype(np.float32) @ self._rays.reshape(3, -1)).reshape(self._rays.shape)
        rays[np.abs(rays) < 1e-9] = 1e-9
        inverse = 1.0 / rays
        heading_up = rays > 0.0
        o = origin64.astype(np.float32)

        # The room: the nearest of the three planes the ray heads for.
        t_room = [np.where(heading_up[a], self._room[a] - o[a], -o[a]) * inverse[a] for a in range(3)]
        depth = np.minimum(np.minimum(t_room[0], t_room[1]), t_room[2])
        axis = np.where(t_room[0] == depth, 0, np.where(t_room[1] == depth, 1, 2)).astype(np.int32)
        face = 2 * axis + _pick(axis, heading_up)
        material = self._face_material[face]

        # Boxes: slab test inside each box's image rectangle, keeping the nearest hit in front.
        for box in self.scene.boxes:
            lo, hi = np.asarray(box.lo), np.asarray(box.hi)
            window = self._box_window(lo, hi, rotation, origin64)
            if window is None:
                continue
            rows, cols = window
            inv = inverse[:, rows, cols]
            t_near, t_far = [], []
            for a in range(3):
                t1 = (np.float32(lo[a]) - o[a]) * inv[a]
                t2 = (np.float32(hi[a]) - o[a]) * inv[a]
                t_near.append(np.minimum(t1, t2))
                t_far.append(np.maximum(t1, t2))
            near = np.maximum(np.maximum(t_near[0], t_near[1]), t_near[2])
            far = np.minimum(np.minimum(t_far[0], t_far[1]), t_far[2])
            depth_w = depth[rows, cols]
            hit = (near <= far) & (near > 0.0) & (near < depth_w)
            depth_w[hit] = near[hit]
            axis[rows, cols][hit] = np.where(t_near[0] == near, 0, np.where(t_near[1] == near, 1, 2))[hit]
            face[rows, cols][hit] = -1
            material[rows, cols][hit] = box.material

        point = [o[a] + rays[a] * depth for a in range(3)]
        u = np.where(axis == 0, point[1], point[0])
        w = np.where(axis == 2, point[1], point[2])
        scale = np.float32(self.scene.texels_per_m)
        size = self._size
        tx = (u * scale).astype(np.int32) % size
        ty = (size - 1) - (w * scale).astype(np.int32) % size
        texel = self._atlas[(material * size + ty) * size + tx]
        colour = texel.view(np.uint8).reshape(self.height, self.width, 4)[..., :3].astype(np.float32)

        flat_face = face.reshape(-1)
        flat_colour = colour.reshape(-1, 3)
        for wall in {m.face for m in self.scene.markers}:
            on_face = np.flatnonzero(flat_face == wall)
            on_point = [point[a].reshape(-1)[on_face] for a in range(3)]
            for marker in (m for m in self.scene.markers if m.face == wall):
                d2 = sum((on_point[a] - np.float32(marker.centre[a])) ** 2 for a in range(3))
                flat_colour[on_face[d2 < marker.radius**2]] = marker.colour

        # Shading: ambient plus Lambert from the point light, falling off with distance.
        to_light = [np.float32(lighting.position[a]) - point[a] for a in range(3)]
        distance = np.sqrt(to_light[0] ** 2 + to_light[1] ** 2 + to_light[2] ** 2)
        facing = np.where(_pick(axis, heading_up), -1.0, 1.0).astype(np.float32)
        lambert = np.maximum(facing * _pick(axis, to_light) / distance, 0.0)
        shade = lighting.ambient + lighting.intensity * lambert * (2.0 / (1.0 + (distance / 2.5) ** 2))
        gain = shade[..., None] * np.asarray(lighting.tint, dtype=np.float32)
        return np.minimum(colour * gain, 255.0).astype(np.uint8)
