"""The worker: keyframes described, queried and stored in one hold of the retrieval lock; the seam to its output."""

from __future__ import annotations

import logging
import threading

import numpy as np

from airloop_ros.pipeline.candidates import CandidateOutput
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.pose_history import PoseHistory
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import Frame, Snapshot, embed_snapshot
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.verifier import fetch_count
from airloop_ros.pipeline.worker import Worker
from airloop_ros.settings import NodeConfig, validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing import TINY
from airloop_ros.testing.synthetic import circle_route, place_image
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot


class Rig:
    """A worker with real collaborators, driven frame by frame on the test's thread."""

    def __init__(self, reembed=False, on_matches=None, verifies=False, proximity=None, retrieval=None, **over):
        self.p = validate(TINY | {"reembed.enabled": reembed, "training.enabled": True} | over)
        cfg = NodeConfig.from_params(self.p)
        self.learner = learner_from_params(cfg)
        self.snap = make_snapshot(self.learner)
        self.newest = self.snap
        db = KeyframeDatabase(self.p["model.dim"], self.p["retrieval.within_environment"], 90, keep_thumbnails=reembed)
        self.retrieval = retrieval or RetrievalState(db, self.snap, reembed)  # given: an earlier run's
        self.pushes = DropOldestQueue(64)
        self.history = PoseHistory(1000, 0.1, 5.0, 1e-3, 0.0)
        self.stats = Stats()
        self.results, self.envs, self.wakes = [], [], []
        # with verification on, the verifier's rule says how many matches to fetch (as the engine wires it)
        fetch = (lambda: fetch_count(cfg.verification, cfg.retrieval)) if cfg.verification.enabled else None
        self.worker = Worker(
            cfg.retrieval, cfg.odom, cfg.training, cfg.environment, DropOldestQueue(8), self.pushes, self.history, KeyframeSelector(0.5, 15.0, 0.0), self.retrieval,
            self.stats, logging.getLogger("test"), embed_snapshot, lambda: self.newest,
            on_matches or self.results.append, self.envs.append, lambda: self.wakes.append(1),
            lambda reason, detail: self.stats.drop(reason), threading.Event(), fetch_count=fetch,
            verifies=verifies, proximity=proximity)

    def frame(self, stamp, pose, place, visit, env="default"):
        ns = int(round(stamp * 1e9))
        self.history.add(stamp, pose)
        self.history.add(stamp + 0.001, pose)  # odometry past the image: no waiting
        self.worker.process(Frame(ns, "cam", place_image(place, visit, (60, 80)), env, 0.0))


def test_revisits_hand_their_matches_on_and_keyframes_go_to_the_trainer():
    rig = Rig()
    for stamp, pose, k, v in circle_route(8, 2.0, t0_s=10.0):
        rig.frame(stamp, pose, k, v)
    assert len(rig.retrieval.db) == 16 and len(rig.results) == 16
    first, second = rig.results[:8], rig.results[8:]
    assert all(not r.matches for r in first)
    for r in second:  # the same place one lap earlier, and only it (TINY's similarity threshold)
        assert [rec.id for _, rec in r.matches] == [r.keyframe_id - 8]
        assert r.model_version == rig.snap.version and r.pose is not None
        assert r.image.shape == (60, 80, 3)
    queued = rig.pushes.drain()
    assert [m.id for _, m, _ in queued] == list(range(16)) and len(rig.wakes) == 16
    assert rig.stats.counts()["keyframes"] == 16 and "candidates" not in rig.stats.counts()


def test_a_stage_between_worker_and_output_decides_what_is_published():
    published = []
    stats = Stats()
    output = CandidateOutput(stats, published.append)

    def verifier(result):  # stands in for geometric verification: keeps matches of even keyframes only
        kept = tuple((m, rec) for m, rec in result.matches if rec.id % 2 == 0)
        output(type(result)(result.keyframe_id, result.frame, result.image, result.pose, result.model_version,
                            kept))

    rig = Rig(on_matches=verifier)
    for stamp, pose, k, v in circle_route(8, 2.0, t0_s=10.0):
        rig.frame(stamp, pose, k, v)
    assert [(c.query_id, c.match_id) for c in published] == [(i, i - 8) for i in range(8, 16, 2)]
    assert stats.counts()["candidates"] == 4


def test_query_model_follows_snapshots_only_without_reembedding():
    for reembed in (False, True):
        rig = Rig(reembed=reembed)
        route = circle_route(8, 1.0, t0_s=10.0)
        rig.frame(*route[0])
        model, _ = rig.learner.snapshot_model()
        rig.newest = Snapshot(7, model)  # the trainer took a newer snapshot
        rig.frame(*route[1])
        if reembed:  # only the re-embedder moves it, together with the database
            assert rig.retrieval.query is rig.snap and rig.results[-1].model_version == 0
        else:
            assert rig.retrieval.query is rig.newest and rig.results[-1].model_version == 7
            assert rig.retrieval.db.versions().tolist() == [0, 7]  # a mixed database, by design


def test_automatic_environments_start_after_n_keyframes():
    rig = Rig(**{"environment.auto_every_keyframes": 3, "environment.initial": "run"})
    for stamp, pose, k, v in circle_route(8, 1.0, t0_s=10.0)[:7]:
        rig.frame(stamp, pose, k, v, env=rig.envs[-1] if rig.envs else "run")  # as admission would tag them
    assert rig.envs == ["run_1", "run_2"]


def test_every_keyframe_is_announced_before_its_matches_and_verification_widens_the_query():
    order = []
    rig = Rig(on_matches=lambda m: order.append(("matches", m.keyframe_id)),
              **{"retrieval.min_similarity": -1.0, "retrieval.max_candidates": 1, "verification.top_k": 4,
                 "verification.enabled": True})
    rig.worker.on_keyframe = lambda m: order.append(("keyframe", m.keyframe_id))
    for stamp, pose, k, v in circle_route(8, 2.0, t0_s=10.0):
        rig.frame(stamp, pose, k, v)
    assert order == [(what, k) for k in range(16) for what in ("keyframe", "matches")]
    # the verifier checks the top 4 and publishes at most max_candidates: the worker retrieves 4
    rig2 = Rig(**{"retrieval.min_similarity": -1.0, "retrieval.max_candidates": 1, "verification.top_k": 4,
                  "verification.enabled": True, "retrieval.exclude_recent_keyframes": 0, "retrieval.exclude_recent_s": 0.0})
    for stamp, pose, k, v in circle_route(8, 2.0, t0_s=10.0):
        rig2.frame(stamp, pose, k, v)
    assert [len(r.matches) for r in rig2.results] == [min(i, 4) for i in range(16)]
    rig3 = Rig(**{"retrieval.min_similarity": -1.0, "retrieval.max_candidates": 1, "verification.top_k": 4,
                  "verification.enabled": False, "retrieval.exclude_recent_keyframes": 0,
                  "retrieval.exclude_recent_s": 0.0})
    for stamp, pose, k, v in circle_route(8, 2.0, t0_s=10.0):
        rig3.frame(stamp, pose, k, v)
    assert [len(r.matches) for r in rig3.results] == [min(i, 1) for i in range(16)]


def test_backend_correction_moves_the_poses_pushed_for_training():
    import numpy as np

    from airloop_core.geometry import pose_to_matrix
    rig = Rig()
    shift = pose_to_matrix(np.r_[3.0, 0, 0, 0, 0, 0, 1])
    rig.worker.label_correction = shift
    route = circle_route(4, 2.0, t0_s=10.0)
    for stamp, pose, k, v in route:
        rig.frame(stamp, pose, k, v)
    pushed = rig.pushes.drain()
    for (_, meta, _), (_, pose, _, _) in zip(pushed, route):
        np.testing.assert_allclose(meta.pose[:3], np.asarray(pose[:3]) + [3.0, 0, 0], atol=1e-9)
    # the database keeps the odometry pose (what the Keyframe message and the backend see)
    np.testing.assert_allclose(rig.retrieval.db.record(0).pose[:3], route[0][1][:3], atol=1e-9)


def test_a_keyframe_without_a_pose_is_not_handed_on_and_one_with_a_pose_carries_its_covariance():
    rig = Rig()
    handed = []
    rig.worker.on_keyframe = handed.append
    # no odometry yet (it arrives after the camera's first image): a keyframe, but no pose to publish
    rig.worker.process(Frame(5_000_000_000, "cam", place_image(0, 0, (60, 80)), "default", 0.0))
    assert len(rig.retrieval.db) == 1 and handed == []
    assert rig.stats.counts()["keyframes_without_pose"] == 1 and rig.stats.drops() == {}
    assert len(rig.results) == 1 and rig.results[0].pose is None  # retrieval still ran
    cov = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    rig.history.add(10.0, np.array([0.0, 0, 0, 0, 0, 0, 1]), cov)
    rig.history.add(11.0, np.array([2.0, 0, 0, 0, 0, 0, 1]), 3 * cov)
    rig.worker.process(Frame(10_500_000_000, "cam", place_image(1, 0, (60, 80)), "default", 0.0))
    assert [m.keyframe_id for m in handed] == [1]
    np.testing.assert_allclose(handed[0].pose[:3], [1.0, 0, 0])
    np.testing.assert_allclose(handed[0].pose_covariance, 2 * cov)
    assert rig.stats.counts()["keyframes_without_pose"] == 1 and rig.stats.drops() == {}


class _Tie:
    """Stands in for the proximity map: only whether today is tied in, and no proposals."""

    def __init__(self, tied_in):
        self.tied_in = tied_in

    def propose(self, pose, exclude=()):
        return []


def test_before_the_tie_in_older_sessions_best_matches_come_by_rank_whatever_the_gates():
    """retrieval.older_session_top_k: yesterday's (earlier-stamped) keyframes best first, no similarity gate,
    none of today's, marked in Matches.older; off once tied in, at 0, and without a verifier."""
    closed = {"retrieval.min_similarity": 1.0, "retrieval.min_similarity_other_environment": 1.0,
              "retrieval.within_environment": False, "retrieval.older_session_top_k": 2,
              "verification.enabled": True, "training.enabled": False}

    def today(tied_in=False, verifies=True, **over):
        yesterday = Rig(verifies=True, **closed)
        for stamp, pose, k, v in circle_route(8, 1.0, t0_s=10.0):
            yesterday.frame(stamp, pose, k, v, env="summer")
        assert all(not r.matches for r in yesterday.results)  # one run: nothing is older than its first keyframe
        rig = Rig(verifies=verifies, proximity=_Tie(tied_in), retrieval=yesterday.retrieval, **(closed | over))
        rig.worker.selector.next_id = 8  # ids go on from yesterday's, as after a state load
        db = rig.retrieval.db
        for stamp, pose, k, v in circle_route(8, 1.0, t0_s=1000.0):
            rig.frame(stamp, pose, k, v + 1, env="winter")
        return rig, db

    rig, db = today()
    assert len(rig.results) == 8
    for r in rig.results:
        assert r.older == tuple(range(len(r.matches))) and len(r.matches) == 2  # every match is an older one
        ids = [m.id for m, _ in r.matches]
        assert all(i < 8 for i in ids) and all(rec.env == "summer" for _, rec in r.matches)
        sims = [m.similarity for m, _ in r.matches]
        assert sims == sorted(sims, reverse=True) and max(sims) < 1.0  # below both gates: the rank decided
        assert ids[0] == r.keyframe_id - 8  # the same place yesterday ranks first
        assert set(r.sources) <= {"appearance"}
    assert rig.stats.counts()["older_session_proposals"] == 16
    for over in (dict(tied_in=True), dict(verifies=False), {"retrieval.older_session_top_k": 0}):
        quiet, _ = today(**over)
        assert all(not r.matches and r.older == () for r in quiet.results), over
        assert "older_session_proposals" not in quiet.stats.counts()
