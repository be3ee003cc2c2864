"""The node's parameters: declarations (type, default, description, range) and validation, without ROS.

`neuroloc_node` turns `parameter_specs()` into rclpy declarations and `NodeSettings.from_values` into
the set-parameters check, so a bad value is rejected with the `ValueError`'s message. Every parameter
has one fixed type, the type of its default: a value of another type is refused by rclpy itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from msg_adapters.image import ImageLimits
from neuroloc_ros.modelfile.precision import AUTO, PRECISION_CHOICES
from neuroloc_ros.modelfile.reader import FALLBACK_COVARIANCE_DIAGONAL, validation_variances
from neuroloc_ros.node.gating import GateSettings
from neuroloc_ros.resources import bundled
from neuroloc_ros.sitemap.localize import RefineOptions
from neuroloc_ros.sitemap.pipeline import MAP_BESIDE_MODEL, resolve_map_path

__all__ = [
    "DEFAULT_INTRINSICS_TOLERANCE",
    "FALLBACK_COVARIANCE_DIAGONAL",
    "MIN_RATE_HZ",
    "MODEL_COVARIANCE",
    "MODEL_PARAMETERS",
    "REFINE_PARAMETERS",
    "SUBSCRIPTION_PARAMETERS",
    "NodeSettings",
    "ParameterSpec",
    "covariance_diagonal",
    "default_model_path",
    "parameter_specs",
]

DEVICES = ("cpu", "cuda", "auto")
TRANSPORTS = ("raw", "compressed")
IMAGE_QOS = ("sensor_data", "reliable", "system_default")
IDENTITY_EXTRINSIC = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)

# pose_covariance_diagonal's value for "the model's covariance": the per-frame one of a calibrated
# model file, else its validation RMS errors squared, else FALLBACK_COVARIANCE_DIAGONAL.
MODEL_COVARIANCE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

# The default intrinsics_tolerance: 1 % of the image width.
DEFAULT_INTRINSICS_TOLERANCE = 0.01
# The lowest max_rate_hz other than 0 (no limit): a period of 1000 s, which any timer can wait.
MIN_RATE_HZ = 1e-3
MAX_PATH_CHARS = 4096

MAX_THREADS = 64
"""The most inference threads the node accepts: OpenMP ends the process, without a line, when it
cannot create the threads it is asked for (hundreds, on a small machine)."""
# Parameters whose change means loading (and test-running) a model before it is swapped in.
MODEL_PARAMETERS = frozenset({"model_path", "map_path", "device", "num_threads", "precision"})
# Parameters of the refinement, applied to the next frame.
REFINE_PARAMETERS = frozenset(
    {
        "refine_candidates",
        "refine_min_inliers",
        "refine_ransac_error_px",
        "refine_max_correction_m",
        "refine_max_correction_deg",
        "refine_strong_inliers",
    }
)
# Parameters whose change means a new image subscription.
SUBSCRIPTION_PARAMETERS = frozenset({"input_transport", "image_qos"})


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter; its type is the type of `default`."""

    name: str
    default: Any
    description: str
    value_range: tuple[float, float] | None = None
    read_only: bool = False


def default_model_path() -> str:
    """The bundled demo model: <share>/neuroloc_ros/models/demo.pt, else the repository's models/."""
    return str(bundled("models/demo.pt"))


def parameter_specs() -> tuple[ParameterSpec, ...]:
    """Every parameter of neuroloc_node, in declaration order."""
    limits, gate, refine = ImageLimits(), GateSettings(), RefineOptions()
    return (
        ParameterSpec(
            "model_path",
            default_model_path(),
            "exported NeuroLoc model (.pt); a change is loaded and run once before it replaces the "
            "serving model",
        ),
        ParameterSpec(
            "map_path",
            MAP_BESIDE_MODEL,
            "site map that refines the model's poses (neuroloc map build): 'auto' = the model's "
            "map beside it (MODEL.map; none there: NeuroLoc alone), '' = refinement off",
        ),
        ParameterSpec("device", "cpu", f"inference device: {' | '.join(DEVICES)}"),
        ParameterSpec(
            "num_threads",
            0,
            "CPU threads for inference (0 = the fastest of 1, 2, 4 ... cores, timed at load; above the "
            f"core count: a WARN; at most {MAX_THREADS})",
            (0, MAX_THREADS),
        ),
        ParameterSpec(
            "precision",
            AUTO,
            f"{' | '.join(PRECISION_CHOICES)}: auto runs a bf16 file in fp32 on a CPU without native "
            "bf16 (weights cast at load); fp32 / bf16 force one; as-stored runs the file as written",
        ),
        ParameterSpec("global_frame_id", "map", "frame_id of every output header"),
        ParameterSpec("base_frame_id", "base_link", "the robot frame whose pose ~/pose reports"),
        ParameterSpec(
            "camera_to_base",
            list(IDENTITY_EXTRINSIC),
            "pose of base_frame_id in the camera frame, x y z qx qy qz qw; the output is "
            "camera pose * camera_to_base",
        ),
        ParameterSpec(
            "input_transport",
            "raw",
            f"image (sensor_msgs/Image) or image/compressed: {' | '.join(TRANSPORTS)}",
        ),
        ParameterSpec("image_qos", "sensor_data", f"input QoS, depth 1: {' | '.join(IMAGE_QOS)}"),
        ParameterSpec(
            "pose_covariance_diagonal",
            list(MODEL_COVARIANCE),
            "6 variances (x y z roll pitch yaw, all > 0) for ~/pose_with_covariance; all six 0.0 = "
            "the model's covariance (per frame when calibrated, else the validation RMS errors squared)",
        ),
        ParameterSpec(
            "max_rate_hz",
            0.0,
            f"highest inference rate (0 = as fast as it can, else at least {MIN_RATE_HZ:g} Hz)",
            (0.0, 1000.0),
        ),
        ParameterSpec("online_memory", False, "let the Hebbian memory keep learning from served frames"),
        ParameterSpec("publish_grid", True, "publish ~/grid_cell and ~/grid_index"),
        ParameterSpec(
            "max_image_pixels",
            limits.max_pixels,
            "larger images (width x height, read from the header before decoding) are rejected",
            (1, 1_000_000_000),
        ),
        ParameterSpec(
            "max_image_aspect_ratio",
            limits.max_aspect_ratio,
            "images whose long side / short side is larger are rejected",
            (1.0, 1000.0),
        ),
        ParameterSpec(
            "adapt_intrinsics",
            True,
            "warp images whose camera_info differs from the training camera to it (false: serve "
            "them as they are, with an ERROR in /diagnostics)",
        ),
        ParameterSpec(
            "intrinsics_tolerance",
            DEFAULT_INTRINSICS_TOLERANCE,
            "the largest difference from the training camera served as it is: how far a corner of "
            "the image moves under the warp, as a share of its width",
            (0.0, 1.0),
        ),
        ParameterSpec(
            "refine_candidates",
            refine.candidates,
            "keyframes nearest NeuroLoc's pose whose 3D points the image is matched to",
            (1, 1000),
        ),
        ParameterSpec(
            "refine_min_inliers",
            refine.min_inliers,
            "PnP inliers a refined pose needs (fewer: NeuroLoc's pose, flagged as a fallback)",
            (6, 100_000),
        ),
        ParameterSpec(
            "refine_ransac_error_px",
            refine.ransac_error_px,
            "reprojection error (pixels) within which a match is a PnP inlier (at most 20: a looser "
            "threshold lets mismatches in as inliers and the covariance stops meaning anything)",
            (0.5, 20.0),
        ),
        ParameterSpec(
            "refine_max_correction_m",
            refine.max_correction_m,
            "a refined pose further from NeuroLoc's (in the map's units) needs overwhelming evidence "
            "(refine_strong_inliers); 0 = the map's own limit, 3x NeuroLoc's p90 error measured at build",
            (0.0, 1e6),
        ),
        ParameterSpec(
            "refine_max_correction_deg",
            refine.max_correction_deg,
            "the same for the rotation (0 = the map's own: 3x NeuroLoc's p90, 30 to 90 degrees)",
            (0.0, 180.0),
        ),
        ParameterSpec(
            "refine_strong_inliers",
            refine.strong_inliers,
            "PnP inliers (over a fifth of the image) that accept a pose beyond the correction limits "
            "(0 = never: the limits are a leash)",
            (0, 100_000),
        ),
        ParameterSpec(
            "min_confidence",
            gate.min_confidence,
            "frames of a calibrated model with a lower confidence are rejected (0 = off)",
            (0.0, 1.0),
        ),
        ParameterSpec(
            "max_jump_m",
            gate.max_jump_m,
            "a pose further than max_jump_m + max_speed_mps x (time since the last accepted pose) "
            "from the last accepted one is rejected (0 = off)",
            (0.0, 1000.0),
        ),
        ParameterSpec(
            "max_jump_deg",
            gate.max_jump_deg,
            "the same for the rotation, with max_turn_dps (0 = off)",
            (0.0, 180.0),
        ),
        ParameterSpec(
            "max_speed_mps", gate.max_speed_mps, "the robot's top speed, for max_jump_m", (0.0, 1000.0)
        ),
        ParameterSpec(
            "max_turn_dps", gate.max_turn_dps, "the robot's top turn rate, for max_jump_deg", (0.0, 36000.0)
        ),
        ParameterSpec("relocalize_frames", 5, "frames ~/relocalize averages into one /initialpose", (1, 100)),
        ParameterSpec(
            "relocalize_max_spread_m",
            0.5,
            "~/relocalize refuses when a frame's position is further than this from the average",
            (0.0, 1000.0),
        ),
        ParameterSpec(
            "relocalize_max_spread_deg",
            10.0,
            "~/relocalize refuses when a frame's rotation is further than this from the average",
            (0.0, 180.0),
        ),
        ParameterSpec(
            "relocalize_timeout_s", 10.0, "how long ~/relocalize waits for its frames", (0.1, 600.0)
        ),
        ParameterSpec(
            "initial_pose_on_start",
            False,
            "relocalize once after activation and publish the result on /initialpose",
        ),
        ParameterSpec(
            "autostart",
            True,
            "configure and activate on start-up (false: wait for a lifecycle manager)",
            read_only=True,
        ),
    )


def _choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} {value!r} is not one of {', '.join(choices)}")
    return value


def _string(name: str, value: Any) -> str:
    if not isinstance(value, str) or len(value) > MAX_PATH_CHARS:
        raise ValueError(f"{name} must be a string of at most {MAX_PATH_CHARS} characters")
    return value.strip()


def _finite(name: str, values: Any, length: int) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{name} needs {length} finite numbers, got {values!r}") from None
    if len(values) != length or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} needs {length} finite numbers, got {list(values)}")
    return values


def _in_range(name: str, value: Any, lo: float, hi: float) -> float:
    number = float(value)
    if not lo <= number <= hi:
        raise ValueError(f"{name} {value} is not in [{lo}, {hi}]")
    return number


@dataclass(frozen=True)
class NodeSettings:
    """Validated parameter values, as the node uses them."""

    model_path: str
    map_path: str
    device: str
    num_threads: int
    precision: str
    global_frame_id: str
    base_frame_id: str
    camera_to_base: tuple[float, ...]
    input_transport: str
    image_qos: str
    pose_covariance_diagonal: tuple[float, ...]
    max_rate_hz: float
    online_memory: bool
    publish_grid: bool
    max_image_pixels: int
    max_image_aspect_ratio: float
    adapt_intrinsics: bool
    intrinsics_tolerance: float
    refine_candidates: int
    refine_min_inliers: int
    refine_ransac_error_px: float
    refine_max_correction_m: float
    refine_max_correction_deg: float
    refine_strong_inliers: int
    min_confidence: float
    max_jump_m: float
    max_jump_deg: float
    max_speed_mps: float
    max_turn_dps: float
    relocalize_frames: int
    relocalize_max_spread_m: float
    relocalize_max_spread_deg: float
    relocalize_timeout_s: float
    initial_pose_on_start: bool
    autostart: bool

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> NodeSettings:
        """Check every value; raise ValueError with the reason for the first bad one."""
        for name in ("model_path", "global_frame_id", "base_frame_id"):
            if not isinstance(values[name], str) or not values[name].strip():
                raise ValueError(f"{name} must be a non-empty string")
        extrinsic = _finite("camera_to_base", values["camera_to_base"], 7)
        if math.hypot(*extrinsic[3:]) < 1e-6:
            raise ValueError("camera_to_base quaternion (qx qy qz qw) has zero norm")
        covariance = _finite("pose_covariance_diagonal", values["pose_covariance_diagonal"], 6)
        if covariance != MODEL_COVARIANCE and min(covariance) <= 0.0:
            raise ValueError(
                f"pose_covariance_diagonal values must all be > 0 (or all 0.0 for the model's), "
                f"got {list(covariance)}"
            )
        ranged = {spec.name: spec.value_range for spec in parameter_specs() if spec.value_range}
        numbers = {name: _in_range(name, values[name], *span) for name, span in ranged.items()}
        if 0.0 < numbers["max_rate_hz"] < MIN_RATE_HZ:
            raise ValueError(
                f"max_rate_hz {values['max_rate_hz']} is neither 0 (no limit) nor at least "
                f"{MIN_RATE_HZ:g} Hz (a period a timer can wait)"
            )
        return cls(
            model_path=values["model_path"],
            map_path=_string("map_path", values["map_path"]),
            device=_choice("device", values["device"], DEVICES),
            num_threads=int(numbers["num_threads"]),
            precision=_choice("precision", values["precision"], PRECISION_CHOICES),
            global_frame_id=values["global_frame_id"],
            base_frame_id=values["base_frame_id"],
            camera_to_base=extrinsic,
            input_transport=_choice("input_transport", values["input_transport"], TRANSPORTS),
            image_qos=_choice("image_qos", values["image_qos"], IMAGE_QOS),
            pose_covariance_diagonal=covariance,
            max_rate_hz=numbers["max_rate_hz"],
            online_memory=bool(values["online_memory"]),
            publish_grid=bool(values["publish_grid"]),
            max_image_pixels=int(numbers["max_image_pixels"]),
            max_image_aspect_ratio=numbers["max_image_aspect_ratio"],
            adapt_intrinsics=bool(values["adapt_intrinsics"]),
            intrinsics_tolerance=numbers["intrinsics_tolerance"],
            refine_candidates=int(numbers["refine_candidates"]),
            refine_min_inliers=int(numbers["refine_min_inliers"]),
            refine_ransac_error_px=numbers["refine_ransac_error_px"],
            refine_max_correction_m=numbers["refine_max_correction_m"],
            refine_max_correction_deg=numbers["refine_max_correction_deg"],
            refine_strong_inliers=int(numbers["refine_strong_inliers"]),
            min_confidence=numbers["min_confidence"],
            max_jump_m=numbers["max_jump_m"],
            max_jump_deg=numbers["max_jump_deg"],
            max_speed_mps=numbers["max_speed_mps"],
            max_turn_dps=numbers["max_turn_dps"],
            relocalize_frames=int(numbers["relocalize_frames"]),
            relocalize_max_spread_m=numbers["relocalize_max_spread_m"],
            relocalize_max_spread_deg=numbers["relocalize_max_spread_deg"],
            relocalize_timeout_s=numbers["relocalize_timeout_s"],
            initial_pose_on_start=bool(values["initial_pose_on_start"]),
            autostart=bool(values["autostart"]),
        )

    @property
    def image_limits(self) -> ImageLimits:
        """The decoding limits for msg_adapters."""
        return ImageLimits(self.max_image_pixels, self.max_image_aspect_ratio)

    @property
    def gate(self) -> GateSettings:
        """The gating thresholds."""
        return GateSettings(
            self.min_confidence, self.max_jump_m, self.max_jump_deg, self.max_speed_mps, self.max_turn_dps
        )

    @property
    def refine_options(self) -> RefineOptions:
        """The refinement's thresholds."""
        return replace(
            RefineOptions(),
            candidates=self.refine_candidates,
            min_inliers=self.refine_min_inliers,
            ransac_error_px=self.refine_ransac_error_px,
            max_correction_m=self.refine_max_correction_m,
            max_correction_deg=self.refine_max_correction_deg,
            strong_inliers=self.refine_strong_inliers,
        )

    def site_map_path(self) -> Path | None:
        """The map to load (neuroloc_ros.sitemap.pipeline.resolve_map_path), None for none."""
        return resolve_map_path(self.map_path, Path(self.model_path))

    @property
    def uses_model_covariance(self) -> bool:
        """pose_covariance_diagonal asks for the model's covariance."""
        return self.pose_covariance_diagonal == MODEL_COVARIANCE


def covariance_diagonal(settings: NodeSettings, metadata: dict[str, Any]) -> tuple[float, ...]:
    """Variances for ~/pose_with_covariance: the parameter, else validation RMSE^2, else the fallback."""
    if not settings.uses_model_covariance:
        return settings.pose_covariance_diagonal
    return validation_variances(metadata)
