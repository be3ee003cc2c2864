"""The 3D grid (grid cells, paper III-C-2) in torch: the lookup of `GridSpec` for the exported module.

The box and its cells are `neuroloc_ros.gridspec.GridSpec` (numpy, shared with the node and bag
tools); `GridCells` computes the same flat index and cell center on tensors.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from neuroloc_ros.gridspec import GridSpec

__all__ = ["GridCells", "GridSpec"]


class GridCells(nn.Module):
    """Torch lookup: points (N, 3) in metres -> (flat index (N,) int64, cell center (N, 3))."""

    if TYPE_CHECKING:  # buffers, for type checkers only: TorchScript cannot read PEP 563 class annotations
        lower: Tensor
        cell: Tensor
        shape: Tensor

    def __init__(self, spec: GridSpec) -> None:
        super().__init__()
        self.register_buffer("lower", torch.tensor(spec.lower, dtype=torch.float64))
        self.register_buffer("cell", torch.tensor(spec.cell_size.tolist(), dtype=torch.float64))
        self.register_buffer("shape", torch.tensor(spec.shape, dtype=torch.int64))

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Points (N, 3) -> (index (N,), center (N, 3)); out-of-box points clamp like GridSpec.

        Computed in the dtype of the box buffers (float64; float32 in the ONNX file for TensorRT).
        """
        ijk = torch.floor((points.to(self.lower.dtype) - self.lower) / self.cell).long()
        ijk = torch.minimum(torch.clamp(ijk, min=0), self.shape - 1)
        index = ijk[:, 0] + self.shape[0] * (ijk[:, 1] + self.shape[1] * ijk[:, 2])
        center = self.lower + (ijk.to(self.lower.dtype) + 0.5) * self.cell
        return index, center.to(points.dtype)
