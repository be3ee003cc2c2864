"""Metrics and baselines against values computed by hand."""

import math

import numpy as np
import pytest

from msg_adapters.pose import quat_multiply, rotation_error_vectors
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.evaluation.baselines import Retrieval, mean_orientation, thumbnail
from neuroloc_ros.evaluation.metrics import FrameResults, summarize

IDENTITY = [1.0, 0.0, 0.0, 0.0]


def about_z(deg: float) -> list[float]:
    half = math.radians(deg) / 2
    return [math.cos(half), 0.0, 0.0, math.sin(half)]


def frames(true_p, pred_p, true_q, pred_q, *, true_grid=None, pred_grid=None) -> FrameResults:
    n = len(true_p)
    return FrameResults(
        timestamps_ns=np.arange(n) * 100,
        sequence=["a"] * n,
        true_position=true_p,
        true_orientation=true_q,
        pred_position=pred_p,
        pred_orientation=pred_q,
        true_grid_index=true_grid,
        pred_grid_index=pred_grid,
    )


def test_errors_thresholds_and_grid_accuracy_match_hand_computed_values():
    true_p = np.zeros((4, 3))
    # translation errors 0.03, 0.2, 5 (3-4-0 triangle) and 0.4 m
    pred_p = np.array([[0.03, 0, 0], [0, 0.2, 0], [3.0, 4.0, 0], [0, 0, 0.4]])
    # rotation errors 1, 3, 90 and 4 degrees; -q for the last one must count like q
    pred_q = np.array([about_z(1), about_z(3), about_z(90), -np.array(about_z(4))])
    result = summarize(
        frames(true_p, pred_p, [IDENTITY] * 4, pred_q, true_grid=[1, 2, 3, 4], pred_grid=[1, 2, 0, 4])
    )
    assert result["frames"] == 4
    assert result["median_position_m"] == pytest.approx((0.2 + 0.4) / 2)
    assert result["mean_position_m"] == pytest.approx((0.03 + 0.2 + 5.0 + 0.4) / 4)
    assert result["median_rotation_deg"] == pytest.approx(3.5)
    assert result["mean_rotation_deg"] == pytest.approx((1 + 3 + 90 + 4) / 4)
    # 5cm/5deg: frame 0; 25cm/2deg: frame 0; 50cm/5deg: frames 0, 1, 3; 5m/10deg: 0, 1, 3 (90 deg fails)
    assert result["within"] == pytest.approx(
        {"5cm_5deg": 0.25, "25cm_2deg": 0.25, "50cm_5deg": 0.75, "5m_10deg": 0.75}
    )
    assert result["grid_accuracy"] == pytest.approx(0.75)
    rmse_x = math.sqrt((0.03**2 + 9.0) / 4)
    assert result["position_rmse_m"] == pytest.approx([rmse_x, math.sqrt((0.04 + 16.0) / 4), 0.2])
    rot_z = math.sqrt(sum(math.radians(d) ** 2 for d in (1, 3, 90, 4)) / 4)
    assert result["orientation_rmse_rad"] == pytest.approx([0.0, 0.0, rot_z], abs=1e-9)


def test_rotation_error_vector_is_expressed_in_the_world_frame():
    # true: 90 deg about z; predicted: that, then 10 deg about the camera's own x axis,
    # which the true rotation turns onto the world's y axis
    true_q = np.array([about_z(90)])
    half = math.radians(10) / 2
    local_x = np.array([math.cos(half), math.sin(half), 0.0, 0.0])
    pred_q = quat_multiply(true_q, local_x)
    assert rotation_error_vectors(true_q, pred_q)[0] == pytest.approx([0, math.radians(10), 0], abs=1e-9)


def test_without_grid_indices_the_grid_accuracy_is_none():
    one = frames(np.zeros((1, 3)), np.ones((1, 3)), [IDENTITY], [IDENTITY])
    assert summarize(one)["grid_accuracy"] is None


def test_mismatched_shapes_raise_a_one_line_error():
    with pytest.raises(NeuroLocError, match=r"pred_position has shape \(2, 3\), expected \(3, 3\)"):
        frames(np.zeros((3, 3)), np.zeros((2, 3)), [IDENTITY] * 3, [IDENTITY] * 3)
    with pytest.raises(NeuroLocError, match="both true and predicted grid"):
        frames(np.zeros((1, 3)), np.zeros((1, 3)), [IDENTITY], [IDENTITY], true_grid=[0])


def test_mean_orientation_ignores_the_quaternion_sign_and_averages_symmetric_rotations():
    q = np.array([about_z(20), -np.array(about_z(-20)), about_z(0)])
    assert mean_orientation(q) == pytest.approx(IDENTITY, abs=1e-12)


def test_retrieval_returns_the_pose_of_the_most_similar_thumbnail():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(3, 48, 64, 3), dtype=np.uint8)
    positions = np.arange(9.0).reshape(3, 3)
    retrieval = Retrieval(np.stack([thumbnail(im) for im in images]), positions, np.tile(IDENTITY, (3, 1)))
    # a brighter, noisier copy of image 2 still finds image 2 (thumbnails are mean/norm invariant)
    query = np.clip(images[2].astype(int) * 1.2 + 10 + rng.integers(-5, 6, images[2].shape), 0, 255)
    p, _ = retrieval.query(thumbnail(query.astype(np.uint8))[None])
    assert p[0] == pytest.approx(positions[2])


def test_uncertainty_summary_counts_the_95_ellipsoid_and_ranks_confidence():
    from neuroloc_ros.evaluation.metrics import spearman, uncertainty_summary

    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.05, 1.0, 4000)
    position_err = np.linalg.norm(rng.normal(size=(4000, 3)) * sigma[:, None], axis=1)  # 3-D Gaussian
    rotation_err = np.degrees(position_err)
    extra = {
        "sigma_position_m": sigma,
        "sigma_rotation_deg": np.degrees(sigma),
        "confidence": 1 / (1 + sigma),
    }
    summary = uncertainty_summary(extra, position_err, rotation_err)
    assert summary["inside_95_position"] == pytest.approx(0.95, abs=0.015)
    assert summary["spearman_confidence_position"] < -0.4
    curve = summary["sparsification_position_m"]
    assert curve[0] == pytest.approx(np.median(position_err))
    assert curve[-1] < 0.5 * curve[0]
    halved = uncertainty_summary({**extra, "sigma_position_m": sigma / 2}, position_err, rotation_err)
    assert halved["inside_95_position"] < 0.7  # an over-confident covariance is caught
    assert uncertainty_summary({}, position_err, rotation_err) is None
    assert spearman(np.array([1.0, 2.0, 2.0, 3.0]), np.array([4.0, 3.0, 3.0, 1.0])) == pytest.approx(-1.0)
