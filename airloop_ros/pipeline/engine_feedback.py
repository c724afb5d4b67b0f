"""What comes back to the engine: verified loops and the backend's optimised poses.

A verified loop becomes a positive pair of the training memory (``verification.positive_labels``);
one to an older session's keyframe first brings that keyframe into the memory
(``training.cross_session_positives``) and, before the tie-in, is the proximity map's hypothesis of
where today lies in the older map (``proximity.hypothesis_keyframes``). The backend's KeyframePoses feed the proximity map
(:class:`~airloop_ros.pipeline.proximity.ProximityMap`); its optimised path relabels the memory
(``labels.pose_source`` backend) and moves the worker's label correction. Sections read:
``training`` (``enabled`` at each loop: a runtime parameter), ``verification``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from airloop_core.geometry import pose_to_matrix
from airloop_core.memory import FrameMeta
from airloop_ros.pipeline.proximity import ProximityMap
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.worker import Worker
from airloop_ros.settings import TrainingConfig, VerificationConfig
from airloop_ros.pipeline.training.trainer import Trainer

__all__ = ["LoopFeedback"]


class LoopFeedback:
    """``session_first_id()``: the first keyframe id of today's session (the engine's)."""

    def __init__(self, training_cfg: TrainingConfig, verification_cfg: VerificationConfig, trainer: Trainer,
                 retrieval: RetrievalState, worker: Worker, proximity: ProximityMap | None, stats: Stats,
                 session_first_id: Callable[[], int]):
        self.training_cfg, self.verification_cfg = training_cfg, verification_cfg
        self.trainer, self.retrieval, self.worker, self.proximity, self.stats = (trainer, retrieval, worker,
                                                                                 proximity, stats)
        self.session_first_id = session_first_id
        self._backend_poses: dict[int, np.ndarray] = {}  # keyframe id -> pose last handed to the memory

    def on_verified(self, query_id: int, match_id: int, query_pose=None, check=None) -> None:
        """A verified loop is a positive pair whatever the poses say (verification.positive_labels); one to an
        older session's keyframe brings that keyframe into the memory first (training.cross_session_positives)
        and, with its relative pose (``check.T_match_query``) and the query's odometry pose, places today in
        the older map until the tie-in (:meth:`ProximityMap.hypothesise`)."""
        cross = match_id < self.session_first_id() <= query_id
        if cross and check is not None and self.proximity is not None:
            self.proximity.hypothesise(match_id, query_pose, check.T_match_query, metric=check.mode != "mono")
        t = self.training_cfg
        if not t.enabled:
            return
        if t.cross_session_positives and cross:
            self.trainer.submit(lambda: self._cross_session_positive(query_id, match_id))
            return
        if self.verification_cfg.positive_labels:
            self.trainer.apply("mark_positive", query_id, match_id)

    def _cross_session_positive(self, query_id: int, match_id: int) -> None:
        """Trainer thread: the older keyframe's stored thumbnail (what the memory trains on when it
        does not hold that keyframe) to :func:`airloop_ros.pipeline.training.learner_ops.cross_session_positive`."""
        with self.retrieval.lock:
            db = self.retrieval.db
            if match_id not in db:
                self.stats.count("cross_session_positive_unknown")
                return
            rec = db.record(match_id)
            try:
                rgb = db.thumbnails([match_id])[0]
            except (KeyError, ValueError, OSError):  # a store without it (reembed off, or a torn older store)
                rgb = None
        meta = FrameMeta(id=match_id, stamp=rec.stamp, env=rec.env, pose=rec.pose)
        self.trainer.apply_now("cross_session_positive", query_id, match_id, rgb, meta)

    def update_map_poses(self, ids, poses, groups, newest_id: int, newest_covariance) -> int:
        """The backend's KeyframePoses (:class:`airloop_ros.pipeline.proximity.ProximityMap`); how many poses were taken."""
        if self.proximity is None:
            return 0
        self.stats.count("map_pose_messages")
        ids = np.asarray(ids, np.int64).reshape(-1)
        with self.retrieval.lock:
            held = np.isin(ids, np.asarray(self.retrieval.db.ids(), np.int64))

        def odom_of(kid: int):
            with self.retrieval.lock:
                db = self.retrieval.db
                return db.record(kid).pose if kid in db else None
        return self.proximity.update(ids, poses, groups, newest_id, newest_covariance, held, odom_of)

    def update_keyframe_poses(self, stamps_ns, poses) -> int:
        """Relabel the training memory with optimised keyframe poses (labels.pose_source backend).

        ``stamps_ns`` (n,) keyframe image stamps, ``poses`` (n, 7) world <- body
        in the backend's map frame. Stamps of no keyframe are skipped; poses that
        moved less than 1 mm / 0.01 degree since last time are not sent again.
        The newest matched keyframe's map <- odom correction moves the odometry
        poses of keyframes pushed later (until the next update). The relabelling
        runs on the trainer thread (a command); returns how many poses were sent.
        """
        poses = np.asarray(poses, np.float64).reshape(-1, 7)
        stamps = [int(s) for s in stamps_ns]
        if len(stamps) != len(poses):
            raise ValueError(f"update_keyframe_poses: {len(stamps)} stamps but {len(poses)} poses")
        with self.retrieval.lock:
            db = self.retrieval.db
            # (keyframe id, index into poses) for the stamps that are keyframes: one lookup for the path
            found = [(k, i) for i, k in enumerate(db.ids_at_stamps(stamps)) if k is not None]
            odom = {k: db.record(k).pose for k, _ in found}
        ids, send = [], []
        for kid, i in found:
            old = self._backend_poses.get(kid)
            if old is not None and np.abs(old[:3] - poses[i, :3]).max() < 1e-3 \
                    and abs(abs(float(np.dot(old[3:], poses[i, 3:]))) - 1.0) < 1e-8:
                continue
            ids.append(kid)
            send.append(poses[i])
        if found:
            newest, i = max(found)
            if odom[newest] is not None:
                self.worker.label_correction = pose_to_matrix(poses[i]) @ np.linalg.inv(pose_to_matrix(odom[newest]))
        if not ids or not self.training_cfg.enabled:
            return 0
        for kid, pose in zip(ids, send):
            self._backend_poses[kid] = pose.copy()
        ids_a, poses_a = np.array(ids, np.uint64), np.array(send)

        self.trainer.apply("update_poses", ids_a, poses_a)
        return len(ids)
