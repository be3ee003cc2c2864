import math

import numpy as np
import pytest
import torch

from msg_adapters.pose import canonical, rotation_error_deg
from neuroloc_ros.model.geometry import (
    matrix_to_quat,
    qexp,
    qlog,
    quat_to_matrix,
    r6d_from_quat,
    r6d_normalize,
    r6d_to_quat,
)


def random_quats(n: int, seed: int = 0) -> torch.Tensor:
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return q / q.norm(dim=1, keepdim=True)


def test_round_trip_on_random_rotations_lands_on_w_nonnegative_hemisphere():
    q = random_quats(500)
    back = qexp(qlog(q))
    assert (back[:, 0] >= 0).all()
    np.testing.assert_allclose(back.numpy(), canonical(q.numpy()), atol=1e-10)
    assert rotation_error_deg(q.numpy(), back.numpy()).max() < 1e-5


def test_identity_and_its_negative_map_to_zero():
    q = torch.tensor([[1.0, 0, 0, 0], [-1.0, 0, 0, 0]], dtype=torch.float64)
    np.testing.assert_array_equal(qlog(q).numpy(), np.zeros((2, 3)))
    np.testing.assert_allclose(qexp(torch.zeros(1, 3, dtype=torch.float64)).numpy(), [[1, 0, 0, 0]])


def test_negative_w_gives_the_same_log_as_its_antipode():
    q = random_quats(50, seed=1)
    q[:, 0] = -q[:, 0].abs()
    np.testing.assert_allclose(qlog(q).numpy(), qlog(-q).numpy(), atol=1e-12)
    assert (qexp(qlog(q))[:, 0] >= 0).all()


def test_log_is_half_angle_about_the_axis():
    angle = 1.2
    q = torch.tensor([[math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0]], dtype=torch.float64)
    np.testing.assert_allclose(qlog(q).numpy(), [[0.0, angle / 2, 0.0]], atol=1e-12)


def test_exp_of_long_vectors_still_has_w_nonnegative_and_unit_norm():
    x = torch.tensor([[0.0, 0.0, 2.5], [3.0, -1.0, 0.5]], dtype=torch.float64)
    q = qexp(x)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(q.norm(dim=1).numpy(), [1.0, 1.0])


def test_small_angles_are_smooth_and_differentiable():
    x = torch.tensor([[1e-6, -2e-6, 5e-7]], dtype=torch.float64, requires_grad=True)
    q = qexp(x)
    assert torch.allclose(qlog(q), x.detach(), atol=1e-15)
    q.sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("fn", [qlog, qexp])
def test_scriptable(fn):
    scripted = torch.jit.script(fn)
    x = random_quats(4) if fn is qlog else torch.randn(4, 3, dtype=torch.float64)
    torch.testing.assert_close(scripted(x), fn(x))


def test_matrix_to_quat_inverts_quat_to_matrix_everywhere_including_w_near_zero():
    q = random_quats(500)
    q[:5, 0] = 0.0  # half turns: w = 0 exactly
    q = q / q.norm(dim=1, keepdim=True)
    back = matrix_to_quat(quat_to_matrix(q))
    canon = torch.where(q[:, :1] < 0, -q, q)
    assert (back[:, 0] >= 0).all()
    # equal up to sign (at w = 0 both q and -q have w >= 0)
    err = torch.minimum((back - canon).norm(dim=1), (back + canon).norm(dim=1))
    assert err.max() < 1e-9


def test_r6d_round_trips_and_is_continuous_over_a_full_turn_while_logq_jumps():
    yaw = torch.linspace(0, 2 * math.pi, 721, dtype=torch.float64)
    q = torch.stack([torch.cos(yaw / 2), torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2)], 1)
    r6d = r6d_from_quat(q)
    back = r6d_to_quat(r6d_normalize(r6d * 3.0))  # any scale: the head's raw output is normalised
    assert torch.minimum((back - q).norm(dim=1), (back + q).norm(dim=1)).max() < 1e-9
    assert (r6d[1:] - r6d[:-1]).norm(dim=1).max() < 0.02  # 0.5 degree steps, no jump
    log = qlog(q)
    assert (log[1:] - log[:-1]).norm(dim=1).max() > 3.0  # the w >= 0 fold flips log q at the half turn
