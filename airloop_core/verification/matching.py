"""Descriptor matching between two keyframes: Lowe's ratio test and a mutual check."""

from __future__ import annotations

import cv2
import numpy as np

from .features import LocalFeatures

__all__ = ["match_features"]


def match_features(query: LocalFeatures, match: LocalFeatures, ratio: float | None = 0.8,
                   mutual: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(iq, im)`` (int64 arrays) of putative correspondences.

    Hamming distance for ORB, L2 for SIFT. ``ratio``: keep a match when its
    distance is below ``ratio`` times the second best (None: no ratio test).
    ``mutual``: keep it only when it is also the match image's best for the
    query keypoint.
    """
    if not isinstance(query, LocalFeatures) or not isinstance(match, LocalFeatures):
        raise TypeError("match_features needs two LocalFeatures")
    if query.kind != match.kind:
        raise ValueError(f"cannot match {query.kind} features against {match.kind} features")
    if ratio is not None and not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1] or None, got {ratio!r}")
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(query) < 2 or len(match) < 2:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING if query.kind == "orb" else cv2.NORM_L2)
    knn = matcher.knnMatch(query.descriptors, match.descriptors, k=2)
    iq, im = [], []
    for pair in knn:
        if not pair:
            continue
        best = pair[0]
        if ratio is not None and len(pair) > 1 and best.distance >= ratio * pair[1].distance:
            continue
        iq.append(best.queryIdx)
        im.append(best.trainIdx)
    if not iq:
        return empty
    iq, im = np.asarray(iq, np.int64), np.asarray(im, np.int64)
    if mutual:
        back = matcher.match(match.descriptors[im], query.descriptors)
        back_q = np.array([m.trainIdx for m in back], np.int64)
        keep = back_q == iq
        iq, im = iq[keep], im[keep]
    return iq, im
