import pytest
import torch

from neuroloc_ros.checkpoint import Checkpoint, PoseStats, load_checkpoint, save_checkpoint
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model import GridSpec, ModelConfig, build_model

CFG = ModelConfig(variant="hebbian", backbone="resnet18", feat_dim=32, input_size=64)
STATE = build_model(CFG).state_dict()


def make_checkpoint() -> Checkpoint:
    return Checkpoint(
        model_config=CFG.to_dict(),
        state_dict=STATE,
        pose_stats=PoseStats((1.0, 2.0, 3.0), (0.5, 0.5, 0.1)),
        grid=GridSpec((0.0, 0.0, 2.0), (4.0, 2.0, 4.0), (4, 2, 2)).to_dict(),
        dataset={"name": "7scenes", "root": "/data/chess", "split": "train", "frames": 12},
        validation={
            "frames": 4,
            "position_rmse_m": [0.1, 0.2, 0.05],
            "orientation_rmse_rad": [0.01, 0.02, 0.03],
            "median_position_m": 0.12,
            "median_rotation_deg": 2.5,
        },
        train_state={"epoch": 3, "optimizer": {"lr": 1e-4, "moments": [torch.ones(2)]}},
    )


def test_round_trip_keeps_every_field(tmp_path):
    ckpt = make_checkpoint()
    path = tmp_path / "sub" / "ckpt.pt"
    save_checkpoint(path, ckpt)
    back = load_checkpoint(path)
    assert back.model_config == ckpt.model_config
    assert back.pose_stats == ckpt.pose_stats
    assert back.grid == ckpt.grid
    assert back.normalization == {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}
    assert back.dataset == ckpt.dataset
    assert back.validation == ckpt.validation
    assert back.train_state["epoch"] == 3
    assert torch.equal(back.train_state["optimizer"]["moments"][0], torch.ones(2))
    assert back.state_dict.keys() == ckpt.state_dict.keys()
    for key, value in ckpt.state_dict.items():
        assert torch.equal(back.state_dict[key], value), key
    assert [p.name for p in path.parent.iterdir()] == ["ckpt.pt"]  # no temporary file left behind


@pytest.mark.parametrize("problem", ["missing", "corrupt", "truncated", "foreign", "no_state_dict"])
def test_bad_files_raise_one_line_naming_the_file(tmp_path, problem):
    path = tmp_path / f"{problem}.pt"
    if problem == "corrupt":
        path.write_bytes(b"\x00garbage" * 100)
    elif problem == "truncated":
        save_checkpoint(path, make_checkpoint())
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif problem == "foreign":
        torch.save({"model": torch.zeros(3)}, path)
    elif problem == "no_state_dict":
        save_checkpoint(path, make_checkpoint())
        payload = torch.load(path, weights_only=True)
        del payload["state_dict"]
        torch.save(payload, path)
    with pytest.raises(NeuroLocError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert "\n" not in message
