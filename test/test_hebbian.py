import copy

import pytest
import torch
from torch import nn

from neuroloc_ros.model import ModelConfig, build_model
from neuroloc_ros.model.hebbian import HebbianStorage, materialised_forward, unit_keys

D, B = 24, 5


def make_pair(seed: int = 0) -> tuple[HebbianStorage, HebbianStorage]:
    torch.manual_seed(seed)
    module = HebbianStorage(D, eta_max=0.5).double()
    with torch.no_grad():
        module.eta_raw.fill_(0.3)
        module.memory = torch.randn(D, D, dtype=torch.float64) * 0.1  # a non-zero history
        module.proj.weight.mul_(10.0)  # make the read visible in the output
    return module, copy.deepcopy(module)


def test_efficient_read_and_write_equal_the_materialised_reference_in_float64():
    efficient, reference = make_pair()
    f = torch.relu(torch.randn(B, D, dtype=torch.float64))
    f_eff, f_ref = f.clone().requires_grad_(), f.clone().requires_grad_()
    weights = torch.randn(B, D, dtype=torch.float64)
    for _ in range(2):  # the second pass reads what the first one wrote
        out_eff = efficient(f_eff, write=True)
        out_ref = materialised_forward(reference, f_ref, write=True)
        torch.testing.assert_close(out_eff, out_ref, rtol=0, atol=1e-5)
        torch.testing.assert_close(efficient.memory, reference.memory, rtol=0, atol=1e-5)
    (out_eff * weights).sum().backward()
    (out_ref * weights).sum().backward()
    torch.testing.assert_close(f_eff.grad, f_ref.grad, rtol=0, atol=1e-5)
    for (name, p_eff), p_ref in zip(efficient.named_parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p_eff.grad, p_ref.grad, rtol=0, atol=1e-5, msg=name)
    assert efficient.eta_raw.grad.abs().item() > 0
    assert not efficient.memory.requires_grad


def test_write_matches_the_papers_update_rule_on_unit_features_by_hand():
    module, _ = make_pair(1)
    before = module.memory.clone()
    f = torch.rand(B, D, dtype=torch.float64) * 50.0  # the scale of the features does not matter
    module(f, write=True)
    eta = module.eta().item()
    keys = [row / row.norm() for row in f]
    expected = before + eta * torch.stack([torch.outer(k, k) - k[:, None] * before for k in keys]).mean(0)
    torch.testing.assert_close(module.memory, expected, rtol=0, atol=1e-12)


def test_unit_keys_are_unit_for_any_finite_scale_and_zero_stays_zero():
    f = torch.tensor([[1e30, 2e30, 0.0], [1e-30, 0.0, 0.0], [0.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    k = unit_keys(f)
    torch.testing.assert_close(k.norm(dim=1), torch.tensor([1.0, 1.0, 0.0, 1.0]))
    torch.testing.assert_close(k[3], torch.tensor([0.6, 0.8, 0.0]))
    assert torch.isfinite(k).all()


ADVERSARIAL = {
    "huge": lambda g, n: torch.rand(n, D, generator=g) * 3e38,
    "constant": lambda g, n: torch.full((n, D), 7.0),
    "sparse": lambda g, n: nn.functional.one_hot(torch.randint(0, D, (n,), generator=g), D).float() * 1e6,
    "zero": lambda g, n: torch.zeros(n, D),
    "signed": lambda g, n: torch.randn(n, D, generator=g) * 1e3,  # not ReLU features: the decay uses |k|
}


class OneByOne(nn.Module):
    """Each row of a batch written on its own, in order, as online frames are: the loop in TorchScript."""

    def __init__(self, storage: HebbianStorage) -> None:
        super().__init__()
        self.storage = storage

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        for i in range(features.shape[0]):
            self.storage(features[i : i + 1], write=True)
        return self.storage.memory


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(ADVERSARIAL))
def test_memory_stays_finite_and_bounded_over_10000_adversarial_writes_for_every_eta(kind):
    g = torch.Generator().manual_seed(0)
    # eta = eta_max * sigmoid(raw): from ~0 to the top of the allowed range (0, 1]
    for eta_max, raw in ((1e-4, -20.0), (0.1, 0.0), (1.0, 0.0), (1.0, 30.0)):
        storage = HebbianStorage(D, eta_max=eta_max)
        storage.eta_raw.data.fill_(raw)
        module = torch.jit.script(OneByOne(storage))  # scripted, as a model file runs it online
        with torch.inference_mode():
            for _ in range(10_000 // 500):
                memory = module(ADVERSARIAL[kind](g, 500))
                rows = memory.norm(dim=1)
                assert torch.isfinite(memory).all(), (kind, eta_max, raw)
                assert rows.max().item() <= 1.0 + 1e-4, (kind, eta_max, raw, rows.max().item())


def test_eta_stays_inside_its_bound():
    module = HebbianStorage(8, eta_max=0.1)
    for raw in (-1e4, 0.0, 1e4):
        module.eta_raw.data.fill_(raw)
        assert 0.0 <= module.eta().item() <= 0.1 + 1e-7


def test_network_memory_writes_in_training_or_online_mode_only():
    cfg = ModelConfig(variant="neuroloc", backbone="resnet18", feat_dim=32, input_size=64)
    torch.manual_seed(0)
    net = build_model(cfg)
    images = torch.randn(2, 3, 64, 64)
    net.eval()
    first = net(images[:1])["position"]
    assert net.hebbian.memory.abs().sum() == 0
    # Frozen memory: one image's prediction does not depend on what came before or beside it.
    torch.testing.assert_close(net(images)["position"][:1], first)
    net.train()
    net(images)
    written = net.hebbian.memory.clone()
    assert written.abs().sum() > 0
    net.eval()
    net(images)
    torch.testing.assert_close(net.hebbian.memory, written)
    net.online_memory = True
    net(images)
    assert not torch.equal(net.hebbian.memory, written)


def test_memory_is_saved_with_the_state_dict_and_variants_without_it_have_none():
    cfg = ModelConfig(variant="hebbian", backbone="resnet18", feat_dim=32, input_size=64)
    net = build_model(cfg).train()
    net(torch.randn(2, 3, 64, 64))
    assert torch.equal(net.state_dict()["hebbian.memory"], net.hebbian.memory)
    assert build_model(ModelConfig(variant="base", backbone="resnet18", feat_dim=32)).hebbian is None
