"""The 3D grid's box and cells in numpy (no torch), for training data, the model file, node and bag tools.

Cell (ix, iy, iz) has the flat index ix + nx * (iy + ny * iz). Positions outside the box clamp to
the nearest cell on each axis, so every position has a cell; the training target is that cell's
center. `neuroloc_ros.model.grid.GridCells` is the same lookup in torch, for the exported module.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike

from neuroloc_ros.errors import NeuroLocError

__all__ = ["GridSpec", "split_cells"]

MIN_PAD_M = 0.05


@dataclass(frozen=True)
class GridSpec:
    """Box [lower, upper] (metres) split into shape = (nx, ny, nz) equal cells."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        if len(self.lower) != 3 or len(self.upper) != 3 or len(self.shape) != 3:
            raise NeuroLocError("grid spec: lower, upper and shape need 3 values each")
        if not all(u > lo for lo, u in zip(self.lower, self.upper, strict=True)):
            raise NeuroLocError(f"grid spec: upper {self.upper} must exceed lower {self.lower} on every axis")
        if not all(int(n) >= 1 for n in self.shape):
            raise NeuroLocError(f"grid spec: shape {self.shape} needs at least one cell per axis")

    @classmethod
    def from_positions(
        cls,
        positions: ArrayLike,
        cells: int = 40,
        margin: float = 0.05,
        shape: tuple[int, int, int] | None = None,
    ) -> GridSpec:
        """Grid over the bounding box of `positions` (N, 3), split into about `cells` cells.

        The box is padded on every side by margin * its largest extent (at least 5 cm, so a flat
        trajectory still gets a box).

        Unless `shape` is given, the box is split into exactly `cells` cells (paper: 40), the
        factorisation whose cells are closest to cubes (`split_cells`).
        """
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0 or not np.isfinite(p).all():
            raise NeuroLocError("grid spec: need at least one finite position")
        lo, hi = p.min(0), p.max(0)
        pad = max(margin * float((hi - lo).max()), MIN_PAD_M)
        lo, hi = lo - pad, hi + pad
        if shape is None:
            if cells < 1:
                raise NeuroLocError(f"grid spec: cells {cells} must be at least 1")
            shape = split_cells(hi - lo, cells)
        return cls(tuple(lo.tolist()), tuple(hi.tolist()), _ints3(shape))

    @property
    def cell_size(self) -> np.ndarray:
        """Edge lengths (3,) of one cell in metres."""
        size: np.ndarray = (np.asarray(self.upper) - np.asarray(self.lower)) / np.asarray(self.shape)
        return size

    @property
    def num_cells(self) -> int:
        """Total number of cells, nx * ny * nz."""
        return math.prod(self.shape)

    def index(self, positions: ArrayLike) -> np.ndarray:
        """Flat cell index (N,) int64 of each position (N, 3); out-of-box positions clamp."""
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(self.shape)
        ijk = np.clip(np.floor((p - np.asarray(self.lower)) / self.cell_size), 0, n - 1).astype(np.int64)
        flat: np.ndarray = ijk[:, 0] + n[0] * (ijk[:, 1] + n[1] * ijk[:, 2])
        return flat

    def center(self, index: ArrayLike) -> np.ndarray:
        """Center (N, 3) in metres of each flat cell index (N,)."""
        idx = np.asarray(index, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_cells):
            raise NeuroLocError(f"grid spec: cell index outside 0..{self.num_cells - 1}")
        nx, ny, _ = self.shape
        ijk = np.stack([idx % nx, (idx // nx) % ny, idx // (nx * ny)], axis=1)
        centers: np.ndarray = np.asarray(self.lower) + (ijk + 0.5) * self.cell_size
        return centers

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"lower": list(self.lower), "upper": list(self.upper), "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridSpec:
        """Inverse of to_dict; a malformed mapping raises NeuroLocError."""
        try:
            return cls(
                _floats3(d["lower"]),
                _floats3(d["upper"]),
                _ints3(d["shape"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise NeuroLocError(f"grid spec: malformed mapping ({exc})") from None


def _floats3(values: Iterable[Any]) -> tuple[float, float, float]:
    """`values` as a tuple of floats, typed as three: GridSpec.__post_init__ checks the count."""
    return cast("tuple[float, float, float]", tuple(float(x) for x in values))


def _ints3(values: Iterable[Any]) -> tuple[int, int, int]:
    """`values` as a tuple of ints, typed as three: GridSpec.__post_init__ checks the count."""
    return cast("tuple[int, int, int]", tuple(int(x) for x in values))


def split_cells(widths: np.ndarray, cells: int) -> tuple[int, int, int]:
    """Exactly `cells` cells (nx * ny * nz == cells), the split whose cells are closest to cubes.

    Every factorisation of `cells` into three counts is scored by the spread of the logarithms of
    its cell edges (widths / counts); the most even one wins (ties: the first in x-major order).
    A thin axis thus gets one cell. A count with few factors (a prime, say) can only be split
    unevenly: then the cells are as close to cubes as that count allows.
    """
    widths = np.maximum(np.asarray(widths, dtype=np.float64), 1e-9)
    best: tuple[float, tuple[int, int, int]] | None = None
    for nx in range(1, cells + 1):
        if cells % nx:
            continue
        for ny in range(1, cells // nx + 1):
            if (cells // nx) % ny:
                continue
            counts = (nx, ny, cells // nx // ny)
            edges = np.log(widths / np.asarray(counts))
            cost = float(((edges - edges.mean()) ** 2).sum())
            if best is None or cost < best[0] - 1e-12:
                best = (cost, counts)
    assert best is not None  # (cells, 1, 1) always divides
    return best[1]
