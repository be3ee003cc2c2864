"""The node's parameters: declarations (defaults, descriptions, ranges) and validation, without ROS.

`neuroloc_ros.node` turns `parameter_specs()` into rclpy declarations and `NodeSettings.from_values`
into the set-parameters check, so a bad value is rejected with the `ValueError`'s message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from neuroloc_ros.resources import bundled

DEVICES = ("cpu", "cuda", "auto")
TRANSPORTS = ("raw", "compressed")
IMAGE_QOS = ("sensor_data", "reliable", "system_default")
IDENTITY_EXTRINSIC = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)

# Variances used when the model file has no validation statistics and no
# pose_covariance_diagonal is set: 1 m standard deviation per axis, 0.3 rad (about 17 deg) per axis.
FALLBACK_COVARIANCE_DIAGONAL = (1.0, 1.0, 1.0, 0.09, 0.09, 0.09)

# Parameters whose change means loading (and test-running) a model before it is swapped in.
MODEL_PARAMETERS = frozenset({"model_path", "device", "num_threads"})
# Parameters whose change means a new image subscription.
SUBSCRIPTION_PARAMETERS = frozenset({"input_transport", "image_qos"})


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter; `dynamic_typing` lets an empty-list default take a double array."""

    name: str
    default: Any
    description: str
    value_range: tuple[float, float] | None = None
    read_only: bool = False
    dynamic_typing: bool = False


def default_model_path() -> str:
    """The bundled demo model: <share>/neuroloc_ros/models/demo.pt, else the repository's models/."""
    return str(bundled("models/demo.pt"))


def parameter_specs() -> tuple[ParameterSpec, ...]:
    """Every parameter of neuroloc_node, in declaration order."""
    return (
        ParameterSpec(
            "model_path",
            default_model_path(),
            "exported NeuroLoc model (.pt); a change is "
            "loaded and run once before it replaces the serving model",
        ),
        ParameterSpec("device", "cpu", f"inference device: {' | '.join(DEVICES)}"),
        ParameterSpec("num_threads", 0, "CPU threads for inference (0 = torch default)", (0, 256)),
        ParameterSpec("global_frame_id", "map", "frame_id of every output header"),
        ParameterSpec("base_frame_id", "base_link", "the robot frame whose pose ~/pose reports"),
        ParameterSpec(
            "camera_to_base",
            list(IDENTITY_EXTRINSIC),
            "pose of base_frame_id in the "
            "camera frame, x y z qx qy qz qw; the output is camera pose * camera_to_base",
        ),
        ParameterSpec(
            "input_transport",
            "raw",
            f"image (sensor_msgs/Image) or image/compressed: {' | '.join(TRANSPORTS)}",
        ),
        ParameterSpec("image_qos", "sensor_data", f"input QoS, depth 1: {' | '.join(IMAGE_QOS)}"),
        ParameterSpec(
            "pose_covariance_diagonal",
            [],
            "6 variances (x y z roll pitch yaw, all > 0) "
            "for ~/pose_with_covariance; [] = the model's validation RMS errors squared",
            dynamic_typing=True,
        ),
        ParameterSpec("max_rate_hz", 0.0, "highest inference rate (0 = as fast as it can)", (0.0, 1000.0)),
        ParameterSpec("online_memory", False, "let the Hebbian memory keep learning from served frames"),
        ParameterSpec("publish_grid", True, "publish ~/grid_cell and ~/grid_index"),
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


def _finite(name: str, values: Any, length: int) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{name} needs {length} finite numbers, got {values!r}") from None
    if len(values) != length or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} needs {length} finite numbers, got {list(values)}")
    return values


@dataclass(frozen=True)
class NodeSettings:
    """Validated parameter values, as the node uses them."""

    model_path: str
    device: str
    num_threads: int
    global_frame_id: str
    base_frame_id: str
    camera_to_base: tuple[float, ...]
    input_transport: str
    image_qos: str
    pose_covariance_diagonal: tuple[float, ...] | None
    max_rate_hz: float
    online_memory: bool
    publish_grid: bool
    autostart: bool

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> NodeSettings:
        """Check every value; raise ValueError with the reason for the first bad one."""
        for name in ("model_path", "global_frame_id", "base_frame_id"):
            if not str(values[name]).strip():
                raise ValueError(f"{name} must not be empty")
        extrinsic = _finite("camera_to_base", values["camera_to_base"], 7)
        if math.hypot(*extrinsic[3:]) < 1e-6:
            raise ValueError("camera_to_base quaternion (qx qy qz qw) has zero norm")
        covariance = values["pose_covariance_diagonal"]
        if isinstance(covariance, (list, tuple)) and len(covariance) == 0:
            covariance = None
        if covariance is not None:
            covariance = _finite("pose_covariance_diagonal", covariance, 6)
            if min(covariance) <= 0.0:
                raise ValueError(f"pose_covariance_diagonal values must all be > 0, got {list(covariance)}")
        if int(values["num_threads"]) < 0:
            raise ValueError(f"num_threads {values['num_threads']} must be >= 0")
        if not 0.0 <= float(values["max_rate_hz"]) < math.inf:
            raise ValueError(f"max_rate_hz {values['max_rate_hz']} must be >= 0")
        return cls(
            model_path=str(values["model_path"]),
            device=_choice("device", values["device"], DEVICES),
            num_threads=int(values["num_threads"]),
            global_frame_id=str(values["global_frame_id"]),
            base_frame_id=str(values["base_frame_id"]),
            camera_to_base=extrinsic,
            input_transport=_choice("input_transport", values["input_transport"], TRANSPORTS),
            image_qos=_choice("image_qos", values["image_qos"], IMAGE_QOS),
            pose_covariance_diagonal=covariance,
            max_rate_hz=float(values["max_rate_hz"]),
            online_memory=bool(values["online_memory"]),
            publish_grid=bool(values["publish_grid"]),
            autostart=bool(values["autostart"]),
        )


def covariance_diagonal(settings: NodeSettings, metadata: dict[str, Any]) -> tuple[float, ...]:
    """Variances for ~/pose_with_covariance: the parameter, else validation RMSE^2, else the fallback."""
    if settings.pose_covariance_diagonal is not None:
        return settings.pose_covariance_diagonal
    validation = metadata.get("validation") or {}
    try:
        rmse = [*validation["position_rmse_m"], *validation["orientation_rmse_rad"]]
        variances = tuple(float(v) ** 2 for v in rmse)
    except (KeyError, TypeError, ValueError):
        return FALLBACK_COVARIANCE_DIAGONAL
    if len(variances) != 6 or not all(math.isfinite(v) and v > 0 for v in variances):
        return FALLBACK_COVARIANCE_DIAGONAL
    return variances
