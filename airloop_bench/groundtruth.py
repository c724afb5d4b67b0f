"""Test ground truth (all-vs-all loop-closure matrices) and the training labelers.

Test positives (paper Sec. V-B):

* offset (Nordland): ``|index_i - index_j| <= test_pos_offset`` (paper: 3
  frames; the reference code uses 2);
* pose (RobotCar-like, synthetic): ``||p_i - p_j|| < test_pos_dist`` and
  ``|wrap(yaw_i - yaw_j)| < test_pos_yaw`` (paper: 10 m, 15 deg), the rule of
  :func:`airloop_core.groundtruth.same_place`;
* explicit: the data set's own list (corridor).

Training labels come from the memory's labelers (FrameOffsetLabeler /
PoseLabeler) with the reference's training thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airloop_core.groundtruth import same_place


@dataclass(frozen=True)
class LabelConfig:
    train_pos_offset: int = 4
    train_neg_offset: int = 5
    test_pos_offset: int = 3
    train_pos_dist: float = 20.0
    train_pos_yaw: float = 15.0
    train_neg_dist: float = 40.0
    train_neg_yaw: float = 15.0
    test_pos_dist: float = 10.0
    test_pos_yaw: float = 15.0


def make_train_labeler(kind: str, cfg: LabelConfig):
    """The memory labeler for a stream's label kind."""
    from airloop_core.memory import FrameOffsetLabeler, PoseLabeler

    if kind in ("offset", "explicit"):
        # corridor: ref frames are a route too; neighbours are the same place.
        return FrameOffsetLabeler(cfg.train_pos_offset, cfg.train_neg_offset)
    if kind == "pose":
        return PoseLabeler(cfg.train_pos_dist, cfg.train_pos_yaw, cfg.train_neg_dist, cfg.train_neg_yaw)
    raise ValueError(f"no training labeler for label kind {kind!r}")


def offset_gt(index: np.ndarray, pos_offset: int) -> np.ndarray:
    """All-vs-all positives ``|index_i - index_j| <= pos_offset`` (diagonal included)."""
    idx = np.asarray(index, dtype=np.int64)
    return np.abs(idx[:, None] - idx[None, :]) <= int(pos_offset)


def pose_gt(poses: np.ndarray, pos_dist: float, pos_yaw_deg: float) -> np.ndarray:
    """All-vs-all positives: distance < pos_dist and |heading difference| < pos_yaw_deg."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 7:
        raise ValueError(f"poses must be (N, 7), got {p.shape}")
    return same_place(p[:, None], p[None, :], pos_dist, pos_yaw_deg)


def test_ground_truth(kind: str, test_records: list, cfg: LabelConfig) -> np.ndarray:
    """(N, N) bool loop-closure matrix of one environment's test frames."""
    if kind == "offset":
        idx = [r.index for r in test_records]
        if any(i is None for i in idx):
            raise ValueError("offset labels need FrameRecord.index on every test frame")
        return offset_gt(np.array(idx), cfg.test_pos_offset)
    if kind == "pose":
        if any(r.pose is None for r in test_records):
            raise ValueError("pose labels need FrameRecord.pose on every test frame")
        return pose_gt(np.stack([r.pose for r in test_records]), cfg.test_pos_dist, cfg.test_pos_yaw)
    raise ValueError(f"test_ground_truth: label kind {kind!r} has no all-vs-all rule")
