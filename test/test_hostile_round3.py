"""Issue 19's hostile inputs to the command lines, each through a real process and real files:
one line naming the problem (exit 2, or 1 for the node, 130 for Ctrl-C), never a traceback."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

BIN = Path(sys.executable).parent
TINY = ["--backbone", "resnet18", "--feat-dim", "64", "--input-size", "32", "--batch-size", "8"]


def run(*args: str, program: str = "neuroloc", timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / program), *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def one_line(done: subprocess.CompletedProcess, code: int, expected: str) -> None:
    """Exit `code` with exactly one stderr line, containing `expected`."""
    assert done.returncode == code, (done.stdout, done.stderr)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert expected in lines[0], lines[0]
    assert "Traceback" not in done.stderr + done.stdout


def capture(root: Path, frames: list[dict], **top: object) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "transforms.json").write_text(json.dumps({**top, "frames": frames}))
    return root


def frame(file_path: str = "images/a.png", **intrinsics: object) -> dict:
    return {"file_path": file_path, "transform_matrix": np.eye(4).tolist(), **intrinsics}


# --- nerfstudio --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("top", "expected"),
    [
        ({"fl_x": "abc", "w": 64, "h": 48}, "frame 0: fl_x 'abc' is not a number"),
        ({"camera_angle_x": 0, "w": 64, "h": 48}, "frame 0: camera_angle_x 0 must be a finite number > 0"),
        ({"fl_x": 50.0, "cx": "nan", "cy": 24, "w": 64, "h": 48}, "cx 'nan' must be a finite number > 0"),
    ],
)
def test_nerfstudio_intrinsics_that_are_not_numbers_are_one_line(tmp_path: Path, top: dict, expected: str):
    root = capture(tmp_path / "capture", [frame(), frame("images/b.png")], **top)
    one_line(run("data", "info", "nerfstudio", str(root)), 2, expected)


def test_a_deeply_nested_transforms_json_is_one_line(tmp_path: Path):
    (tmp_path / "transforms.json").write_text("[" * 100_000 + "]" * 100_000)
    one_line(run("data", "info", "nerfstudio", str(tmp_path)), 2, "nested too deeply to read")


@pytest.mark.parametrize("file_path", ["../../../../etc/passwd", "/etc/hostname", "images/../../x.png"])
def test_nerfstudio_file_paths_outside_the_capture_are_refused(tmp_path: Path, file_path: str):
    root = capture(tmp_path / "capture", [frame(), frame(file_path)], fl_x=50.0, w=64, h=48)
    one_line(run("data", "info", "nerfstudio", str(root)), 2, f"file_path {file_path!r} lies outside")


# --- bench soak --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--minutes", "inf"], "argument --minutes: 'inf' must be a finite number"),
        (["--minutes", "1e300"], "--minutes 1e+300: at most 10080"),
        (["--domain-id", "99999"], "argument --domain-id: 99999 is not a ROS domain id (0 to 232)"),
    ],
)
def test_bench_soak_arguments_out_of_range_are_one_line(args: list[str], expected: str):
    one_line(run("bench", "soak", *args), 2, expected)


# --- neuroloc_node --params-file ----------------------------------------------------------------


def big_list(path: Path, values: int) -> Path:
    path.write_text("neuroloc:\n  ros__parameters:\n    x: [" + ", ".join(["1"] * values) + "]\n")
    return path


@pytest.mark.parametrize(
    ("name", "write", "expected"),
    [
        ("binary", lambda p: p.write_bytes(bytes(range(256)) * 8), "is not text (not UTF-8"),
        ("not_yaml", lambda p: p.write_text("a: [1, 2\n"), "is not YAML (did not find expected ',' or ']'"),
        ("a_list", lambda p: p.write_text("- 1\n- 2\n"), "is not a YAML mapping of node names"),
        ("ten_mb", lambda p: big_list(p, 3_333_320), "is {size} bytes, more than 1000000"),
        ("long_list", lambda p: big_list(p, 300_000), "has a list of 300000 values, more than 10000"),
    ],
)
def test_a_params_file_rcl_cannot_take_is_refused_before_rcl_reads_it(
    tmp_path: Path, ros_domain: int, name: str, write, expected: str
):
    path = tmp_path / f"{name}.yaml"
    write(path)
    started = time.monotonic()
    done = run("--ros-args", "--params-file", str(path), program="neuroloc_node", timeout=120)
    expected = expected.format(size=path.stat().st_size)
    one_line(done, 1, f"neuroloc_node: error: {path}: --params-file {expected}")
    assert time.monotonic() - started < 60  # rcl's parser takes minutes on these


# --- training ----------------------------------------------------------------------------------


def test_a_pretrained_backbone_with_non_finite_values_is_refused_at_load(synth_scene: Path, tmp_path: Path):
    import torch

    from neuroloc_ros.model.resnet import ResNetEncoder

    state = ResNetEncoder("resnet18", 64).state_dict()
    state["layer1.0.conv1.weight"][0, 0, 0, 0] = float("nan")
    weights = tmp_path / "nan_backbone.pth"
    torch.save(state, weights)
    args = ["train", "7scenes", str(synth_scene), *TINY, "--epochs", "1", "--out", str(tmp_path / "run")]
    done = run(*args, "--pretrained-backbone", str(weights), "--quiet")
    one_line(done, 2, f"{weights}: layer1.0.conv1.weight holds non-finite values (NaN or inf)")
    assert not (tmp_path / "run" / "last.pt").exists()


@pytest.mark.train
def test_a_non_finite_loss_stops_training_with_one_line_naming_the_epoch(synth_scene: Path, tmp_path: Path):
    out = tmp_path / "run"
    args = ["train", "7scenes", str(synth_scene), *TINY, "--epochs", "3", "--out", str(out), "--quiet"]
    done = run(*args, "--set", "loss_beta=-1000", "--set", "num_workers=0")  # exp(1000) weighs the loss
    one_line(done, 2, "training diverged: the loss of epoch 1 is")
    assert "no checkpoint was written" in done.stderr
    assert not (out / "last.pt").exists()
    assert not (out / "best.pt").exists()


@pytest.mark.train
def test_sigint_while_a_checkpoint_is_written_exits_130_and_keeps_it_whole(synth_scene: Path, tmp_path: Path):
    from neuroloc_ros.checkpoint import load_checkpoint

    out = tmp_path / "run"
    # resnet18: a checkpoint of ~140 MB, whose write outlasts the 1 ms poll below many times over
    args = ["train", "7scenes", str(synth_scene), "--backbone", "resnet18", "--feat-dim", "64"]
    args += ["--input-size", "32", "--batch-size", "8", "--epochs", "200", "--out", str(out), "--quiet"]
    args += ["--set", "num_workers=0", "--set", "validation=none"]
    proc = subprocess.Popen(
        [str(BIN / "neuroloc"), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 240
    try:
        while not list(out.glob(".last.pt.*")):  # the temporary file of the next write
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no checkpoint write seen"
            time.sleep(0.001)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert f"neuroloc: training interrupted; {out / 'last.pt'} holds epoch" in lines[0]
    assert not list(out.glob(".last.pt.*"))
    epochs = int(lines[0].split("holds epoch ")[1].split(";")[0])
    assert load_checkpoint(out / "last.pt").train_state["epoch"] == epochs >= 1


# --- bags --------------------------------------------------------------------------------------


def test_a_zero_quaternion_ground_truth_sample_is_one_line_naming_the_bag(tmp_path: Path, tiny_model: Path):
    from test_bag_eval import GT_TOPIC, IMAGE_TOPIC, T0, frame_rgb

    from neuroloc_ros import bags

    bag = tmp_path / "bag"
    with bags.BagWriter(bag) as writer:
        writer.add_topic(IMAGE_TOPIC, bags.IMAGE)
        writer.add_topic(GT_TOPIC, bags.POSE_STAMPED)
        writer.write(IMAGE_TOPIC, T0, bags.image_msg(frame_rgb(0), T0, "camera"))
        pose = bags.pose_stamped_msg(np.zeros(3), np.array([1.0, 0, 0, 0]), T0, "map")
        pose.pose.orientation.w = 0.0
        writer.write(GT_TOPIC, T0, pose)
    done = run("bag-eval", str(bag), "--model", str(tiny_model), "--out", str(tmp_path / "out"), "--quiet")
    one_line(
        done, 2, f"{bag}: {GT_TOPIC}: a geometry_msgs/msg/PoseStamped message stamped {T0} ns has a zero"
    )


@pytest.mark.slow
def test_a_bag_with_garbage_metadata_but_an_intact_mcap_is_evaluated_in_full(
    tmp_path: Path, tiny_model: Path
):
    from test_bag_eval import write_bag

    bag = write_bag(tmp_path / "bag", frames=6)
    (bag / "metadata.yaml").write_bytes(b"\x00\xff garbage: [")
    out = tmp_path / "out"
    done = run("bag-eval", str(bag), "--model", str(tiny_model), "--out", str(out), "--quiet")
    assert done.returncode == 0, done.stderr
    assert "corrupt or truncated" not in done.stderr + done.stdout
    report = json.loads((out / "report.json").read_text())
    assert next(iter(report["methods"].values()))["frames"] == 6
    assert report["meta"]["damage"] is None
