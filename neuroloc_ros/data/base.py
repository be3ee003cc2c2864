"""The one dataset interface every format loader implements: frames with poses, images on demand."""

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import CameraInfoError, Distortion, PinholeCamera, same_aspect
from msg_adapters.image import ImageConversionError, compressed_size
from msg_adapters.pose import canonical, matrix_to_quat
from neuroloc_ros.errors import NeuroLocError

DEPTH_INVALID = 65535
NOMINAL_FRAME_NS = 33_333_333
"""Frame spacing (30 Hz) used as the timestamp of formats that record no time."""
NO_DISTORTION = Distortion()
log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Frame:
    """One image and its camera-to-world pose.

    Camera axes are the OpenCV/ROS optical frame (x right, y down, z forward); position in
    metres, orientation a unit quaternion w first with w >= 0. `image` is the image file, or
    the bag holding it with `bag_time_ns` (and `bag_index` among messages at that bag time).
    `depth` is a depth image registered to it (7-Scenes: uint16 millimetres, 0 and 65535 invalid).
    `distortion` is the lens's (none unless the format records one).
    """

    position: NDArray[np.float64]
    orientation_wxyz: NDArray[np.float64]
    sequence: str
    timestamp_ns: int
    image: Path
    intrinsics: NDArray[np.float64] | None = None
    bag_time_ns: int | None = None
    bag_index: int = 0
    depth: Path | None = None
    distortion: Distortion = NO_DISTORTION


def make_frame(
    position: NDArray[np.float64],
    orientation_wxyz: NDArray[np.float64],
    sequence: str,
    timestamp_ns: int,
    image: Path,
    **extra: object,
) -> Frame:
    """A Frame with its position as float64 (3,) and its quaternion normalised onto w >= 0."""
    return Frame(
        position=np.asarray(position, dtype=np.float64).reshape(3),
        orientation_wxyz=canonical(np.asarray(orientation_wxyz, dtype=np.float64).reshape(4)),
        sequence=sequence,
        timestamp_ns=int(timestamp_ns),
        image=image,
        **extra,
    )


MAX_IMAGE_PIXELS = 100_000_000
"""The largest image file a dataset may hold (100 megapixels; 2.4 GB of memory in OpenCV's decode,
its colour conversion and a copy), read from a PNG's or JPEG's header before it is decoded."""
_HEADER_BYTES = 1 << 18


def metric_units(units: object) -> bool:
    """Whether a dataset's `units` (its info's, a model's dataset record's; None: not recorded) are metres."""
    return units is None or str(units).startswith("metres")


def image_file_header_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG file's header without decoding it; None for other formats.

    NeuroLocError when the header of a PNG or JPEG cannot be parsed from the file's first 256 kB.
    """
    with path.open("rb") as handle:
        head = handle.read(_HEADER_BYTES)
    kind = "png" if head.startswith(b"\x89PNG") else "jpeg" if head.startswith(b"\xff\xd8") else None
    if kind is None:
        return None
    try:
        return compressed_size(kind, head)
    except ImageConversionError as exc:
        raise NeuroLocError(f"{path}: not a readable image ({exc})") from None


def read_image_file(path: Path) -> NDArray[np.uint8]:
    """An image file as HxWx3 RGB uint8; a PNG or JPEG over MAX_IMAGE_PIXELS is refused undecoded."""
    if not path.is_file():
        raise NeuroLocError(f"{path}: image not found")
    declared = image_file_header_size(path)
    if declared is not None and declared[0] * declared[1] > MAX_IMAGE_PIXELS:
        width, height = declared
        raise NeuroLocError(
            f"{path}: image of {width}x{height} ({width * height / 1e6:.0f} megapixels) is larger than "
            f"{MAX_IMAGE_PIXELS // 1_000_000} megapixels (not decoded)"
        )
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise NeuroLocError(f"{path}: not a readable image")
    if bgr.shape[0] * bgr.shape[1] > MAX_IMAGE_PIXELS:  # a format without a header read above
        raise NeuroLocError(
            f"{path}: image of {bgr.shape[1]}x{bgr.shape[0]} is larger than "
            f"{MAX_IMAGE_PIXELS // 1_000_000} megapixels"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file (reads that one file)."""
    height, width = read_image_file(path).shape[:2]
    return width, height


def image_scale(declared: tuple[int, int], image: tuple[int, int], where: str) -> tuple[float, float]:
    """(sx, sy) taking intrinsics at the `declared` (width, height) to the images' own size.

    (1, 1) when the sizes match; when the images are a uniform downscale of the declared size
    (nerfstudio's and LLFF's images_2/4/8: one factor in x and y within a pixel of rounding) the
    ratios of the sizes, with one INFO line saying so; otherwise one line naming both sizes.
    """
    (width, height), (declared_w, declared_h) = image, declared
    if image == declared:
        return 1.0, 1.0
    if width > declared_w or height > declared_h or not same_aspect(image, declared):
        raise NeuroLocError(
            f"{where}: the images are {width}x{height}, neither the declared {declared_w}x{declared_h} "
            "nor a uniform downscale of it"
        )
    log.info(
        "%s: the images are %dx%d, 1/%.3g of the declared %dx%d: intrinsics scaled to them",
        where,
        width,
        height,
        declared_w / width,
        declared_w,
        declared_h,
    )
    return width / declared_w, height / declared_h


@dataclass
class PoseDataset:
    """Frames of one split of one dataset; `load_image` is the only method that reads an image."""

    name: str
    root: Path
    split: str
    frames: list[Frame]
    info: dict[str, object] = field(default_factory=dict)
    """Format-specific facts for `describe()` (e.g. frames skipped for want of ground truth)."""

    def __post_init__(self) -> None:
        if not self.frames:
            raise NeuroLocError(
                f"{self.root}: no frames in the {self.split} split of this {self.name} dataset"
            )

    def __len__(self) -> int:
        return len(self.frames)

    def load_image(self, i: int) -> NDArray[np.uint8]:
        """The RGB uint8 HxWx3 image of frame i."""
        return read_image_file(self.frames[i].image)

    def load_depth(self, i: int) -> NDArray[np.float32] | None:
        """Frame i's depth in metres (H, W), NaN where invalid; None when the frame has none."""
        path = self.frames[i].depth
        if path is None:
            return None
        raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
        if raw is None or raw.dtype != np.uint16:
            raise NeuroLocError(f"{path}: not a 16-bit depth image")
        metres = raw.astype(np.float32) / 1000.0
        metres[(raw == 0) | (raw == DEPTH_INVALID)] = np.nan
        return metres

    def positions(self) -> NDArray[np.float64]:
        """Camera positions (N, 3) in metres."""
        return np.stack([f.position for f in self.frames])

    def orientations(self) -> NDArray[np.float64]:
        """Camera-to-world quaternions (N, 4), w first, w >= 0."""
        return np.stack([f.orientation_wxyz for f in self.frames])

    def sequences(self) -> dict[str, int]:
        """Frame count per sequence, in order of first appearance."""
        counts: dict[str, int] = {}
        for frame in self.frames:
            counts[frame.sequence] = counts.get(frame.sequence, 0) + 1
        return counts

    def tail_split(self, fraction: float) -> tuple[list[int], list[int]]:
        """(head, tail) frame indices: the tail is the last `fraction` of each sequence (1 frame or more)."""
        head: list[int] = []
        tail: list[int] = []
        for seq in self.sequences():
            members = [i for i, f in enumerate(self.frames) if f.sequence == seq]
            cut = len(members) - max(1, math.ceil(fraction * len(members)))
            head += members[:cut]
            tail += members[cut:]
        return head, tail

    def camera(self) -> PinholeCamera | None:
        """The camera of the images, or None when no frame has a K.

        The median K of the frames that have one, at the size of the first such frame's image (the
        one image this reads).
        """
        with_k = [i for i, f in enumerate(self.frames) if f.intrinsics is not None]
        if not with_k:
            return None
        k = np.median(np.stack([self.frames[i].intrinsics for i in with_k]), axis=0)
        height, width = self.load_image(with_k[0]).shape[:2]
        try:
            return PinholeCamera.from_k(k, width, height)
        except CameraInfoError as exc:
            raise NeuroLocError(f"{self.root}: the {self.name} intrinsics are unusable ({exc})") from None

    def distortion(self) -> Distortion:
        """The lens distortion of the images (none for formats that record none); all frames must agree."""
        first = self.frames[0]
        other = next((f for f in self.frames if f.distortion != first.distortion), None)
        if other is not None:
            raise NeuroLocError(
                f"{self.root}: the {self.name} frames disagree on the lens distortion "
                f"({first.image.name}: {first.distortion.to_dict()}, {other.image.name}: "
                f"{other.distortion.to_dict()})"
            )
        return first.distortion

    def describe(self) -> dict[str, object]:
        """Frames, sequences, position bounds and pose mean / standard deviation (reads no image)."""
        positions, orientations = self.positions(), self.orientations()
        return {
            "format": self.name,
            "root": str(self.root),
            "split": self.split,
            "frames": len(self),
            "sequences": self.sequences(),
            "bounds_min": positions.min(axis=0).tolist(),
            "bounds_max": positions.max(axis=0).tolist(),
            "position_mean": positions.mean(axis=0).tolist(),
            "position_std": positions.std(axis=0).tolist(),
            "orientation_mean_wxyz": orientations.mean(axis=0).tolist(),
            "orientation_std_wxyz": orientations.std(axis=0).tolist(),
            **self.info,
        }


def check_split_options(where: Path, holdout: int, downscale: int = 1) -> None:
    """One line naming `where` unless --holdout is at least 2 and --downscale at least 1."""
    if holdout < 2:
        raise NeuroLocError(f"{where}: --holdout must be at least 2, got {holdout}")
    if downscale < 1:
        raise NeuroLocError(f"{where}: --downscale must be at least 1, got {downscale}")


def read_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of a text file's lines, without blank lines and `#` comments."""
    if not path.is_file():
        raise NeuroLocError(f"{path}: file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise NeuroLocError(f"{path}: cannot read ({exc})") from exc
    lines = ((n, line.split("#", 1)[0].strip()) for n, line in enumerate(text.splitlines(), start=1))
    return [(n, line) for n, line in lines if line]


def parse_floats(fields: list[str], count: int, path: Path, line: int) -> NDArray[np.float64]:
    """`count` finite numbers from text fields, or an error naming the file and line."""
    try:
        values = np.array([float(v) for v in fields], dtype=np.float64)
    except ValueError:
        values = np.zeros(0)
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise NeuroLocError(f"{path}:{line}: expected {count} finite numbers, got {' '.join(fields)!r}")
    return values


def rotation_to_quat(rotation: NDArray[np.float64], where: str) -> NDArray[np.float64]:
    """The quaternion (w first) of a 3x3 rotation, or an error naming `where` if it is none."""
    if abs(np.linalg.det(rotation) - 1.0) > 1e-2 or not np.allclose(
        rotation @ rotation.T, np.eye(3), atol=1e-2
    ):
        raise NeuroLocError(f"{where}: the 3x3 block is not a rotation matrix")
    return matrix_to_quat(rotation)


def unit_quat(q: NDArray[np.float64], where: str) -> NDArray[np.float64]:
    """`q` normalised onto w >= 0, or an error naming `where` if it is zero."""
    try:
        return canonical(q)
    except ValueError:
        raise NeuroLocError(f"{where}: zero quaternion") from None
