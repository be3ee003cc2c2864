"""Localization metrics over per-frame results: errors, thresholds and grid accuracy.

`FrameResults` is the plain data every evaluator produces (`neuroloc eval`, `bag-eval`, `replay`):
per-frame arrays of true and predicted poses (positions in metres, orientations as camera-to-world
quaternions w x y z) plus optional grid indices and extra columns. `summarize` turns it into the
numbers the paper reports:

- translation error |p - p_hat| (m) and rotation error 2 acos(|q . q_hat|) (deg) per frame;
- their median and mean, the share of frames within 5 cm/5 deg, 25 cm/2 deg, 50 cm/5 deg and
  5 m/10 deg (both conditions), the grid accuracy (share of frames whose predicted cell is the
  true one; None without grid indices);
- per-axis RMS of the position error (m) and of the rotation error vector (rad), the rotation
  vector of q_true^-1 q_pred (angle times axis, in the true camera frame);
- `near_fold`: rotation errors of the frames whose true |w| < 0.1 (a half turn from the world
  axes, where the paper's w >= 0 log-quaternion target flips) against those with |w| >= 0.3;
- `uncertainty` (when the frames carry the model's `sigma_position_m`, `sigma_rotation_deg` and
  `confidence` columns): the share of frames whose position error lies inside the 95 % ellipsoid
  of the predicted covariance (and the same for rotation), the Spearman rank correlation of
  confidence with the errors (negative is good), and the sparsification curve: the median errors
  of the most confident x % of the frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from msg_adapters.pose import canonical, rotation_error_deg, rotation_error_vectors
from neuroloc_ros.errors import NeuroLocError

CHI2_3_95 = 7.814727903251178  # 0.95 quantile of chi-square, 3 degrees of freedom
SPARSIFICATION_KEEP = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)
NEAR_FOLD_W = 0.1
FAR_FOLD_W = 0.3
# (metres, degrees): a frame counts when both errors are within the pair.
THRESHOLDS = ((0.05, 5.0), (0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def threshold_name(metres: float, degrees: float) -> str:
    """Key of a threshold pair in summaries: '5cm_5deg', '5m_10deg'."""
    distance = f"{round(metres * 100)}cm" if metres < 1.0 else f"{metres:g}m"
    return f"{distance}_{degrees:g}deg"


@dataclass
class FrameResults:
    """Per-frame arrays of one method on one scene (N frames, in evaluation order).

    true_grid_index / pred_grid_index are flat cell indices (N,) or None where the method has no
    grid; `extra` holds further (N,) columns (e.g. latency_ms) that go into per_frame.csv.
    """

    timestamps_ns: np.ndarray
    sequence: np.ndarray
    true_position: np.ndarray
    true_orientation: np.ndarray
    pred_position: np.ndarray
    pred_orientation: np.ndarray
    true_grid_index: np.ndarray | None = None
    pred_grid_index: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.timestamps_ns = np.asarray(self.timestamps_ns, dtype=np.int64).reshape(-1)
        n = len(self.timestamps_ns)
        self.sequence = np.asarray(self.sequence, dtype=str).reshape(-1)
        self.true_position = _rows(self.true_position, 3, "true_position", n)
        self.pred_position = _rows(self.pred_position, 3, "pred_position", n)
        self.true_orientation = canonical(_rows(self.true_orientation, 4, "true_orientation", n))
        self.pred_orientation = canonical(_rows(self.pred_orientation, 4, "pred_orientation", n))
        if len(self.sequence) != n:
            raise NeuroLocError(f"frame results: {len(self.sequence)} sequence names for {n} frames")
        if (self.true_grid_index is None) != (self.pred_grid_index is None):
            raise NeuroLocError("frame results: give both true and predicted grid indices or neither")
        if self.true_grid_index is not None:
            self.true_grid_index = _column(self.true_grid_index, "true_grid_index", n).astype(np.int64)
            self.pred_grid_index = _column(self.pred_grid_index, "pred_grid_index", n).astype(np.int64)
        self.extra = {k: _column(v, k, n) for k, v in self.extra.items()}

    def __len__(self) -> int:
        return len(self.timestamps_ns)


def _rows(a: ArrayLike, width: int, name: str, n: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (n, width):
        raise NeuroLocError(f"frame results: {name} has shape {a.shape}, expected ({n}, {width})")
    return a


def _column(a: ArrayLike, name: str, n: int) -> np.ndarray:
    a = np.asarray(a)
    if a.shape != (n,):
        raise NeuroLocError(f"frame results: {name} has shape {a.shape}, expected ({n},)")
    return a


def translation_errors(true_position: ArrayLike, pred_position: ArrayLike) -> np.ndarray:
    """Euclidean distance (N,) in metres."""
    return np.linalg.norm(np.asarray(pred_position, float) - np.asarray(true_position, float), axis=-1)


def per_frame_errors(frames: FrameResults) -> tuple[np.ndarray, np.ndarray]:
    """(translation error m, rotation error deg), each (N,)."""
    return (
        translation_errors(frames.true_position, frames.pred_position),
        rotation_error_deg(frames.true_orientation, frames.pred_orientation),
    )


def error_summary(position_err: np.ndarray, rotation_err: np.ndarray) -> dict[str, Any]:
    """Median, mean and threshold shares of per-frame errors (m, deg)."""
    if len(position_err) == 0:
        raise NeuroLocError("metrics: no frames to summarise")
    return {
        "frames": len(position_err),
        "median_position_m": float(np.median(position_err)),
        "mean_position_m": float(np.mean(position_err)),
        "median_rotation_deg": float(np.median(rotation_err)),
        "mean_rotation_deg": float(np.mean(rotation_err)),
        "within": {
            threshold_name(m, d): float(np.mean((position_err <= m) & (rotation_err <= d)))
            for m, d in THRESHOLDS
        },
    }


def gating_summary(
    position_err: np.ndarray, rotation_err: np.ndarray, accepted: np.ndarray
) -> dict[str, Any]:
    """The share of frames a gate kept, and median / 95th-percentile errors of all frames and of those."""

    def stats(keep: np.ndarray) -> dict[str, float | int] | None:
        if not keep.any():
            return None
        p, r = position_err[keep], rotation_err[keep]
        return {
            "frames": int(keep.sum()),
            "median_position_m": float(np.median(p)),
            "p95_position_m": float(np.percentile(p, 95)),
            "median_rotation_deg": float(np.median(r)),
            "p95_rotation_deg": float(np.percentile(r, 95)),
        }

    accepted = np.asarray(accepted, dtype=bool)
    return {
        "kept_share": float(accepted.mean()) if len(accepted) else 0.0,
        "all": stats(np.ones_like(accepted)),
        "kept": stats(accepted),
    }


def format_gating(gating: dict[str, Any]) -> str:
    """One line: the share kept and the error of all frames -> the kept ones."""
    all_, kept = gating["all"], gating["kept"]
    if kept is None:
        return f"gating: kept none of {all_['frames']} frames"
    return (
        f"gating: kept {100 * gating['kept_share']:.1f} % of {all_['frames']} frames; position median "
        f"{all_['median_position_m']:.3f} -> {kept['median_position_m']:.3f} m, p95 "
        f"{all_['p95_position_m']:.3f} -> {kept['p95_position_m']:.3f} m; rotation median "
        f"{all_['median_rotation_deg']:.2f} -> {kept['median_rotation_deg']:.2f} deg, p95 "
        f"{all_['p95_rotation_deg']:.2f} -> {kept['p95_rotation_deg']:.2f} deg"
    )


def summarize(frames: FrameResults) -> dict[str, Any]:
    """Every metric of one method on one scene (see the module docstring); JSON-able."""
    position_err, rotation_err = per_frame_errors(frames)
    summary = error_summary(position_err, rotation_err)
    summary["grid_accuracy"] = (
        None
        if frames.true_grid_index is None
        else float(np.mean(frames.true_grid_index == frames.pred_grid_index))
    )
    axis_err = frames.pred_position - frames.true_position
    rot_vec = rotation_error_vectors(frames.true_orientation, frames.pred_orientation)
    summary["position_rmse_m"] = np.sqrt(np.mean(axis_err**2, axis=0)).tolist()
    summary["orientation_rmse_rad"] = np.sqrt(np.mean(rot_vec**2, axis=0)).tolist()
    summary["near_fold"] = near_fold(frames.true_orientation, rotation_err)
    summary["uncertainty"] = uncertainty_summary(frames.extra, position_err, rotation_err)
    return summary


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two (N,) arrays (average ranks for ties)."""

    def ranks(x: np.ndarray) -> np.ndarray:
        order = np.argsort(x, kind="stable")
        starts = np.r_[0, np.flatnonzero(np.diff(x[order])) + 1]
        ends = np.r_[starts[1:], len(x)]
        r = np.empty(len(x))
        for start, end in zip(starts, ends, strict=True):
            r[order[start:end]] = (start + end - 1) / 2.0
        return r

    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    if ra.std() == 0 or rb.std() == 0:
        return 0.0
    return float(np.corrcoef(ra, rb)[0, 1])


def sparsification(confidence: np.ndarray, errors: np.ndarray) -> list[float]:
    """Median error of the most confident x % of the frames, for x in SPARSIFICATION_KEEP."""
    order = np.argsort(-confidence, kind="stable")
    return [
        float(np.median(errors[order[: max(1, round(keep * len(errors)))]])) for keep in SPARSIFICATION_KEEP
    ]


def uncertainty_summary(
    extra: dict[str, np.ndarray], position_err: np.ndarray, rotation_err: np.ndarray
) -> dict[str, Any] | None:
    """How well the model's per-frame uncertainty tells good frames from bad (None without it)."""
    if not {"sigma_position_m", "sigma_rotation_deg", "confidence"} <= set(extra):
        return None
    sigma_p = np.maximum(np.asarray(extra["sigma_position_m"], float), 1e-12)
    sigma_r = np.maximum(np.asarray(extra["sigma_rotation_deg"], float), 1e-12)
    confidence = np.asarray(extra["confidence"], float)
    return {
        "inside_95_position": float(np.mean(position_err**2 <= CHI2_3_95 * sigma_p**2)),
        "inside_95_rotation": float(np.mean(rotation_err**2 <= CHI2_3_95 * sigma_r**2)),
        "spearman_confidence_position": spearman(confidence, position_err),
        "spearman_confidence_rotation": spearman(confidence, rotation_err),
        "median_sigma_position_m": float(np.median(sigma_p)),
        "median_sigma_rotation_deg": float(np.median(sigma_r)),
        "sparsification_keep": list(SPARSIFICATION_KEEP),
        "sparsification_position_m": sparsification(confidence, position_err),
        "sparsification_rotation_deg": sparsification(confidence, rotation_err),
    }


def near_fold(true_orientation: np.ndarray, rotation_err: np.ndarray) -> dict[str, Any]:
    """Rotation errors (deg) of frames with true |w| < 0.1 against those with |w| >= 0.3.

    `mean_ratio` and `median_ratio` (near / far) are None when either group is empty.
    """
    w = np.abs(true_orientation[:, 0])
    near, far = rotation_err[w < NEAR_FOLD_W], rotation_err[w >= FAR_FOLD_W]
    out: dict[str, Any] = {"near_frames": len(near), "far_frames": len(far)}
    for name, group in (("near", near), ("far", far)):
        out[f"{name}_mean_rotation_deg"] = float(np.mean(group)) if len(group) else None
        out[f"{name}_median_rotation_deg"] = float(np.median(group)) if len(group) else None
    both = len(near) and len(far)
    out["mean_ratio"] = float(np.mean(near) / max(np.mean(far), 1e-9)) if both else None
    out["median_ratio"] = float(np.median(near) / max(np.median(far), 1e-9)) if both else None
    return out


def ellipsoid_coverage(errors_N3: np.ndarray, covariances_N33: np.ndarray) -> float:
    """The share of frames whose error lies inside their own 95 % ellipsoid (full 3 x 3 Mahalanobis)."""
    inverse = np.linalg.inv(covariances_N33)
    d2 = np.einsum("ni,nij,nj->n", errors_N3, inverse, errors_N3)
    return float(np.mean(d2 <= CHI2_3_95))


def refined_uncertainty(
    frames: FrameResults, covariances_N66: np.ndarray, confidence: np.ndarray, refined: np.ndarray
) -> dict[str, Any]:
    """How well refined frames' own covariance and confidence hold: over all frames and refined ones.

    Coverage is the full Mahalanobis test of each 3 x 3 block (position; rotation about the map axes),
    the test the covariance is calibrated with; Spearman ranks the confidence against the errors.
    """
    position_err, rotation_err = per_frame_errors(frames)
    e_pos = frames.pred_position - frames.true_position
    e_rot = rotation_error_vectors(frames.true_orientation, frames.pred_orientation)
    out: dict[str, Any] = {}
    for name, keep in (("all", np.ones(len(refined), bool)), ("refined", refined.astype(bool))):
        if keep.sum() < 2:
            continue
        out[name] = {
            "frames": int(keep.sum()),
            "inside_95_position": ellipsoid_coverage(e_pos[keep], covariances_N66[keep, :3, :3]),
            "inside_95_rotation": ellipsoid_coverage(e_rot[keep], covariances_N66[keep, 3:, 3:]),
            "spearman_confidence_position": spearman(confidence[keep], position_err[keep]),
            "spearman_confidence_rotation": spearman(confidence[keep], rotation_err[keep]),
        }
    return out
