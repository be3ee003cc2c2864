"""Structure from motion through pycolmap: SIFT features, matching, incremental mapping with BA.

Matching is exhaustive for up to `exhaustive_max` images; above that each image is matched with
the `overlap` images after it in capture order (sequential, as for a video or a bag), and every
`anchor_every`-th image with every other such anchor, which closes loops and joins separate
sequences without a vocabulary tree. Mapping is COLMAP's incremental pipeline (its local and global
bundle adjustments); the largest model is kept. When no model holds at least `min_registered` of
the images, `CaptureError` says how many registered and why (too few images, identical images, too
few features, no overlapping pair, no initial pair).
"""

import hashlib
import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from neuroloc_ros.errors import NeuroLocError

__all__ = [
    "CAMERA_MODELS",
    "CaptureError",
    "SfmOptions",
    "SfmResult",
    "image_pairs",
    "run_sfm",
]

CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE")
"""The camera models capture estimates (those the colmap and nerfstudio readers take)."""
MIN_IMAGES = 3
FEW_FEATURES = 100
"""Below this median SIFT count per image a capture is called textureless."""
CHUNK = 16
log = logging.getLogger(__name__)


class CaptureError(NeuroLocError):
    """Images that do not reconstruct: the message says how many registered and why."""


@dataclass
class SfmOptions:
    """What the structure from motion runs with."""

    camera_model: str = "SIMPLE_RADIAL"
    camera_params: str = ""
    """COLMAP's parameter string of `camera_model` (its pixel convention); given, it is held fixed."""
    threads: int = -1
    max_image_size: int = 1600
    max_features: int = 8192
    peak_threshold: float = 0.0067
    """SIFT's contrast threshold (COLMAP's 0.02 / 3); lower finds more features in low-contrast images."""
    min_inliers: int = 30
    """Feature matches a new image needs to register (COLMAP's abs_pose_min_num_inliers)."""
    init_min_tri_angle: float = 16.0
    """The smallest triangulation angle (degrees) of the initial pair (COLMAP's 16)."""
    exhaustive_max: int = 100
    overlap: int = 10
    anchor_every: int = 10
    min_registered: float = 0.5
    seed: int = 0
    verbose: bool = False


@dataclass
class SfmResult:
    """The kept reconstruction (a pycolmap.Reconstruction), the matching used, seconds per stage."""

    reconstruction: Any
    images: int
    matching: str
    pairs: int
    seconds: dict[str, float] = field(default_factory=dict)


@contextmanager
def _quiet(pycolmap: Any, verbose: bool) -> Iterator[None]:
    """COLMAP's INFO and WARNING lines hidden (the progress bars say what runs), unless verbose."""
    before = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def image_pairs(
    names: list[str], *, exhaustive_max: int, overlap: int, anchor_every: int
) -> list[tuple[str, str]]:
    """The pairs to match: all of them for few images, else sequential ones plus anchors among themselves."""
    n = len(names)
    if n <= exhaustive_max:
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)]
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))}
    anchors = list(range(0, n, max(1, anchor_every)))
    pairs |= {(a, b) for k, a in enumerate(anchors) for b in anchors[k + 1 :] if b - a > overlap}
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _why(pycolmap: Any, database: Path, images: Path, names: list[str]) -> str:
    """Why the images did not reconstruct, from what the database holds."""
    if len({_digest(images / name) for name in names}) == 1:
        return f"all {len(names)} images are identical"
    with pycolmap.Database.open(database) as db:
        counts = sorted(db.num_keypoints_for_image(image.image_id) for image in db.read_all_images())
        verified = db.num_verified_image_pairs()
    median = counts[len(counts) // 2] if counts else 0
    if median < FEW_FEATURES:
        return (
            f"too few features (median {median} per image, under {FEW_FEATURES}: textureless or blank images)"
        )
    if verified == 0:
        return "no two images overlap (0 geometrically verified pairs)"
    return f"no initial pair with enough matches and baseline ({verified} verified pairs)"


def _extract(pycolmap: Any, database: Path, images: Path, names: list[str], options: SfmOptions) -> None:
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.threads
    extraction.max_image_size = options.max_image_size
    extraction.sift.max_num_features = options.max_features
    extraction.sift.peak_threshold = options.peak_threshold
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    reader.camera_params = options.camera_params
    with tqdm(total=len(names), desc="features", unit="image", leave=False) as bar:
        for start in range(0, len(names), CHUNK):
            chunk = names[start : start + CHUNK]
            if start:
                reader.existing_camera_id = 1  # one camera for all, as CameraMode.SINGLE makes it
            pycolmap.extract_features(
                database,
                images,
                image_names=chunk,
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader,
                extraction_options=extraction,
                device=pycolmap.Device.cpu,
            )
            bar.update(len(chunk))


def _match(
    pycolmap: Any, database: Path, pairs: list[tuple[str, str]], work: Path, options: SfmOptions
) -> None:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.threads
    chunk = max(CHUNK * 8, len(pairs) // 50)
    with tqdm(total=len(pairs), desc="matching", unit="pair", leave=False) as bar:
        for start in range(0, len(pairs), chunk):
            part = pairs[start : start + chunk]
            listing = work / "pairs.txt"
            listing.write_text("".join(f"{a} {b}\n" for a, b in part))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(listing)
            pycolmap.match_image_pairs(
                database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
            )
            bar.update(len(part))


def _map(
    pycolmap: Any, database: Path, images: Path, work: Path, options: SfmOptions, *, n: int
) -> dict[int, Any]:
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = options.threads
    mapping.random_seed = options.seed
    mapping.min_model_size = min(mapping.min_model_size, max(MIN_IMAGES, n // 4))
    mapping.mapper.abs_pose_min_num_inliers = options.min_inliers
    mapping.mapper.init_min_tri_angle = options.init_min_tri_angle
    if options.camera_params:
        mapping.ba_refine_focal_length = False
        mapping.ba_refine_extra_params = False
        mapping.ba_refine_principal_point = False
    with tqdm(desc="mapping", unit="registration", leave=False) as bar:  # over every model tried

        def registered() -> None:
            bar.update(1)

        callback: Callable[[], None] = registered
        return dict(
            pycolmap.incremental_mapping(
                database, images, work / "sparse", mapping, next_image_callback=callback
            )
        )


def run_sfm(
    images: Path, names: list[str], work: Path, options: SfmOptions, where: str | None = None
) -> SfmResult:
    """Reconstruct the images `names` of folder `images` (work files under `work`); the largest model.

    `where` names the capture in errors (default: the images folder).
    """
    where = where or str(images)
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - pycolmap is in requirements.lock
        raise NeuroLocError(f"capture needs pycolmap ({exc})") from None
    n = len(names)
    if n < MIN_IMAGES:
        raise CaptureError(
            f"{where}: 0 of {n} images registered: structure from motion needs {MIN_IMAGES} or more"
        )
    if options.camera_model not in CAMERA_MODELS:
        raise NeuroLocError(f"camera model {options.camera_model!r} is not one of {', '.join(CAMERA_MODELS)}")
    work.mkdir(parents=True, exist_ok=True)
    (work / "sparse").mkdir(exist_ok=True)
    database = work / "database.db"
    pycolmap.set_random_seed(options.seed)
    pairs = image_pairs(
        names,
        exhaustive_max=options.exhaustive_max,
        overlap=options.overlap,
        anchor_every=options.anchor_every,
    )
    matching = "exhaustive" if n <= options.exhaustive_max else "sequential + anchors"
    seconds: dict[str, float] = {}
    with _quiet(pycolmap, options.verbose):
        start = time.perf_counter()
        try:
            _extract(pycolmap, database, images, names, options)
        except (RuntimeError, ValueError) as exc:
            raise NeuroLocError(f"{where}: feature extraction failed ({exc})") from None
        seconds["features"] = time.perf_counter() - start
        start = time.perf_counter()
        _match(pycolmap, database, pairs, work, options)
        seconds["matching"] = time.perf_counter() - start
        start = time.perf_counter()
        models = _map(pycolmap, database, images, work, options, n=n)
        seconds["mapping"] = time.perf_counter() - start
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    registered = 0 if best is None else int(best.num_reg_images())
    if registered < max(MIN_IMAGES, options.min_registered * n):
        why = (
            _why(pycolmap, database, images, names)
            if registered == 0
            else (
                f"under --min-registered {options.min_registered:g} of them ({len(models)} separate models: "
                "too little overlap between parts of the capture)"
            )
        )
        raise CaptureError(f"{where}: {registered} of {n} images registered: {why}")
    return SfmResult(best, n, matching, len(pairs), seconds)
