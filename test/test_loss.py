import math

import pytest
import torch

from neuroloc_ros.model.loss import NeuroLocLoss


def test_initial_weights_are_the_papers():
    loss = NeuroLocLoss()
    assert (loss.alpha.item(), loss.beta.item(), loss.gamma.item()) == (0.0, -3.0, 0.0)
    assert {n for n, p in loss.named_parameters() if p.requires_grad} == {"alpha", "beta", "gamma"}


def test_loss_against_hand_computation():
    pred = {
        "position": torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]),
        "rotation": torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]]),
        "grid": torch.tensor([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]),
    }
    target = {
        "position": torch.tensor([[1.5, 2.0, 2.0], [0.0, -3.0, 0.0]]),
        "rotation": torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3]]),
        "grid": torch.tensor([[1.0, 1.0, 1.0], [2.0, 2.0, 2.6]]),
    }
    loss = NeuroLocLoss(alpha=0.5, beta=-3.0, gamma=1.0)
    total, terms = loss(pred, target)
    l_pos = (0.5 + 0 + 1.0 + 0 + 3.0 + 0) / 6
    l_rot = (0.1 + 0.2 + 0.3) / 6
    l_grid = 0.6 / 6
    assert terms["position"].item() == pytest.approx(l_pos)
    assert terms["rotation"].item() == pytest.approx(l_rot)
    assert terms["grid"].item() == pytest.approx(l_grid)
    expected = l_pos * math.exp(-0.5) + 0.5 + l_rot * math.exp(3.0) - 3.0 + l_grid * math.exp(-1.0) + 1.0
    assert total.item() == pytest.approx(expected, rel=1e-6)


def test_weights_learn_towards_the_error_scale():
    loss = NeuroLocLoss()
    pred = {k: torch.zeros(4, 3) for k in ("position", "rotation", "grid")}
    target = {k: torch.full((4, 3), 0.5) for k in pred}
    total, _ = loss(pred, target)
    total.backward()
    # d/ds (e^-s L + s) = 1 - e^-s L: at alpha = 0, L = 0.5 -> +0.5; at beta = -3 -> 1 - 0.5 e^3 < 0.
    assert loss.alpha.grad.item() == pytest.approx(0.5)
    assert loss.beta.grad.item() == pytest.approx(1 - 0.5 * math.exp(3.0), rel=1e-6)


def test_the_r6d_loss_still_pulls_an_output_opposite_to_its_target():
    # The loss is on the raw 6-D output, so the antipodal output (a rotation 180 deg off) is no
    # stationary point: a Gram-Schmidt-normalised output there has a zero gradient along it.
    from neuroloc_ros.model.geometry import r6d_normalize
    from neuroloc_ros.model.rotation import rotation_target

    target = rotation_target(torch.tensor([[0.9, 0.1, -0.3, 0.3]]), "r6d")
    zeros = torch.zeros(1, 3)
    raw = (-target).clone().requires_grad_(True)
    loss = NeuroLocLoss()
    total, _ = loss(
        {"position": zeros, "rotation": raw, "grid": zeros},
        {"position": zeros, "rotation": target, "grid": zeros},
    )
    total.backward()
    assert torch.dot(raw.grad[0], target[0]) < -1.0  # descending moves the output towards the target
    normalised = (-target).clone().requires_grad_(True)
    torch.abs(r6d_normalize(normalised) - target).mean().backward()
    assert abs(torch.dot(normalised.grad[0], target[0]).item()) < 1e-6  # the old loss: no pull at all
