"""The rotation target the network regresses: the paper's log-quaternion or a continuous 6-D form.

- `logq` (the paper's): qlog of the w >= 0 quaternion, 3 values. It is discontinuous where w
  crosses 0 (a half turn from the reference): q and -q fold onto the same hemisphere, so the target
  jumps to its opposite on every full turn.
- `r6d` (Zhou et al., "On the Continuity of Rotation Representations in Neural Networks", 2019):
  the first two columns of the rotation matrix, 6 values, continuous over every rotation. The L1
  loss compares the head's raw output with the target's columns (convex in the output); only the
  conversion to a rotation Gram-Schmidt orthonormalises it. (A loss on the orthonormalised output
  has a stationary point where the output is the target's opposite: one of three seeds of the
  ablation stuck there at 177 deg from epoch 5 on.)

Either way the exported file answers `orientation_wxyz` (unit, w >= 0).
"""

from __future__ import annotations

from torch import Tensor

from neuroloc_ros.model.config import ROTATIONS
from neuroloc_ros.model.geometry import qexp, qlog, r6d_from_quat, r6d_normalize, r6d_to_quat


def rotation_dim(kind: str) -> int:
    """Width of the rotation head's output."""
    return 6 if kind == "r6d" else 3


def rotation_target(q: Tensor, kind: str) -> Tensor:
    """Unit quaternions (N, 4) wxyz -> the training target (N, 3 or 6)."""
    return r6d_from_quat(q) if kind == "r6d" else qlog(q)


def rotation_to_quat(x: Tensor, kind: str) -> Tensor:
    """The network's rotation output -> unit quaternions (N, 4) wxyz with w >= 0."""
    if kind == "r6d":
        return r6d_to_quat(r6d_normalize(x))
    return qexp(x)


__all__ = ["ROTATIONS", "rotation_dim", "rotation_target", "rotation_to_quat"]
