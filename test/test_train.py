"""`neuroloc train`: paper defaults, YAML and overrides, transforms, a short run, resume bit for bit."""

import csv
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from neuroloc_ros.checkpoint import load_checkpoint
from neuroloc_ros.cli import main
from neuroloc_ros.data import open_dataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.model.preprocess import resize_center_crop
from neuroloc_ros.training.config import TrainConfig, load_config
from neuroloc_ros.training.precision import check_precision, cpu_has_bf16
from neuroloc_ros.training.transforms import (
    center_crop,
    color_jitter,
    hsv_to_rgb,
    resize_short_edge,
    rgb_to_hsv,
)

pytestmark = pytest.mark.train

TINY = ["--backbone", "resnet18", "--feat-dim", "64", "--input-size", "32", "--batch-size", "8"]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models train faster on one thread than on two contended cores; restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def train_cli(scene: Path, out: Path, *extra: str) -> None:
    args = ["train", "7scenes", str(scene), *TINY, "--lr", "1e-3", "--out", str(out), "--quiet"]
    assert main([*args, "--set", "num_workers=0", *extra]) == 0


def test_defaults_are_the_papers_but_for_the_documented_deviations():
    cfg = TrainConfig()
    # docs/deviations: selection on a held-out tail, the continuous rotation target
    assert (cfg.validation, cfg.model.rotation, cfg.precision, cfg.schedule) == (
        "tail:0.1",
        "r6d",
        "fp32",
        "constant",
    )
    assert (cfg.lr, cfg.batch_size, cfg.weight_decay, cfg.model.dropout) == (3e-5, 128, 5e-3, 0.5)
    assert (cfg.loss_alpha, cfg.loss_beta, cfg.loss_gamma, cfg.grid_cells) == (0.0, -3.0, 0.0, 40)
    assert (cfg.model.backbone, cfg.model.feat_dim, cfg.model.input_size) == ("resnet34", 2048, 256)
    assert cfg.resolved("robotcar").color_jitter == (0.7, 0.7, 0.7, 0.5)
    assert cfg.resolved("7scenes").color_jitter == (0.0, 0.0, 0.0, 0.0)


def test_yaml_then_overrides_and_the_written_config_round_trips(tmp_path: Path):
    path = tmp_path / "run.yaml"
    path.write_text("lr: 0.01\ncolor_jitter: [0.1, 0.2, 0.3, 0.4]\nmodel:\n  feat_dim: 128\n")
    cfg = load_config(path, {"model.feat_dim": 64, "epochs": 3})
    assert (cfg.lr, cfg.model.feat_dim, cfg.epochs, cfg.model.backbone) == (0.01, 64, 3, "resnet34")
    assert cfg.color_jitter == (0.1, 0.2, 0.3, 0.4)
    saved = tmp_path / "saved.yaml"
    saved.write_text(yaml.safe_dump(cfg.to_dict()))
    assert load_config(saved, {}) == cfg


def test_bad_config_files_name_the_file_and_line(tmp_path: Path):
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("lr: 0.1\nlearning_rate: 3\n")
    with pytest.raises(NeuroLocError, match=f"{unknown}: unknown keys learning_rate"):
        load_config(unknown, {})
    broken = tmp_path / "broken.yaml"
    broken.write_text("lr: 0.1\nmodel: [unclosed\n")
    with pytest.raises(NeuroLocError, match=f"{broken}:3: malformed YAML"):
        load_config(broken, {})
    typed = tmp_path / "typed.yaml"
    typed.write_text("epochs: many\n")
    with pytest.raises(NeuroLocError, match="epochs = 'many' should be int"):
        load_config(typed, {})


def test_resize_and_centre_crop_match_the_exported_preprocessing():
    rgb = np.random.default_rng(0).integers(0, 256, size=(60, 100, 3), dtype=np.uint8)
    ours = center_crop(resize_short_edge(rgb, 32), 32).float()
    exported = resize_center_crop(torch.from_numpy(rgb).permute(2, 0, 1)[None].float(), 32)[0]
    assert ours.shape == (3, 32, 32)
    assert torch.max(torch.abs(ours - exported)) <= 0.5 + 1e-4


def test_colour_jitter_is_seeded_bounded_and_hsv_round_trips():
    batch = torch.rand(4, 3, 8, 8, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(hsv_to_rgb(rgb_to_hsv(batch)), batch, atol=1e-5)
    assert torch.equal(color_jitter(batch, (0, 0, 0, 0), torch.Generator()), batch)
    amounts = (0.7, 0.7, 0.7, 0.5)
    first = color_jitter(batch, amounts, torch.Generator().manual_seed(5))
    again = color_jitter(batch, amounts, torch.Generator().manual_seed(5))
    assert torch.equal(first, again)
    assert not torch.allclose(first, batch, atol=1e-2)
    assert first.min() >= 0
    assert first.max() <= 1


COMMON = ("--variant", "neuroloc", "--set", "model.dropout=0.0", "--set", "color_jitter=[0.3, 0.3, 0.3, 0.1]")


@pytest.fixture(scope="module")
def straight_run(synth_scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("straight") / "run"
    train_cli(synth_scene, out, "--epochs", "3", *COMMON)
    return out


def test_a_short_run_lowers_the_loss_and_stores_stats_grid_and_validation(
    synth_scene: Path, straight_run: Path
):
    names = {p.name for p in straight_run.iterdir()}
    assert names >= {"config.yaml", "last.pt", "best.pt", "history.csv", "training.png"}
    with (straight_run / "history.csv").open() as handle:
        losses = [float(row["loss"]) for row in csv.DictReader(handle)]
    assert len(losses) == 3
    # six optimiser steps on 20 frames: noisy, but a trainer that learns nothing does not drop 10 %
    assert min(losses[1:]) < 0.9 * losses[0]

    ckpt = load_checkpoint(straight_run / "last.pt")
    train_set = open_dataset("7scenes", synth_scene, "train")
    # the default validation, tail:0.1, holds out the last ceil(0.1 * 12) = 2 frames of each sequence
    kept = [i for i, f in enumerate(train_set.frames) if int(f.image.name[6:12]) < 10]
    positions = train_set.positions()[kept]
    assert ckpt.pose_stats.mean == pytest.approx(positions.mean(axis=0))
    assert ckpt.pose_stats.std == pytest.approx(positions.std(axis=0))
    assert ckpt.grid == GridSpec.from_positions(positions, cells=40).to_dict()
    assert ckpt.dataset["frames"] == 20
    assert ckpt.dataset["validation"] == "tail:0.1"
    assert ckpt.validation["frames"] == 4  # never the test split unless asked
    assert len(ckpt.validation["position_rmse_m"]) == 3
    assert len(ckpt.validation["orientation_rmse_rad"]) == 3
    assert ckpt.train_state["epoch"] == 3
    assert yaml.safe_load((straight_run / "config.yaml").read_text())["model"]["feat_dim"] == 64


def test_resume_continues_bit_for_bit(synth_scene: Path, straight_run: Path, tmp_path: Path):
    resumed = tmp_path / "resumed"
    train_cli(synth_scene, resumed, "--epochs", "2", *COMMON)
    halfway = load_checkpoint(resumed / "last.pt")
    train_cli(synth_scene, resumed, "--epochs", "3", "--resume")
    a, b = load_checkpoint(straight_run / "last.pt"), load_checkpoint(resumed / "last.pt")
    assert a.train_state["epoch"] == b.train_state["epoch"] == 3
    assert a.state_dict.keys() == b.state_dict.keys()
    for name, tensor in a.state_dict.items():
        assert torch.equal(tensor, b.state_dict[name]), name
    assert not torch.equal(halfway.state_dict["hebbian.memory"], b.state_dict["hebbian.memory"])
    for name, tensor in a.train_state["loss"].items():
        assert torch.equal(tensor, b.train_state["loss"][name]), name
    assert a.validation == b.validation
    assert [row["loss"] for row in a.train_state["history"]] == [
        row["loss"] for row in b.train_state["history"]
    ]


def test_resume_without_a_run_is_one_line_and_exit_2(synth_scene: Path, tmp_path: Path, capsys):
    args = ["train", "7scenes", str(synth_scene), *TINY, "--epochs", "1", "--out", str(tmp_path), "--resume"]
    assert main([*args, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "last.pt" in err


def test_the_paper_config_sets_every_paper_value():
    cfg = load_config(Path(__file__).parents[1] / "config" / "paper.yaml", {})
    assert (cfg.lr, cfg.batch_size, cfg.weight_decay, cfg.model.dropout, cfg.epochs) == (
        3e-5,
        128,
        5e-3,
        0.5,
        1200,
    )
    assert (cfg.model.rotation, cfg.schedule, cfg.grid_cells, cfg.model.backbone) == (
        "logq",
        "constant",
        40,
        "resnet34",
    )
    assert (cfg.position_scale, cfg.train_crop) == ("axis", "random")


@pytest.mark.parametrize(
    ("key", "value", "allowed"),
    [
        ("model.rotation", "euler", "logq, r6d"),
        ("schedule", "step", "constant, cosine"),
        ("precision", "fp16", "fp32, bf16"),
        ("train_crop", "left", "random, center"),
    ],
)
def test_unknown_choices_are_refused_with_the_allowed_values(key, value, allowed):
    with pytest.raises(NeuroLocError, match=f"{value!r} is not one of {allowed}"):
        load_config(None, {key: value})


def test_bf16_on_a_cpu_without_it_names_fp32(tmp_path: Path):
    plain = tmp_path / "cpuinfo"
    plain.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f\n")
    assert not cpu_has_bf16(plain)
    with pytest.raises(NeuroLocError, match=r"precision bf16 needs a CPU with .*; use precision fp32$"):
        check_precision("bf16", torch.device("cpu"), cpuinfo=plain)
    check_precision("fp32", torch.device("cpu"), cpuinfo=plain)
    amx = tmp_path / "amx"
    amx.write_text("flags\t\t: fpu avx512f avx512_bf16 amx_bf16\n")
    assert cpu_has_bf16(amx)


def test_warm_up_then_cosine_decay_is_a_function_of_the_step():
    from neuroloc_ros.training.schedule import learning_rate

    rates = [learning_rate(1.0, "cosine", step, 100, 10) for step in range(100)]
    assert rates[0] == pytest.approx(0.1)
    assert rates[9] == pytest.approx(1.0)
    assert rates[10] == pytest.approx(1.0)
    assert rates[55] == pytest.approx(0.5)
    assert all(a >= b for a, b in itertools.pairwise(rates[10:]))
    assert rates[-1] < 0.001
    assert [learning_rate(1.0, "constant", step, 100, 0) for step in (0, 50, 99)] == [1.0, 1.0, 1.0]


@pytest.mark.skipif(
    not cpu_has_bf16(),
    reason="this CPU has no native bfloat16",
)
def test_bf16_training_with_warm_up_resumes_bit_for_bit(synth_scene: Path, tmp_path: Path):
    # constant after the warm-up: a cosine schedule spans `epochs`, which this test changes on resume
    extra = ("--precision", "bf16", "--schedule", "constant", "--set", "warmup_epochs=1.5", *COMMON)
    train_cli(synth_scene, tmp_path / "straight", "--epochs", "3", *extra)
    train_cli(synth_scene, tmp_path / "resumed", "--epochs", "2", *extra)
    train_cli(synth_scene, tmp_path / "resumed", "--epochs", "3", "--resume")
    a, b = (
        load_checkpoint(tmp_path / "straight" / "last.pt"),
        load_checkpoint(tmp_path / "resumed" / "last.pt"),
    )
    for name, tensor in a.state_dict.items():
        assert torch.equal(tensor, b.state_dict[name]), name
    history = a.train_state["history"]
    assert history[0]["lr"] < history[1]["lr"] == history[2]["lr"]  # warm-up ends within epoch 2
    assert [row["lr"] for row in history] == [row["lr"] for row in b.train_state["history"]]
    assert all(np.isfinite(row["loss"]) for row in history)


def test_a_number_without_a_dot_is_a_number_on_the_command_line():
    from neuroloc_ros.training.config import parse_assignment

    assert parse_assignment("weight_decay=5e-4") == ("weight_decay", 5e-4)
    assert parse_assignment("validation=tail:0.1") == ("validation", "tail:0.1")
    assert load_config(None, dict([parse_assignment("lr=1e-3")])).lr == 1e-3


def test_calibrate_adds_an_uncertainty_calibration_that_the_export_serves(straight_run: Path, tmp_path: Path):
    from neuroloc_ros.modelfile.build import export_checkpoint
    from neuroloc_ros.modelfile.localizer import Localizer
    from neuroloc_ros.modelfile.reader import read_metadata

    assert load_checkpoint(straight_run / "last.pt").uncertainty is None  # opt-in
    calibrated = tmp_path / "calibrated.pt"
    scene = load_checkpoint(straight_run / "last.pt").dataset["root"]
    assert (
        main(["calibrate", str(straight_run / "last.pt"), "7scenes", scene, "-o", str(calibrated), "--quiet"])
        == 0
    )
    ckpt = load_checkpoint(calibrated)
    assert len(ckpt.uncertainty["coefficients"]) == 4
    assert all(c > 0 for c in ckpt.uncertainty["coefficients"])
    rgb = np.random.default_rng(0).integers(0, 256, (3, 60, 80, 3), dtype=np.uint8)
    for precision in ("fp32", "bf16"):
        path = export_checkpoint(ckpt, tmp_path / f"{precision}.pt", precision)
        assert read_metadata(path)["uncertainty"] == ckpt.uncertainty
        first, again = Localizer(path).predict(rgb), Localizer(path).predict(rgb)
        assert first.covariance.shape == (3, 6, 6)
        variances = np.diagonal(first.covariance, axis1=1, axis2=2)
        assert (variances > 0).all()
        np.testing.assert_array_equal(first.covariance, np.einsum("bij->bji", first.covariance))
        assert ((first.confidence > 0) & (first.confidence <= 1)).all()
        np.testing.assert_array_equal(first.confidence, again.confidence)  # fixed masks: deterministic


def test_a_binary_config_file_is_refused_in_one_line(tmp_path: Path):
    binary = tmp_path / "model.pt"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(NeuroLocError, match=r"model\.pt: not a text file"):
        load_config(binary, {})
