"""The ONNX file: checker-valid, named inputs and outputs, our metadata, ONNX Runtime behind Localizer."""

import json
from dataclasses import replace

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from msg_adapters.pose import rotation_error_deg
from neuroloc_ros.bag_eval import bag_eval
from neuroloc_ros.bench.bag import generated_bag
from neuroloc_ros.checkpoint import Checkpoint, PoseStats
from neuroloc_ros.cli import main
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model import GridSpec, ModelConfig, build_model
from neuroloc_ros.model.preprocess import preprocess
from neuroloc_ros.modelfile.build import export_checkpoint
from neuroloc_ros.modelfile.contract import ExportOptions
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.reader import read_metadata
from neuroloc_ros.node.params import NodeSettings, parameter_specs
from neuroloc_ros.node.serving import load_model

pytestmark = pytest.mark.slow  # ONNX exports (the dynamo exporter, ~10 s each)

CFG = ModelConfig(variant="hebbian", backbone="resnet18", feat_dim=64, input_size=64)
FOREIGN = "not a NeuroLoc model (ONNX file without metadata.json in its metadata)"
OUTPUTS = ["position", "orientation_wxyz", "grid_center", "grid_index", "covariance", "confidence"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A calibrated checkpoint with a written storage, as a frozen .pt and both kinds of .onnx."""
    torch.manual_seed(5)
    net = build_model(CFG).train()
    net(torch.rand(4, 3, 64, 64))
    grid = GridSpec.from_positions([[-1.0, -4.0, 0.0], [6.0, 3.0, 2.0]], cells=20)
    calibration = {"coefficients": [1.1, 0.03, 0.7, 0.02], "tau": [0.3, 0.05]}
    stats = PoseStats((2.0, -1.0, 1.0), (1.8, 1.2, 0.3))
    ckpt = Checkpoint(CFG.to_dict(), net.state_dict(), stats, grid.to_dict(), uncertainty=calibration)
    folder = tmp_path_factory.mktemp("onnx")
    return {
        "checkpoint": ckpt,
        "pt": export_checkpoint(ckpt, folder / "m.pt", options=ExportOptions(frozen=True)),
        "onnx": export_checkpoint(ckpt, folder / "m.onnx", options=ExportOptions(file_format="onnx")),
        "nchw": export_checkpoint(
            ckpt, folder / "nchw.onnx", options=ExportOptions(file_format="onnx", onnx_input="nchw-float")
        ),
    }


def rgb(*shape: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def assert_same_poses(a, b) -> None:
    np.testing.assert_array_less(np.abs(a.position - b.position), 1e-3)
    np.testing.assert_array_less(rotation_error_deg(a.orientation_wxyz, b.orientation_wxyz), 0.05)
    np.testing.assert_array_equal(a.grid_index, b.grid_index)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(a.confidence, b.confidence, atol=1e-4)


def test_a_network_exported_again_is_the_same_file_and_a_changed_one_is_exported_anew(files, tmp_path):
    nchw = ExportOptions(file_format="onnx", onnx_input="nchw-float")
    ckpt = files["checkpoint"]
    again = export_checkpoint(ckpt, tmp_path / "again.onnx", options=nchw)  # this process's latest export
    assert onnx.load(str(again)) == onnx.load(str(files["nchw"]))
    state = {name: tensor.clone() for name, tensor in ckpt.state_dict.items()}
    state["position.bias"] += 1.0
    changed = export_checkpoint(replace(ckpt, state_dict=state), tmp_path / "changed.onnx", options=nchw)
    image = {"image": np.random.default_rng(0).random((1, 3, 64, 64), dtype=np.float32)}
    before, after = (ort.InferenceSession(str(path)).run(["position"], image)[0] for path in (again, changed))
    assert np.abs(after - before).min() > 0.1  # the bias moved every coordinate


def test_the_file_passes_the_checker_with_named_io_and_our_metadata(files):
    model = onnx.load(str(files["onnx"]))
    onnx.checker.check_model(model, full_check=True)
    (image,) = model.graph.input
    assert image.name == "rgb"
    assert image.type.tensor_type.elem_type == onnx.TensorProto.UINT8
    assert [d.dim_param or d.dim_value for d in image.type.tensor_type.shape.dim] == [
        "batch",
        "height",
        "width",
        3,
    ]
    assert [o.name for o in model.graph.output] == OUTPUTS
    meta = read_metadata(files["onnx"])
    assert meta == json.loads({p.key: p.value for p in model.metadata_props}["metadata.json"])
    torchscript = read_metadata(files["pt"])
    for key in ("variant", "backbone", "input_size", "normalization", "pose_stats", "grid", "uncertainty"):
        assert meta[key] == torchscript[key], key
    assert (meta["format"], meta["onnx_input"], meta["online_memory"]) == (
        "neuroloc_ros/onnx/1",
        "uint8-rgb",
        False,
    )


def test_outputs_equal_the_torchscript_file_for_any_image_size(files):
    script, onnx_model = Localizer(files["pt"]), Localizer(files["onnx"])
    assert onnx_model.runtime == "onnxruntime"
    for images in (rgb(3, 90, 120, 3), rgb(1, 64, 64, 3), rgb(2, 300, 200, 3), rgb(480, 640, 3)):
        assert_same_poses(onnx_model.predict(images), script.predict(images))


def test_nchw_float_takes_the_documented_normalisation_and_has_no_float64(files):
    model = onnx.load(str(files["nchw"]))
    (image,) = model.graph.input
    assert image.name == "image"
    assert [d.dim_param or d.dim_value for d in image.type.tensor_type.shape.dim] == ["batch", 3, 64, 64]
    assert {o.type.tensor_type.elem_type for o in model.graph.output} == {
        onnx.TensorProto.FLOAT,
        onnx.TensorProto.INT64,
    }
    meta = read_metadata(files["nchw"])
    images = rgb(2, 120, 160, 3)
    norm = meta["normalization"]
    x = preprocess(torch.from_numpy(images), 64, torch.tensor(norm["mean"]), torch.tensor(norm["std"]))
    raw = ort.InferenceSession(str(files["nchw"])).run(None, {"image": x.numpy()})
    expected = Localizer(files["pt"]).predict(images)
    np.testing.assert_array_less(np.abs(raw[0] - expected.position), 1e-3)
    assert_same_poses(Localizer(files["nchw"]).predict(images), expected)


def test_online_memory_is_refused_and_the_node_and_bag_eval_serve_onnx(files, tmp_path, capsys):
    refusal = r"m\.onnx: online_memory needs a writable .* an ONNX file"
    with pytest.raises(NeuroLocError, match=refusal) as caught:
        Localizer(files["onnx"]).set_online_memory(True)
    assert "ONNX files have none" in str(caught.value)
    assert "TorchScript file exported with" in str(caught.value)
    # the flag it names is the one export accepts for a TorchScript file, and refuses for ONNX
    assert main(["export", "--untrained", "--online-memory", "-o", str(tmp_path / "x.onnx")]) == 2
    assert "needs a TorchScript file" in capsys.readouterr().err
    values = {spec.name: spec.default for spec in parameter_specs()}
    serving = load_model(NodeSettings.from_values(values | {"model_path": str(files["onnx"])}))
    assert serving.localizer.runtime == "onnxruntime"
    with pytest.raises(NeuroLocError, match="an ONNX file whose storage is fixed"):
        load_model(
            NodeSettings.from_values(values | {"model_path": str(files["onnx"]), "online_memory": True})
        )
    bag = generated_bag(tmp_path / "bag", 6)
    onnx_run = bag_eval(
        bag, files["onnx"], "/camera/image_raw", None, tmp_path / "a", progress=False, print_table=False
    )
    torch_run = bag_eval(
        bag, files["pt"], "/camera/image_raw", None, tmp_path / "b", progress=False, print_table=False
    )
    assert onnx_run.frames == torch_run.frames == 6
    ours, theirs = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("a", "b"))
    assert ours["meta"]["model"].endswith("m.onnx")
    first, second = (r["methods"] for r in (ours, theirs))
    assert first.keys() == second.keys()
    for name in first:
        assert abs(first[name]["median_position_m"] - second[name]["median_position_m"]) < 1e-3


def _rewritten(path, tmp_path, name, change) -> object:
    model = onnx.load(str(path))
    change(model)
    out = tmp_path / name
    onnx.save(model, str(out))
    return out


def test_files_that_are_not_ours_or_cannot_run_are_one_line(files, tmp_path, capsys):
    identity = onnx.helper.make_model(
        onnx.helper.make_graph(
            [onnx.helper.make_node("Identity", ["x"], ["y"])],
            "foreign",
            [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
            [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])],
        )
    )
    foreign = tmp_path / "foreign.onnx"
    onnx.save(identity, str(foreign))
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(files["onnx"].read_bytes()[:5000])

    def newer_opset(model) -> None:
        model.opset_import[0].version = 99

    def damaged(model) -> None:
        weight = max(model.graph.initializer, key=lambda t: len(t.raw_data))
        weight.raw_data = bytes(len(weight.raw_data))

    cases = {
        foreign: FOREIGN,
        truncated: "not an ONNX file",
        _rewritten(
            files["onnx"], tmp_path, "opset.onnx", newer_opset
        ): f"ONNX Runtime {ort.__version__} cannot run this model (opset 99",
        _rewritten(files["onnx"], tmp_path, "damaged.onnx", damaged): "the weights do not match the sha256",
    }
    for path, problem in cases.items():
        with pytest.raises(NeuroLocError) as info:
            Localizer(path)
        assert str(info.value).startswith(f"{path}: {problem}"), str(info.value)
        assert "\n" not in str(info.value)
    assert main(["info", str(foreign)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"neuroloc: error: {foreign}: {FOREIGN}"


def test_export_flags_that_do_not_fit_are_one_line(tmp_path, capsys):
    common = ["export", "--untrained", "--backbone", "resnet18", "--feat-dim", "16", "--input-size", "48"]
    cases = {
        ("--precision", "bf16", "-o", str(tmp_path / "a.onnx")): "an ONNX file is fp32 or int8",
        ("--precision", "int8", "-o", str(tmp_path / "a.pt")): "--precision int8 writes an ONNX file",
        ("--online-memory", "-o", str(tmp_path / "a.onnx")): "--online-memory needs a TorchScript file",
        ("--onnx-input", "nchw-float", "-o", str(tmp_path / "a.pt")): "--onnx-input is for ONNX files",
        ("--precision", "int8", "-o", str(tmp_path / "a.onnx")): "--precision int8 needs --calibration",
        ("--calibration", "7scenes", str(tmp_path), "-o", str(tmp_path / "a.onnx")): "--calibration is for",
    }
    for args, problem in cases.items():
        assert main([*common, *args]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"neuroloc: error: export: {problem}"), err
        assert len(err.splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_the_onnx_runtime_session_follows_the_thread_count(files, monkeypatch):
    """Issue 17: an ONNX file is probed at load, and a later count (the node's core for the feature
    thread) reaches its ONNX Runtime session, not only torch."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    said: list[str] = []
    probed = Localizer(files["onnx"], log=lambda _level, line: said.append(line))
    if probed.cpu.cores >= 2:
        assert any("inference threads, the fewest within 10 %" in line for line in said)
    assert probed.runtime_threads == probed.num_threads
    before = probed.predict(rgb(48, 64, 3))
    for threads in (2, 1):  # whatever it was made with, both counts reach the session
        probed.set_threads(threads)
        assert probed.runtime_threads == threads
    assert_same_poses(probed.predict(rgb(48, 64, 3)), before)
