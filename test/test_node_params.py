from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from neuroloc_ros.node.params import (
    FALLBACK_COVARIANCE_DIAGONAL,
    NodeSettings,
    covariance_diagonal,
    parameter_specs,
)


def defaults() -> dict:
    return {spec.name: spec.default for spec in parameter_specs()}


def test_defaults_are_valid_and_described():
    settings = NodeSettings.from_values(defaults())
    assert settings.model_path.endswith("models/demo.pt")
    assert settings.uses_model_covariance
    assert settings.camera_to_base == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert all(spec.description for spec in parameter_specs())
    assert {spec.name for spec in parameter_specs()} == set(defaults())


def test_covariance_comes_from_validation_rmse_squared():
    settings = NodeSettings.from_values(defaults())
    metadata = {"validation": {"position_rmse_m": [0.5, 1.0, 2.0], "orientation_rmse_rad": [0.1, 0.2, 0.3]}}
    assert covariance_diagonal(settings, metadata) == pytest.approx([0.25, 1.0, 4.0, 0.01, 0.04, 0.09])


@pytest.mark.parametrize(
    "validation",
    [None, {}, {"position_rmse_m": [1.0, 1.0], "orientation_rmse_rad": [0.1, 0.1, 0.1]}],
)
def test_covariance_falls_back_without_usable_statistics(validation):
    settings = NodeSettings.from_values(defaults())
    assert covariance_diagonal(settings, {"validation": validation}) == FALLBACK_COVARIANCE_DIAGONAL


def test_covariance_parameter_wins():
    settings = replace(NodeSettings.from_values(defaults()), pose_covariance_diagonal=(1.0,) * 6)
    metadata = {"validation": {"position_rmse_m": [0.5] * 3, "orientation_rmse_rad": [0.1] * 3}}
    assert covariance_diagonal(settings, metadata) == (1.0,) * 6


@pytest.mark.parametrize(
    ("name", "value", "reason"),
    [
        ("camera_to_base", [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0, 1.0], "finite"),
        ("base_frame_id", "  ", "must be a non-empty string"),
        ("max_rate_hz", float("inf"), "not in"),
        ("pose_covariance_diagonal", [1.0, 2.0], "needs 6 finite numbers"),
    ],
)
def test_bad_values_raise_with_a_reason(name, value, reason):
    with pytest.raises(ValueError, match=reason):
        NodeSettings.from_values(defaults() | {name: value})


def test_every_parameter_is_documented_in_the_node_page_and_the_example_file():
    root = Path(__file__).resolve().parents[1]
    reference = (root / "docs" / "node.md").read_text()  # the parameter table (test_docs.py: defaults too)
    example = yaml.safe_load((root / "config" / "neuroloc.yaml").read_text())["neuroloc"]["ros__parameters"]
    for spec in parameter_specs():
        assert f"| `{spec.name}` |" in reference, spec.name
        if spec.name != "model_path":  # the example leaves the bundled model
            assert spec.name in example, spec.name
            assert type(example[spec.name]) is type(spec.default), spec.name
