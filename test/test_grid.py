import numpy as np
import pytest
import torch

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.model.grid import GridCells


def test_from_positions_pads_box_and_splits_cells_by_extent():
    positions = np.array([[0.0, 0.0, 0.0], [8.0, 4.0, 1.0], [2.0, 1.0, 0.5]])
    spec = GridSpec.from_positions(positions, cells=40, margin=0.05)
    pad = 0.05 * 8.0
    np.testing.assert_allclose(spec.lower, [-pad, -pad, -pad])
    np.testing.assert_allclose(spec.upper, [8 + pad, 4 + pad, 1 + pad])
    nx, ny, nz = spec.shape
    assert nx > ny >= nz >= 1
    assert spec.num_cells == 40  # the paper's count, exactly


def test_flat_trajectory_gets_one_cell_in_height_and_the_rest_in_plane():
    positions = np.array([[0.0, 0.0, 1.2], [10.0, 10.0, 1.2]])
    spec = GridSpec.from_positions(positions, cells=36)
    assert spec.shape[2] == 1
    assert spec.shape[0] == spec.shape[1] == 6


def test_given_shape_is_kept():
    spec = GridSpec.from_positions(np.zeros((1, 3)), shape=(2, 3, 4))
    assert spec.shape == (2, 3, 4)
    assert spec.upper[0] - spec.lower[0] == pytest.approx(0.1)


def test_index_center_round_trip_over_every_cell():
    spec = GridSpec((0.0, -1.0, 2.0), (4.0, 1.0, 3.0), (4, 2, 3))
    index = np.arange(spec.num_cells)
    centers = spec.center(index)
    np.testing.assert_array_equal(spec.index(centers), index)
    # Flat index = ix + nx * (iy + ny * iz): cell (1, 1, 2) has its center at x 1.5, y 0.5, z 2 + 2.5/3.
    np.testing.assert_allclose(spec.center([1 + 4 * (1 + 2 * 2)])[0], [1.5, 0.5, 2.0 + 2.5 / 3])
    np.testing.assert_allclose(spec.cell_size, [1.0, 1.0, 1.0 / 3])


def test_edges_and_out_of_bounds_clamp_to_the_nearest_cell():
    spec = GridSpec((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), (2, 2, 2))
    points = np.array(
        [
            [0.0, 0.0, 0.0],  # lower corner -> cell 0
            [2.0, 2.0, 2.0],  # upper corner -> last cell
            [1.0, 0.999, 0.0],  # a face between cells -> the upper one on x
            [-5.0, 0.5, 0.5],  # below on x
            [9.0, -3.0, 7.0],  # outside on every axis
        ]
    )
    np.testing.assert_array_equal(spec.index(points), [0, 7, 1, 0, 1 + 2 * 2 * 1])


def test_torch_lookup_matches_numpy():
    spec = GridSpec((-3.0, -2.0, 0.0), (5.0, 2.0, 1.5), (5, 3, 2))
    rng = np.random.default_rng(0)
    points = rng.uniform(-6, 8, size=(200, 3))
    index, center = GridCells(spec)(torch.from_numpy(points))
    np.testing.assert_array_equal(index.numpy(), spec.index(points))
    np.testing.assert_allclose(center.numpy(), spec.center(spec.index(points)), atol=1e-12)


def test_dict_round_trip_and_bad_specs():
    spec = GridSpec.from_positions(np.array([[0, 0, 0], [3, 2, 1]]), cells=40)
    assert GridSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(NeuroLocError, match="upper"):
        GridSpec((0.0, 0.0, 0.0), (1.0, 0.0, 1.0), (1, 1, 1))
    with pytest.raises(NeuroLocError, match="malformed"):
        GridSpec.from_dict({"lower": [0, 0, 0]})
    with pytest.raises(NeuroLocError, match="outside"):
        spec.center([spec.num_cells])
