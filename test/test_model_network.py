import pytest
import torch

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model import VARIANTS, ModelConfig, build_model, load_backbone_weights
from neuroloc_ros.model.resnet import ResNetEncoder

BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def bn(prefix: str) -> list[str]:
    return [f"{prefix}.{name}" for name in BN]


# torchvision.models.resnet34().state_dict() key names in order, written out per block.
def resnet34_keys() -> list[str]:
    keys = ["conv1.weight", *bn("bn1")]
    for layer, blocks in (("layer1", 3), ("layer2", 4), ("layer3", 6), ("layer4", 3)):
        for i in range(blocks):
            block = f"{layer}.{i}"
            keys += [
                f"{block}.conv1.weight",
                *bn(f"{block}.bn1"),
                f"{block}.conv2.weight",
                *bn(f"{block}.bn2"),
            ]
            if i == 0 and layer != "layer1":
                keys += [f"{block}.downsample.0.weight", *bn(f"{block}.downsample.1")]
    return [*keys, "fc.weight", "fc.bias"]


def tiny(variant: str = "neuroloc", backbone: str = "resnet18", feat_dim: int = 32) -> ModelConfig:
    return ModelConfig(variant=variant, backbone=backbone, feat_dim=feat_dim, input_size=64)


def check_outputs(cfg: ModelConfig, batch: int) -> None:
    net = build_model(cfg)
    out = net(torch.randn(batch, 3, 64, 64))
    assert set(out) == {"position", "rotation", "grid"}
    widths = {"position": 3, "rotation": 6 if cfg.rotation == "r6d" else 3, "grid": 3}
    for key, value in out.items():
        assert value.shape == (batch, widths[key])
        assert torch.isfinite(value).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_gives_three_heads(variant):
    check_outputs(tiny(variant), batch=2)


@pytest.mark.parametrize("backbone", ["resnet34", "resnet50"])
def test_deeper_backbones_give_three_heads(backbone):
    check_outputs(tiny("neuroloc", backbone), batch=1)


def test_variants_are_built_from_the_right_parts():
    parts = {}
    for variant in VARIANTS:
        net = build_model(tiny(variant))
        heads = 0 if net.attention is None else len(net.attention.heads)
        encoding = net.attention is not None and net.attention.encoding is not None
        parts[variant] = (net.hebbian is not None, heads, encoding)
    assert parts == {
        "posenet": (False, 0, False),
        "base": (False, 1, False),
        "hebbian": (True, 1, False),
        "neuroloc": (True, 2, True),
    }


def test_full_size_attention_and_xi_shapes():
    net = build_model(ModelConfig(backbone="resnet18"))
    assert net.attention.encoding.xi().shape == (8, 256)
    assert net.attention.heads[0].theta.weight.shape == (256, 2048)
    assert net.attention.out.weight.shape == (2048, 512)
    assert net.hebbian.memory.shape == (2048, 2048)
    assert net.encoder.fc.weight.shape == (2048, 512)


def test_resnet34_has_torchvision_parameter_names():
    state = ResNetEncoder("resnet34", 1000).state_dict()
    expected = resnet34_keys()
    assert len(expected) == 218
    assert list(state) == expected
    assert state["conv1.weight"].shape == (64, 3, 7, 7)
    assert state["layer3.0.downsample.0.weight"].shape == (256, 128, 1, 1)
    assert state["fc.weight"].shape == (1000, 512)


def test_xi_stays_in_unit_interval_after_steps_that_push_it_out():
    for sign in (1.0, -1.0):
        net = build_model(tiny())
        optimiser = torch.optim.SGD([net.attention.encoding.xi_raw], lr=1e4)
        for _ in range(3):
            optimiser.zero_grad()
            (sign * net.attention.encoding.xi().sum()).backward()
            optimiser.step()
        xi = net.attention.encoding.xi()
        assert xi.min() >= 0.0
        assert xi.max() <= 1.0
        assert (xi < 0.01).all() if sign > 0 else (xi > 0.99).all()


def test_pretrained_backbone_loads_torchvision_style_file_and_skips_fc(tmp_path):
    source = ResNetEncoder("resnet18", 1000)
    file = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), file)
    net = build_model(tiny())
    fc_before = net.encoder.fc.weight.clone()
    assert load_backbone_weights(net, file) == len(source.state_dict()) - 2
    torch.testing.assert_close(net.encoder.layer4[1].conv2.weight, source.layer4[1].conv2.weight)
    torch.testing.assert_close(net.encoder.fc.weight, fc_before)


def test_pretrained_backbone_errors_name_the_file(tmp_path):
    net = build_model(tiny())
    wrong_depth = tmp_path / "resnet34.pth"
    torch.save(ResNetEncoder("resnet34", 10).state_dict(), wrong_depth)
    with pytest.raises(NeuroLocError, match=r"resnet34\.pth: not a matching ResNet state dict"):
        load_backbone_weights(net, wrong_depth)
    state = ResNetEncoder("resnet18", 10).state_dict()
    state["layer1.0.conv1.weight"] = torch.zeros(64, 64, 1, 1)
    wrong_shape = tmp_path / "shape.pth"
    torch.save(state, wrong_shape)
    with pytest.raises(NeuroLocError, match=r"shape\.pth: layer1\.0\.conv1\.weight has shape"):
        load_backbone_weights(net, wrong_shape)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(NeuroLocError, match=r"garbage\.pth: not a readable torch state dict"):
        load_backbone_weights(net, garbage)
    with pytest.raises(NeuroLocError, match="no such backbone weight file"):
        load_backbone_weights(net, tmp_path / "missing.pth")


def test_config_round_trip_and_validation():
    cfg = tiny("hebbian")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    for bad, match in [
        ({"variant": "atloc"}, "variant"),
        ({"backbone": "vgg16"}, "backbone"),
        ({"feat_dim": 100}, "multiple"),
        ({"feat_dim": "64"}, "should be int"),
        ({"dropout": 1.5}, "dropout"),
        ({"colour": "red"}, "unknown keys colour"),
    ]:
        with pytest.raises(NeuroLocError, match=match):
            ModelConfig.from_dict({**cfg.to_dict(), **bad})
