"""The files a nav2 user wires in: the launch file, the parameters file, robot_localization, rviz.

The launch package is not in our wheel set, so the launch file is read as Python source: every
parameter it sets, and every key of config/neuroloc.yaml, must be one the node declares.
"""

import ast
from pathlib import Path

import yaml

from neuroloc_ros.node.params import parameter_specs

ROOT = Path(__file__).parents[1]
DECLARED = {spec.name for spec in parameter_specs()}


def launch_node_call() -> ast.Call:
    tree = ast.parse((ROOT / "launch" / "neuroloc.launch.py").read_text())
    calls = [
        n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "LifecycleNode"
    ]
    assert len(calls) == 1
    return calls[0]


def test_the_launch_file_starts_our_node_and_sets_only_declared_parameters():
    call = launch_node_call()
    keywords = {k.arg: k.value for k in call.keywords}
    assert ast.literal_eval(keywords["package"]) == "neuroloc_ros"
    assert ast.literal_eval(keywords["executable"]) == "neuroloc_node"
    assert ast.literal_eval(keywords["name"]) == "neuroloc"
    dicts = [d for d in ast.walk(keywords["parameters"]) if isinstance(d, ast.Dict)]
    names = {ast.literal_eval(k) for d in dicts for k in d.keys}
    assert names
    assert names <= DECLARED, names - DECLARED
    remaps = [ast.literal_eval(t.elts[0]) for t in keywords["remappings"].elts]
    assert remaps == ["image"]


def test_the_example_parameters_are_all_declared():
    params = yaml.safe_load((ROOT / "config" / "neuroloc.yaml").read_text())["neuroloc"]["ros__parameters"]
    assert set(params) <= DECLARED, set(params) - DECLARED


def test_robot_localization_fuses_our_covariance_pose_with_a_history_longer_than_the_latency():
    ekf = yaml.safe_load((ROOT / "config" / "robot_localization.yaml").read_text())
    params = next(iter(ekf.values()))["ros__parameters"]
    assert params["pose0"] == "/neuroloc/pose_with_covariance"
    assert params["pose0_rejection_threshold"] > 0
    assert params["smooth_lagged_data"] is True
    assert params["history_length"] > 0.25  # above the node's p90 latency, README "Measured numbers"
    assert params["world_frame"] == params["map_frame"] == "map"
    assert len(params["pose0_config"]) == 15


def test_the_rviz_config_shows_the_topics_the_node_publishes():
    rviz = yaml.safe_load((ROOT / "config" / "neuroloc.rviz").read_text())
    topics = {d["Topic"]["Value"] for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert {"/neuroloc/pose", "/neuroloc/pose_with_covariance", "/neuroloc/grid_cell"} <= topics


def test_setup_installs_the_launch_and_rviz_files():
    source = (ROOT / "setup.py").read_text()
    assert '_files("launch", "*.launch.py")' in source
    assert '_files("config", "*.rviz")' in source
