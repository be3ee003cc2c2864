"""`neuroloc saliency` on checkpoints of every variant."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from neuroloc_ros.checkpoint import Checkpoint, PoseStats, save_checkpoint
from neuroloc_ros.cli import main
from neuroloc_ros.model import VARIANTS, ModelConfig, build_model
from neuroloc_ros.saliency import SUFFIX, saliency_map


def checkpoint(path: Path, variant: str) -> Path:
    cfg = ModelConfig(variant=variant, backbone="resnet18", feat_dim=64, input_size=32)
    torch.manual_seed(0)
    net = build_model(cfg)
    grid = {"lower": [0.0, 0.0, 0.0], "upper": [1.0, 1.0, 1.0], "shape": [2, 2, 1]}
    save_checkpoint(path, Checkpoint(cfg.to_dict(), net.state_dict(), PoseStats(), grid))
    return path


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_writes_a_heat_map_png(variant: str, synth_scene: Path, tmp_path: Path):
    ckpt = checkpoint(tmp_path / f"{variant}.pt", variant)
    images = sorted((synth_scene / "seq-03").glob("*.color.png"))[:1]
    assert main(["saliency", str(ckpt), *map(str, images), "-o", str(tmp_path / "out")]) == 0
    for image in images:
        written = cv2.imread(str(tmp_path / "out" / f"{image.stem}{SUFFIX}"))
        original = cv2.imread(str(image))
        assert written.shape == original.shape
        assert not np.array_equal(written, original)


def test_pixels_outside_the_centre_crop_get_no_saliency():
    cfg = ModelConfig(variant="neuroloc", backbone="resnet18", feat_dim=64, input_size=32)
    torch.manual_seed(0)
    net = build_model(cfg).eval()
    rgb = np.random.default_rng(0).integers(0, 256, size=(40, 120, 3), dtype=np.uint8)
    # short side 40 -> 32: the image becomes 96 x 32 and the centre crop keeps columns 40..80
    heat = saliency_map(net, rgb, 32, [0.5, 0.5, 0.5], [0.25, 0.25, 0.25])
    assert heat.shape == (40, 120)
    assert heat.max() == pytest.approx(1.0)
    assert heat[:, :34].max() < 1e-3
    assert heat[:, 86:].max() < 1e-3
    assert heat[:, 45:75].mean() > 0.1


def test_a_missing_image_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture):
    ckpt = checkpoint(tmp_path / "posenet.pt", "posenet")
    assert main(["saliency", str(ckpt), str(tmp_path / "absent.png"), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "absent.png" in err
