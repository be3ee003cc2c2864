"""Descriptor matching (match stage): nearest neighbours with Lowe's ratio test, optionally mutual."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["match_descriptors"]


def match_descriptors(
    query_QD: NDArray[np.uint8],
    train_TD: NDArray[np.uint8],
    norm: int,
    *,
    ratio: float = 0.8,
    mutual: bool = False,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices (query, train) of matches whose nearest train descriptor beats the second by `ratio`.

    SIFT descriptors (uint8) are compared as float32 by L2, ORB ones by Hamming (`norm`). With
    `mutual` a match also has to be the query's nearest from the train side.
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(query_QD) == 0 or len(train_TD) < 2:
        return empty
    hamming = norm == cv2.NORM_HAMMING
    query, train = (
        (query_QD, train_TD) if hamming else (query_QD.astype(np.float32), train_TD.astype(np.float32))
    )
    dtype = cv2.CV_32S if hamming else cv2.CV_32F
    # The two nearest train descriptors of each query one as arrays (BFMatcher's knnMatch, without
    # a Python object per pair): distances (Q, 2), indices (Q, 2).
    distance, nearest = cv2.batchDistance(query, train, dtype, normType=norm, K=2)
    keep = (nearest[:, 1] >= 0) & (distance[:, 0] < ratio * distance[:, 1])
    q, t = np.flatnonzero(keep).astype(np.int64), nearest[keep, 0].astype(np.int64)
    if mutual and len(q):
        _, back = cv2.batchDistance(train[t], query, dtype, normType=norm, K=1)
        keep = back[:, 0] == q
        q, t = q[keep], t[keep]
    return q, t
