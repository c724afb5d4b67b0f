"""The worker thread: admitted frame -> pose -> keyframe? -> descriptor -> matches -> trainer.

For each frame from the admission queue: the pose at its stamp (waiting a
bounded time for odometry to pass it), keyframe selection, the descriptor with
the query model, the database query and the keyframe's insertion (one hold of
the retrieval lock, so query and database are one model version), the
:class:`~airloop_ros.pipeline.records.Matches` handed to ``on_keyframe`` (the node
publishes the keyframe; only one with a pose) and ``on_matches`` (by default the
candidate output; a verification stage goes in between), and a keyframe with
a pose handed to the trainer's queue. One bad frame is counted and dropped;
retrieval goes on.

State: the automatic environment counters (this thread's only) and the
keyframe selector, which is this thread's except that a state load (trainer,
under the retrieval lock) moves its id counter forward and a save reads it;
the retrieval pair lives in :class:`~airloop_ros.pipeline.retrieval.RetrievalState`
under its lock.

Without re-embedding (``reembed.enabled`` false) the database keeps each
keyframe's descriptor as first computed, so it holds descriptors of several
model versions by design, and the query model follows the trainer's newest
snapshot (taken at a keyframe, under the retrieval lock). With re-embedding
only the re-embedder moves the query model, together with the descriptors.

With a fleet (:class:`~airloop_ros.fleet.sharing.FleetStore`, ``fleet.enabled``) each
keyframe is also handed to it to share, and queried against the other robots'
keyframes (the fleet's own lock, after the retrieval lock is released): those
matches follow the own ones in :attr:`Matches.matches`, their records
:class:`~airloop_ros.fleet.wire.SharedKeyframe`.
"""

from __future__ import annotations

import threading
import time
import traceback
from typing import Callable

import numpy as np

from airloop_core.geometry import matrix_to_pose, pose_to_matrix
from airloop_core.index import Match
from airloop_core.memory import FrameMeta
from airloop_ros.pipeline.depth_pairing import DepthPairing
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.pose_history import PoseHistory, PoseLookup
from airloop_ros.pipeline.proximity import ProximityMap
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import Frame, Matches, Snapshot
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.trunk_cache import TrunkCache
from airloop_ros.settings import EnvironmentConfig, OdomConfig, RetrievalConfig, TrainingConfig

__all__ = ["Worker"]

_STAMP_EPS_S = 1e-6  # so that the run's first keyframe itself counts as today's


class Worker:
    """``run()`` is the thread body (until ``stop`` is set); ``process(frame)`` one frame (see module docstring).

    Callables: ``embed(snapshot, frames) -> (B, D)`` (unused with a ``trunk`` cache, which describes
    through the frozen stages' output); ``latest() -> Snapshot``
    (the trainer's newest); ``on_matches(Matches)``; ``begin_environment(name)``
    (automatic environments); ``wake_trainer()`` after a keyframe is queued for
    it; ``drop(reason, detail)``; ``on_keyframe(Matches)`` for every keyframe
    that has a pose, before its matches (one without is counted as ``keyframes_without_pose``);
    ``fetch_count() -> int``: how many own matches to retrieve per keyframe, asked of whoever
    checks them (:meth:`VerificationStage.fetch_count`); default ``retrieval.max_candidates``.
    ``verifies``: the matches go to verification, so a keyframe's depth image stays paired for it.

    Sections read: ``retrieval`` (gates, exclusions; the gates at each keyframe: runtime
    parameters), ``odom`` (``wait_s``), ``training`` (``enabled``), ``environment``.
    """

    def __init__(self, retrieval_cfg: RetrievalConfig, odom_cfg: OdomConfig, training_cfg: TrainingConfig,
                 environment_cfg: EnvironmentConfig, frames: DropOldestQueue, pushes: DropOldestQueue, history: PoseHistory,
                 selector: KeyframeSelector, retrieval: RetrievalState, stats: Stats, log,
                 embed: Callable[[Snapshot, np.ndarray], np.ndarray], latest: Callable[[], Snapshot],
                 on_matches: Callable[[Matches], None], begin_environment: Callable[[str], object],
                 wake_trainer: Callable[[], None], drop: Callable[[str, str], None],
                 stop: threading.Event, on_keyframe: Callable[[Matches], None] | None = None, fleet=None,
                 trunk: TrunkCache | None = None, pairing: DepthPairing | None = None,
                 proximity: ProximityMap | None = None, fetch_count: Callable[[], int] | None = None,
                 verifies: bool = False):
        self.retrieval_cfg, self.odom_cfg = retrieval_cfg, odom_cfg
        self.training_cfg, self.environment_cfg = training_cfg, environment_cfg
        self.fetch_count = fetch_count or (lambda: self.retrieval_cfg.max_candidates)
        self.verifies = verifies
        self.frames = frames
        self.pushes = pushes
        self.history = history
        # set by the node while a publisher is on the odometry topic: then a frame that comes before
        # any odometry waits for it too (a late odometry's first samples), camera-only use does not
        self.expect_odometry = False
        self.selector = selector
        self.retrieval = retrieval
        self.stats = stats
        self.log = log
        self.embed = embed
        self.latest = latest
        self.on_matches = on_matches
        self.begin_environment = begin_environment
        self.wake_trainer = wake_trainer
        self.drop = drop
        self.stop = stop
        self.on_keyframe = on_keyframe or (lambda m: None)
        self.fleet = fleet
        # With frozen stages: describe through their output, computed once and also handed to the
        # trainer and the re-embedder's cache (None: ``embed`` as it is).
        self.trunk = trunk
        # depth images wait for the frames still queued here; a frame that is no keyframe lets its depth go
        self.pairing = pairing
        # once today's session is tied into an older map: older keyframes near today's map pose
        self.proximity = proximity
        # map <- odom of the pose graph's latest optimised keyframe (labels.pose_source backend): keyframes
        # pushed for training before the backend has optimised them get their odometry pose moved by it,
        # so one memory holds poses of one frame. None: odometry as it is. Replaced whole (atomic swap).
        self.label_correction: np.ndarray | None = None
        # stamp of this run's first keyframe: what is stamped before it is older sessions' (the
        # retrieval exclusions already take the keyframes in time order)
        self._first_stamp: float | None = None
        self._env = environment_cfg.initial  # environment of the last frame
        self._env_keyframes = 0  # keyframes in it (auto environments)
        self._auto_env_count = 0

    def run(self) -> None:
        while not self.stop.is_set():
            item = self.frames.get(timeout=0.5)
            if item is None:
                continue
            try:
                self.process(item)
            except Exception as exc:  # one bad frame must not stop retrieval
                self.drop("processing_error", f"{type(exc).__name__}: {exc}")
                self.log.debug(traceback.format_exc())
            finally:
                self.stats.count("frames_processed")

    def pose_for(self, f: Frame) -> PoseLookup:
        """Pose (and covariance) at the frame's stamp; waits (up to odom.wait_s since arrival) for odometry to pass it.

        Waiting even when the newest sample is within tolerance: interpolating
        with the next sample beats taking the previous one. Without any odometry
        yet it waits only while odometry is expected (``expect_odometry``), not in
        camera-only use.
        """
        stamp = f.stamp_ns * 1e-9
        latest = self.history.latest_stamp
        if (latest is None and self.expect_odometry) or (latest is not None and stamp > latest):
            remaining = self.odom_cfg.wait_s - (time.monotonic() - f.t_enqueue)
            if remaining > 0:
                self.history.wait_until(stamp, remaining)
        return self.history.lookup(stamp)

    def _other_environment_gate(self) -> float:
        """The similarity a match from another environment needs: lower until today is tied into the older
        map (retrieval.min_similarity_other_environment), then the usual gate (proximity finds those places)."""
        c = self.retrieval_cfg
        return c.min_similarity if self._tied_in() else c.min_similarity_other_environment

    def _tied_in(self) -> bool:
        """Today's session is tied into the older map (the proximity map says so; none: never)."""
        return self.proximity is not None and self.proximity.tied_in

    def _older(self, desc: np.ndarray, env: str, stamp: float, found) -> tuple:
        """Older sessions' best matches of a new keyframe while today is not tied in (under the retrieval
        lock): (Match, record) pairs not among ``found``, best first, with no similarity gate. Today's
        keyframes (stamped from this run's first keyframe on) are excluded, so yesterday's places are
        not crowded out by today's, whatever the model's similarity scale. Only for a verifier: ungated
        matches are never published unchecked."""
        k = self.retrieval_cfg.older_session_top_k
        if k <= 0 or not self.verifies or self._first_stamp is None or self._tied_in():
            return ()
        c, db = self.retrieval_cfg, self.retrieval.db
        today = max(c.exclude_recent_s, stamp - self._first_stamp + _STAMP_EPS_S)
        have = {m.id for m in found}
        older = [m for m in db.query(desc, env, stamp, k, -1.0, today, c.exclude_recent_keyframes)
                 if m.id not in have]
        if older:
            self.stats.count("older_session_proposals", len(older))
        return tuple((m, db.record(m.id)) for m in older)

    def _near(self, desc: np.ndarray, pose, found) -> tuple:
        """Proximity matches of a new keyframe (under the retrieval lock): (Match, record) pairs, nearest first."""
        if self.proximity is None:
            return ()
        ids = self.proximity.propose(pose, exclude=[m.id for m in found])
        db = self.retrieval.db
        ids = [i for i in ids if i in db]  # a load may have replaced the database meanwhile
        if not ids:
            return ()
        sims = db.similarities(desc, ids)
        self.stats.count("proximity_proposals", len(ids))
        out = []
        for i, s in zip(ids, sims):
            rec = db.record(i)
            out.append((Match(int(i), rec.stamp, float(s)), rec))
        return tuple(out)

    def process(self, f: Frame) -> None:
        kept = False
        try:
            kept = self._process(f)
        finally:
            if self.pairing is not None and not (kept and self.verifies):
                self.pairing.discard(f.stamp_ns)  # only a keyframe's depth is verified

    def _process(self, f: Frame) -> bool:
        """True when ``f`` became a keyframe."""
        if f.env != self._env:
            self._env, self._env_keyframes = f.env, 0
        found_pose = self.pose_for(f)
        pose = found_pose.pose
        if pose is None:
            self.stats.count("frames_without_pose")
        stamp = f.stamp_ns * 1e-9
        last = self.selector.last_stamp
        if last is not None and stamp < last:
            self.selector.reset()  # time jumped back (accepted as a restart by admission)
            self._first_stamp = None
        kid = self.selector.consider(stamp, pose)
        if kid is None:
            return False
        if self._first_stamp is None:
            self._first_stamp = stamp
        c = self.retrieval_cfg
        r = self.retrieval
        if not r.reembed:
            newest = self.latest()
            if newest is not r.query:
                with r.lock:
                    r.query = newest
        jpeg, seen = None, f.rgb
        if r.db.keep_thumbnails:
            jpeg, seen = r.db.make_thumbnail(f.rgb)
        trunk, feats = self.trunk, None
        with r.lock:
            snap = r.query
            if trunk is not None:
                feats, d = trunk.describe(snap, seen[None])
                desc, feats = d[0], feats[0]
            else:
                desc = self.embed(snap, seen[None])[0]
            gate, other = c.min_similarity, self._other_environment_gate()
            found = r.db.query(desc, f.env, stamp, self.fetch_count(), min(gate, other),
                               c.exclude_recent_s, c.exclude_recent_keyframes)
            pairs = tuple((m, rec) for m, rec in ((m, r.db.record(m.id)) for m in found)
                          if m.similarity >= gate or rec.env != f.env)
            found = [m for m, _ in pairs]
            older = self._older(desc, f.env, stamp, found)
            near = self._near(desc, pose, found + [m for m, _ in older])
            r.db.add(kid, f.stamp_ns, f.env, pose, f.frame_id, desc, snap.version, None, jpeg)
            if feats is not None and jpeg is not None:
                trunk.put(r.db, kid, feats)
            db_size = len(r.db)
        self.stats.count("keyframes")
        self.stats.set("database_size", db_size)
        older_rows = tuple(range(len(pairs), len(pairs) + len(older)))
        pairs += older
        sources = ("appearance",) * len(pairs) + ("proximity",) * len(near)
        pairs += near
        if self.fleet is not None:
            self.fleet.own_keyframe(kid, f.stamp_ns, f.frame_id, f.env, desc, snap.version)
            shared = tuple(self.fleet.query(desc, f.env))
            pairs += shared
            sources += ("appearance",) * len(shared)
        result = Matches(kid, f, seen, pose, snap.version, pairs, pose_covariance=found_pose.covariance,
                         sources=sources, older=older_rows)
        if pose is not None:
            self.on_keyframe(result)
        else:
            # A pose-graph backend would take a made-up pose for odometry; the keyframe stays in the
            # database (camera-only retrieval), only its publication as a graph node is skipped.
            # Counted, not a drop: camera-only use has no pose ever and is no input fault.
            if not self.stats.counts().get("keyframes_without_pose"):
                self.log.warning(f"keyframe {kid} at {stamp:.3f} s has no odometry pose: not published on "
                                 "~/keyframes [further ones only counted: keyframes_without_pose]")
            self.stats.count("keyframes_without_pose")
        self.on_matches(result)
        if pose is not None and self.training_cfg.enabled:
            correction = self.label_correction
            label_pose = pose if correction is None else matrix_to_pose(correction @ pose_to_matrix(pose))
            meta = FrameMeta(id=kid, stamp=stamp, env=f.env, pose=label_pose)
            if self.pushes.put((f.rgb, meta, feats)) is not None:
                self.drop("memory_queue_full", "training falls behind the keyframe rate")
            self.wake_trainer()
        self._env_keyframes += 1
        n = self.environment_cfg.auto_every_keyframes
        if n > 0 and self._env_keyframes >= n:
            self._auto_env_count += 1
            self.begin_environment(f"{self.environment_cfg.initial}_{self._auto_env_count}")
        return True
