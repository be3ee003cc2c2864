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
    query, train = (
        (query_QD, train_TD)
        if norm == cv2.NORM_HAMMING
        else (
            query_QD.astype(np.float32),
            train_TD.astype(np.float32),
        )
    )
    matcher = cv2.BFMatcher(norm)
    pairs = matcher.knnMatch(query, train, k=2)
    q_idx, t_idx = [], []
    for pair in pairs:
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            q_idx.append(pair[0].queryIdx)
            t_idx.append(pair[0].trainIdx)
    if not q_idx:
        return empty
    q, t = np.asarray(q_idx, np.int64), np.asarray(t_idx, np.int64)
    if mutual:
        back = matcher.match(train[t], query)
        nearest = np.array([m.trainIdx for m in sorted(back, key=lambda m: m.queryIdx)], np.int64)
        keep = nearest == q
        q, t = q[keep], t[keep]
    return q, t
