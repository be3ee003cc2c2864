"""int8: a quantized ONNX file calibrated on training images, and the refusals without enough of them."""

import numpy as np
import onnx
import pytest

from neuroloc_ros.cli import main
from neuroloc_ros.modelfile.int8 import MIN_CALIBRATION_FRAMES
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.reader import read_metadata

pytestmark = pytest.mark.slow  # int8 ONNX exports

COMMON = ["export", "--untrained", "--backbone", "resnet18", "--feat-dim", "64", "--input-size", "64"]


@pytest.fixture(scope="module")
def int8_and_fp32(synth_scene, tmp_path_factory):
    folder = tmp_path_factory.mktemp("int8")
    calibration = ["--calibration", "7scenes", str(synth_scene), "--calibration-frames", "20"]
    assert main([*COMMON, "-o", str(folder / "fp32.onnx")]) == 0
    # the same network again: this process quantizes the graph it exported for fp32.onnx
    assert main([*COMMON, "--precision", "int8", *calibration, "-o", str(folder / "int8.onnx")]) == 0
    return folder / "int8.onnx", folder / "fp32.onnx"


def test_int8_file_has_integer_convolutions_and_says_how_it_was_calibrated(int8_and_fp32, synth_scene):
    int8, fp32 = int8_and_fp32
    model = onnx.load(str(int8))
    ops = {node.op_type for node in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops
    int8_weights = [
        t for t in model.graph.initializer if t.data_type == onnx.TensorProto.INT8 and len(t.dims) == 4
    ]
    assert len(int8_weights) == 20  # every convolution of resnet18: 17 + 3 downsamples
    meta = read_metadata(int8)
    assert meta["precision"] == "int8"
    assert meta["calibration"] == {
        "format": "7scenes",
        "root": str(synth_scene),
        "split": "train",
        "frames": 20,
    }
    assert "encoder" in meta["quantization"]["quantized"]
    assert int8.stat().st_size < 0.5 * fp32.stat().st_size


def test_int8_poses_follow_the_fp32_file(int8_and_fp32):
    int8, fp32 = (Localizer(p) for p in int8_and_fp32)
    images = np.random.default_rng(1).integers(0, 256, (6, 60, 80, 3), dtype=np.uint8)
    a, b = int8.predict(images), fp32.predict(images)
    spread = np.abs(b.position - b.position.mean(0)).max()
    assert spread > 0
    assert np.abs(a.position - b.position).max() < 0.1 * np.abs(b.position).max()


def test_too_few_calibration_frames_are_refused_in_one_line(synth_scene, tmp_path, capsys):
    from neuroloc_ros.synth.generate import SynthConfig, generate

    small = tmp_path / "small"
    generate(SynthConfig(seed=4, frames=5, width=40, height=30), small, progress=False)
    out = str(tmp_path / "m.onnx")
    cases = {
        ("--calibration", "7scenes", str(synth_scene), "--calibration-frames", "4"): (
            f"--calibration-frames 4: int8 calibration needs at least {MIN_CALIBRATION_FRAMES} frames"
        ),
        ("--calibration", "7scenes", str(small)): (
            f"{small}: only 10 training frames; int8 calibration needs at least {MIN_CALIBRATION_FRAMES}"
        ),
    }
    for args, problem in cases.items():
        assert main([*COMMON, "--precision", "int8", *args, "-o", out]) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"neuroloc: error: {problem}"
    assert not (tmp_path / "m.onnx").exists()
