"""The frozen export: outputs as the eager model, storage fixed or writable, a hash that still checks."""

import copy
import json

import numpy as np
import pytest
import torch

from neuroloc_ros.checkpoint import Checkpoint, PoseStats
from neuroloc_ros.cli import main
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model import GridSpec, ModelConfig, build_model
from neuroloc_ros.modelfile.build import build_exported, export_checkpoint
from neuroloc_ros.modelfile.contract import METADATA_FILE, ExportOptions
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.reader import read_metadata
from neuroloc_ros.node.params import NodeSettings, parameter_specs
from neuroloc_ros.node.serving import load_model

CFG = ModelConfig(variant="neuroloc", backbone="resnet18", feat_dim=64, input_size=64)
CALIBRATION = {"coefficients": [1.3, 0.04, 0.9, 0.03], "tau": [0.25, 0.06]}


@pytest.fixture(scope="module")
def source():
    """A checkpoint whose storage was written, with pose statistics and a calibration; its eager net."""
    torch.manual_seed(11)
    net = build_model(CFG).train()
    net(torch.rand(5, 3, 64, 64))
    stats = PoseStats((1.0, -2.0, 0.5), (2.0, 1.5, 0.4))
    grid = GridSpec.from_positions([[-3.0, -6.0, -0.5], [5.0, 2.0, 1.5]], cells=12)
    ckpt = Checkpoint(CFG.to_dict(), net.state_dict(), stats, grid.to_dict(), uncertainty=CALIBRATION)
    eager = build_exported(
        copy.deepcopy(net),
        CFG,
        normalization=ckpt.normalization,
        pose_stats=stats,
        grid=grid,
        uncertainty=CALIBRATION,
    ).eval()
    return ckpt, eager


@pytest.fixture(scope="module")
def frozen(source, tmp_path_factory):
    return export_checkpoint(
        source[0], tmp_path_factory.mktemp("frozen") / "f.pt", options=ExportOptions(frozen=True)
    )


@pytest.fixture(scope="module")
def online(source, tmp_path_factory):
    folder = tmp_path_factory.mktemp("online")
    return export_checkpoint(
        source[0], folder / "o.pt", options=ExportOptions(frozen=True, online_memory=True)
    )


def rgb(batch: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (batch, 90, 120, 3), dtype=np.uint8)


def test_frozen_outputs_equal_the_eager_model(source, frozen):
    _, eager = source
    images = rgb(3)
    pred = Localizer(frozen).predict(images)
    with torch.no_grad():
        ref = eager(torch.from_numpy(images))
    for name in ("position", "orientation_wxyz", "grid_center", "covariance", "confidence"):
        np.testing.assert_allclose(getattr(pred, name), ref[name].numpy(), atol=1e-4, err_msg=name)
    np.testing.assert_array_equal(pred.grid_index, ref["grid_index"].numpy())


def test_the_frozen_graph_has_no_batchnorm_and_channels_last_convolutions(frozen):
    module = torch.jit.load(str(frozen))
    assert "batch_norm" not in module.code
    assert not hasattr(module, "set_online_memory")
    constants = module.code_with_constants[1].const_mapping.values()
    stem = [c for c in constants if c.dim() == 4 and c.shape[1] == 3 and c.shape[2] == 7]
    assert len(stem) == 1
    assert stem[0].is_contiguous(memory_format=torch.channels_last)
    assert not stem[0].is_contiguous()
    meta = read_metadata(frozen)
    assert (meta["frozen"], meta["online_memory"]) == (True, False)


@pytest.mark.slow
def test_online_memory_on_a_frozen_file_is_refused_with_the_reason(frozen):
    loc = Localizer(frozen)
    loc.set_online_memory(False)
    with pytest.raises(
        NeuroLocError, match=r"f\.pt: online_memory needs a writable .* frozen file .*--online-memory"
    ):
        loc.set_online_memory(True)
    values = {spec.name: spec.default for spec in parameter_specs()}
    settings = NodeSettings.from_values(values | {"model_path": str(frozen), "online_memory": True})
    with pytest.raises(NeuroLocError, match="frozen file whose storage is fixed"):
        load_model(settings)  # the node's start-up and model swap: a failed load, the old model kept
    assert load_model(NodeSettings.from_values(values | {"model_path": str(frozen)})).localizer is not None


def test_an_online_memory_export_writes_its_storage_like_the_unfrozen_file(source, online, tmp_path):
    unfrozen = Localizer(export_checkpoint(source[0], tmp_path / "u.pt"))
    loc = Localizer(online)
    assert read_metadata(online)["online_memory"] is True
    first = loc.predict(rgb(1)).position
    for model in (unfrozen, loc):
        model.set_online_memory(True)
        model.predict(rgb(4, seed=3))
        model.set_online_memory(False)
    after = loc.predict(rgb(1)).position
    assert np.abs(after - first).max() > 1e-5  # the write moved the pose
    np.testing.assert_allclose(after, unfrozen.predict(rgb(1)).position, atol=1e-4)


def test_a_changed_constant_or_storage_is_caught_by_the_weights_hash(frozen, online, tmp_path):
    for path, damage in ((frozen, "constant"), (online, "storage")):
        module = torch.jit.load(str(path))
        with torch.no_grad():
            if damage == "constant":
                next(iter(module.code_with_constants[1].const_mapping.values())).add_(0.5)
            else:
                module.net.hebbian.memory.add_(0.5)
        broken = tmp_path / f"{damage}.pt"
        torch.jit.save(module, str(broken), _extra_files={METADATA_FILE: json.dumps(read_metadata(path))})
        with pytest.raises(NeuroLocError, match=f"{damage}.pt: the weights do not match the sha256"):
            Localizer(broken)


def test_neuroloc_export_freezes_by_default(tmp_path, capsys):
    common = ["export", "--untrained", "--backbone", "resnet18", "--feat-dim", "32", "--input-size", "48"]
    assert main([*common, "-o", str(tmp_path / "a.pt")]) == 0
    assert main([*common, "--online-memory", "-o", str(tmp_path / "b.pt")]) == 0
    a, b = read_metadata(tmp_path / "a.pt"), read_metadata(tmp_path / "b.pt")
    assert (a["frozen"], a["online_memory"], b["frozen"], b["online_memory"]) == (True, False, True, True)
    Localizer(tmp_path / "b.pt").set_online_memory(True)
    assert main([*common, "--unfrozen", "-o", str(tmp_path / "c.pt")]) == 0
    assert read_metadata(tmp_path / "c.pt")["frozen"] is False
    assert hasattr(Localizer(tmp_path / "c.pt").module, "net")
    assert main([*common, "--unfrozen", "--online-memory", "-o", str(tmp_path / "d.pt")]) == 2
    assert "--unfrozen" in capsys.readouterr().err
