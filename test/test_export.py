import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from neuroloc_ros import __version__
from neuroloc_ros.checkpoint import Checkpoint, PoseStats, default_normalization, save_checkpoint
from neuroloc_ros.cli import main
from neuroloc_ros.model import GridSpec, ModelConfig, build_model
from neuroloc_ros.model.preprocess import preprocess
from neuroloc_ros.model.rotation import rotation_to_quat
from neuroloc_ros.modelfile.build import export_checkpoint
from neuroloc_ros.modelfile.contract import ExportOptions
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.reader import read_metadata

NEUROLOC = str(Path(sys.executable).parent / "neuroloc")
CFG = ModelConfig(variant="neuroloc", backbone="resnet18", feat_dim=32, input_size=64)
STATS = PoseStats((10.0, -4.0, 1.5), (3.0, 2.0, 0.2))
GRID = GridSpec((0.0, -10.0, 0.5), (20.0, 2.0, 2.5), (5, 4, 2))
VALIDATION = {
    "frames": 8,
    "position_rmse_m": [0.3, 0.2, 0.1],
    "orientation_rmse_rad": [0.02, 0.03, 0.04],
    "median_position_m": 0.25,
    "median_rotation_deg": 3.0,
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A checkpoint with non-trivial statistics and a non-zero Hebbian memory, and its network."""
    torch.manual_seed(3)
    net = build_model(CFG).train()
    net(torch.randn(4, 3, 64, 64))  # write the memory
    ckpt = Checkpoint(
        model_config=CFG.to_dict(),
        state_dict=net.state_dict(),
        pose_stats=STATS,
        grid=GRID.to_dict(),
        normalization={"mean": [0.5, 0.4, 0.3], "std": [0.2, 0.25, 0.3]},
        dataset={"name": "synthetic", "root": "/data/x", "split": "train", "frames": 40},
        validation=VALIDATION,
    )
    folder = tmp_path_factory.mktemp("export")
    save_checkpoint(folder / "ckpt.pt", ckpt)
    return folder, ckpt, net.eval()


def images(batch: int, h: int = 90, w: int = 120, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (batch, h, w, 3), dtype=np.uint8)


def test_exported_outputs_equal_the_eager_model(trained):
    folder, ckpt, net = trained
    path = export_checkpoint(ckpt, folder / "model.pt")
    rgb = images(3)
    pred = Localizer(path).predict(rgb)
    norm = ckpt.normalization
    x = preprocess(torch.from_numpy(rgb), 64, torch.tensor(norm["mean"]), torch.tensor(norm["std"]))
    with torch.no_grad():
        out = net(x)
    position = out["position"].double().numpy() * STATS.std + STATS.mean
    grid_m = out["grid"].double().numpy() * STATS.std + STATS.mean
    np.testing.assert_allclose(pred.position, position, atol=1e-4)
    np.testing.assert_allclose(
        pred.orientation_wxyz, rotation_to_quat(out["rotation"], net.rotation_kind).numpy(), atol=1e-4
    )
    np.testing.assert_array_equal(pred.grid_index, GRID.index(grid_m))
    np.testing.assert_allclose(pred.grid_center, GRID.center(GRID.index(grid_m)), atol=1e-4)


def test_metadata_travels_inside_the_file_and_info_prints_it(trained):
    folder, ckpt, _ = trained
    path = export_checkpoint(ckpt, folder / "meta.pt")
    meta = read_metadata(path)
    assert meta["variant"] == "neuroloc"
    assert meta["backbone"] == "resnet18"
    assert (meta["feat_dim"], meta["input_size"], meta["precision"]) == (32, 64, "fp32")
    assert meta["pose_stats"] == STATS.to_dict()
    assert meta["grid"] == GRID.to_dict()
    assert meta["normalization"] == ckpt.normalization
    assert meta["dataset"]["frames"] == 40
    assert meta["validation"] == VALIDATION
    assert meta["trained"] is True
    assert meta["package_version"] == __version__
    assert len(meta["weights_sha256"]) == 64
    shown = subprocess.run([NEUROLOC, "info", str(path)], capture_output=True, text=True, check=True)
    assert json.loads(shown.stdout) == meta


def test_weights_hash_changes_with_the_weights_only(trained, tmp_path):
    _, ckpt, _ = trained
    first = read_metadata(export_checkpoint(ckpt, tmp_path / "a.pt"))["weights_sha256"]
    again = read_metadata(export_checkpoint(ckpt, tmp_path / "b.pt"))["weights_sha256"]
    state = {k: v.clone() for k, v in ckpt.state_dict.items()}
    state["position.bias"] += 1.0
    changed = Checkpoint(**{**ckpt.__dict__, "state_dict": state})
    other = read_metadata(export_checkpoint(changed, tmp_path / "c.pt"))["weights_sha256"]
    assert first == again != other


def test_file_loads_with_plain_torch_in_a_process_without_neuroloc(trained):
    folder, ckpt, _ = trained
    path = export_checkpoint(ckpt, folder / "plain.pt")
    expected = Localizer(path).predict(images(1)[0][None])
    script = textwrap.dedent(
        f"""
        import sys, numpy as np, torch
        module = torch.jit.load({str(path)!r})
        rgb = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (1, 90, 120, 3), dtype=np.uint8))
        single = module(rgb[0])
        batch = module(rgb)
        assert not any(name.startswith("neuroloc_ros") for name in sys.modules), "neuroloc_ros imported"
        assert single["position"].shape == (3,) and single["grid_index"].shape == ()
        assert batch["orientation_wxyz"].shape == (1, 4)
        module.set_online_memory(True)
        print(" ".join(repr(float(v)) for v in single["position"]))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd="/", env=env, check=False
    )
    assert done.returncode == 0, done.stderr
    np.testing.assert_allclose([float(v) for v in done.stdout.split()], expected.position[0], atol=1e-9)


def test_bf16_export_keeps_metric_float_outputs(trained):
    folder, ckpt, _ = trained
    fp32 = Localizer(export_checkpoint(ckpt, folder / "fp32.pt")).predict(images(2))
    bf16_path = export_checkpoint(ckpt, folder / "bf16.pt", precision="bf16")
    assert read_metadata(bf16_path)["precision"] == "bf16"
    module = torch.jit.load(str(bf16_path))
    assert module.net.position.weight.dtype == torch.bfloat16
    assert module.net.encoder.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    out = module(torch.from_numpy(images(2)))
    assert out["position"].dtype == torch.float64
    assert out["orientation_wxyz"].dtype == torch.float32
    bf16 = Localizer(bf16_path).predict(images(2))
    np.testing.assert_allclose(np.linalg.norm(bf16.orientation_wxyz, axis=1), 1.0, atol=1e-6)
    # bfloat16 keeps ~3 significant digits: the poses agree to a fraction of the position scale.
    assert np.abs(bf16.position - fp32.position).max() < 0.5


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([NEUROLOC, *args], capture_output=True, text=True, check=False)


def test_untrained_export_from_the_cli(tmp_path):
    out = tmp_path / "posenet.pt"
    done = run_cli(
        "export", "--untrained", "--variant", "posenet", "--backbone", "resnet18",
        "--feat-dim", "16", "--input-size", "48", "-o", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    meta = read_metadata(out)
    assert (meta["variant"], meta["feat_dim"], meta["input_size"], meta["trained"]) == (
        "posenet",
        16,
        48,
        False,
    )
    assert meta["pose_stats"] == {"mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}
    assert meta["normalization"] == default_normalization()
    pred = Localizer(out).predict(images(1, 48, 64)[0])
    assert pred.position.shape == (1, 3)


def test_cli_errors_are_one_line_with_exit_code_2(trained, tmp_path):
    folder, ckpt, _ = trained
    wrong = Checkpoint(**{**ckpt.__dict__, "model_config": {**CFG.to_dict(), "backbone": "resnet34"}})
    save_checkpoint(tmp_path / "wrong.pt", wrong)
    cases = [
        (
            ("export", str(tmp_path / "wrong.pt"), "-o", str(tmp_path / "x.pt")),
            "wrong.pt: weights do not fit",
        ),
        (("info", str(folder / "ckpt.pt")), "ckpt.pt: not a NeuroLoc model"),
    ]
    for args, expected in cases:
        done = run_cli(*args)
        assert done.returncode == 2, (args, done.stderr)
        assert done.stderr.count("\n") == 1, done.stderr
        assert expected in done.stderr
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("none.pt", "-o", "x.pt"), "none.pt: no such checkpoint file"),
        (("-o", "x.pt"), "export: give either CHECKPOINT or --untrained"),
        (("--untrained", "--feat-dim", "100", "-o", "x.pt"), "feat_dim 100 must be a positive multiple"),
    ],
)
def test_export_argument_errors(tmp_path, capsys, monkeypatch, args, expected):
    monkeypatch.chdir(tmp_path)
    assert main(["export", *args]) == 2
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def _format_one(tmp_path: Path, variant: str) -> Path:
    """A checkpoint as format 1 wrote it: log_quat head, no rotation key, format marker 1."""
    cfg = ModelConfig(variant=variant, backbone="resnet18", feat_dim=32, input_size=64, rotation="logq")
    torch.manual_seed(0)
    state = {
        ("log_quat" + k[len("rotation") :] if k.startswith("rotation.") else k): v
        for k, v in build_model(cfg).state_dict().items()
    }
    config = {k: v for k, v in cfg.to_dict().items() if k != "rotation"}
    payload = {
        "format": "neuroloc_ros/checkpoint/1",
        "model_config": config,
        "state_dict": state,
        "pose_stats": STATS.to_dict(),
        "grid": GRID.to_dict(),
        "normalization": {"mean": [0.5] * 3, "std": [0.25] * 3},
        "dataset": {"name": "7scenes", "frames": 3},
        "validation": None,
        "train_state": {"epoch": 1},
    }
    path = tmp_path / f"old-{variant}.pt"
    torch.save(payload, path)
    return path


def test_an_old_format_checkpoint_exports_or_says_in_one_line_why_not(tmp_path: Path, capsys):
    old = _format_one(tmp_path, "base")
    assert main(["export", str(old), "-o", str(tmp_path / "old.pt")]) == 0
    meta = read_metadata(tmp_path / "old.pt")
    assert meta["model_config"]["rotation"] == "logq"
    pred = Localizer(tmp_path / "old.pt").predict(images(2))
    np.testing.assert_allclose(np.linalg.norm(pred.orientation_wxyz, axis=1), 1.0, atol=1e-5)
    capsys.readouterr()
    hebbian = _format_one(tmp_path, "neuroloc")
    assert main(["export", str(hebbian), "-o", str(tmp_path / "no.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "predates the well-conditioned Hebbian storage" in err
    assert not (tmp_path / "no.pt").exists()


@pytest.mark.slow
def test_an_unfrozen_model_file_is_written_in_another_form_with_its_weights_and_metadata(
    trained, tmp_path, capsys
):
    """Issue 17: `neuroloc export MODEL.pt` (no checkpoint) gives each form of the same weights."""
    folder, ckpt, _ = trained
    source = export_checkpoint(ckpt, folder / "unfrozen_bf16.pt", "bf16", options=ExportOptions(frozen=False))
    rgb = images(3)
    reference = Localizer(source, precision="fp32").predict(rgb)  # the bf16 weights widened at load
    for name in ("fp32.pt", "fp32.onnx"):
        assert main(["export", str(source), "-o", str(tmp_path / name)]) == 0
        again = Localizer(tmp_path / name)
        assert again.precision == "fp32"
        np.testing.assert_allclose(again.predict(rgb).position, reference.position, atol=1e-4)
        np.testing.assert_allclose(again.predict(rgb).orientation_wxyz, reference.orientation_wxyz, atol=1e-4)
        meta = again.metadata
        for key in ("model_config", "pose_stats", "grid", "normalization", "validation"):
            assert meta[key] == read_metadata(source)[key], key
        assert meta["dataset"]["name"] == "synthetic"
    # A frozen file's weights are graph constants: one line, exit 2, nothing written.
    frozen = export_checkpoint(ckpt, folder / "frozen.pt", options=ExportOptions(frozen=True))
    capsys.readouterr()
    assert main(["export", str(frozen), "-o", str(tmp_path / "again.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "a frozen model file" in err
    assert not (tmp_path / "again.pt").exists()
