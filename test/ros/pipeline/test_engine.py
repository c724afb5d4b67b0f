"""The ROS-free engine: database/model consistency after re-embedding, labelling, environments, autosave."""

from __future__ import annotations

import os

import numpy as np
import pytest

from airloop_ros.pipeline.engine import Engine
from airloop_ros.testing import TINY, wait_for, wait_settled
from airloop_ros.testing.synthetic import circle_route, place_image


def params(**kw):
    # appearance-only candidates on the worker thread: these tests count them when the worker settles
    # (verification: test_verifier.py)
    p = dict(TINY, **{"verification.enabled": False})
    p.update({k.replace("__", "."): v for k, v in kw.items()})
    return p


def feed(eng, route, visit_offset=0, poses=True):
    for stamp, pose, k, v in route:
        ns = int(round(stamp * 1e9))
        if poses:
            eng.submit_pose(ns, pose)
        eng.submit_image(ns, "cam", place_image(k, v + visit_offset, (60, 80)))
        # the worker finishes each frame before the next arrives: no queue overflow, and an automatic
        # environment switch after a keyframe tags the next frame (as it would a frame received later)
        wait_settled(eng, what="worker processed the frame")


@pytest.fixture
def engine_factory(engines):
    return lambda **kw: engines(params(**kw))


@pytest.mark.parametrize("split", [False, True], ids=["whole_model", "frozen_trunk_cached"])
def test_reembedding_makes_database_match_the_query_model(engine_factory, split):
    # split: frozen stages, so the worker describes through the trunk cache and the re-embedder
    # runs only the trained stages on what it cached
    extra = {"model__freeze_stages": 2, "training__store": "features"} if split else {}
    eng = engine_factory(training__enabled=True, reembed__min_version_delta=3, training__snapshot_every_steps=3,
                         labels__pos_dist_m=1.5, labels__neg_dist_m=4.0, retrieval__min_similarity=-1.0,
                         retrieval__within_environment=True, **extra)  # one index per environment: "default" below
    cands = []
    eng.on_candidate = cands.append
    eng.start()
    feed(eng, circle_route(16, 2.0, t0_s=10.0))
    seen = {}

    def reembedded():  # a re-embed done and >= 3 rows at the query model's version, read under one lock
        if eng.stats.counts().get("reembeds", 0) < 1:
            return False
        with eng._db_lock:
            snap, versions = eng._query, eng.db.versions()
            if (versions == snap.version).sum() < 3:
                return False
            ids = eng.db.layout()["default"]
            seen.update(snap=snap, versions=versions, stored=eng.db._indexes["default"].descriptors(),
                        thumbs=eng.db.thumbnails(ids))
        return True
    wait_for(reembedded, 60, "a re-embed reaching the query model")
    snap, versions, stored, thumbs = seen["snap"], seen["versions"], seen["stored"], seen["thumbs"]
    assert snap.version >= 3
    # independent recomputation: every row at the query model's version is that snapshot applied to
    # the stored thumbnail (re-embedded in slices, or added since by the worker): one model, one input
    import torch

    from airloop_core.model import frames_to_tensor
    at_query = versions == snap.version
    assert at_query.sum() >= 3
    if split:  # the head of the float16 trunk output, whether cached by the worker or not
        from airloop_core.model.embed import embed_trunk_features, trunk_features
        expect = embed_trunk_features(snap.model, trunk_features(snap.model, thumbs[at_query]))
        assert eng.stats.get("trunk_cache_bytes") > 0 and not eng.stats.counts().get("trunk_cache_misses")
    else:
        with torch.no_grad():
            expect = snap.model(frames_to_tensor(thumbs[at_query], (60, 80))).numpy()
    np.testing.assert_allclose(stored[at_query], expect, atol=1e-4 if split else 1e-5)
    # a later keyframe's candidate is described by the query model of its time
    n = len(cands)
    feed(eng, circle_route(16, 0.25, t0_s=100.0), visit_offset=5)
    wait_for(lambda: len(cands) >= n + 4, 20, "candidates")
    for c in cands[n:]:
        assert c.model_version >= snap.version


def test_without_reembedding_query_model_follows_snapshots(engine_factory):
    eng = engine_factory(training__enabled=True, reembed__enabled=False, training__snapshot_every_steps=2,
                         labels__pos_dist_m=1.5, labels__neg_dist_m=4.0)
    eng.start()
    feed(eng, circle_route(16, 1.0, t0_s=10.0))
    wait_for(lambda: eng.learner_version() >= 4, 60, "training steps")
    feed(eng, circle_route(16, 0.5, t0_s=100.0), visit_offset=1)
    wait_for(lambda: len(eng.db) == 24, 20, "keyframes")
    versions = eng.db.versions()
    assert versions.min() == 0 and versions.max() >= 2  # a mixed database, by design
    assert eng.db.thumbnail_bytes() == 0  # no thumbnails kept when they are never re-embedded


def test_images_without_pose_are_described_and_queried_but_not_labelled(engine_factory):
    eng = engine_factory(training__enabled=True, keyframes__max_interval_s=0.5, retrieval__min_similarity=0.996)
    cands = []
    eng.on_candidate = cands.append
    eng.start()
    feed(eng, circle_route(8, 2.0, t0_s=10.0), poses=False)
    wait_for(lambda: len(eng.db) == 16, 20, "keyframes")
    assert eng.stats.counts()["frames_without_pose"] == 16
    assert all(eng.db.record(i).pose is None for i in range(16))
    assert {(c.query_id, c.match_id) for c in cands} == {(i, i - 8) for i in range(8, 16)}
    assert eng.stats.counts().get("memory_pushes", 0) == 0 and len(eng.learner.memory) == 0


def test_odometry_lagging_behind_the_image_is_waited_for(engine_factory):
    eng = engine_factory(training__enabled=False, odom__wait_s=5.0)
    eng.start()
    pose = np.array([1.0, 2.0, 0, 0, 0, 0, 1])
    eng.submit_pose(1_500_000_000, pose)
    eng.submit_image(2_000_000_000, "cam", place_image(0, 0, (60, 80)))  # newer than any odometry
    eng.submit_pose(2_500_000_000, pose + np.r_[2.0, 0, 0, 0, 0, 0, 0])
    wait_for(lambda: len(eng.db) == 1, 20, "keyframe")
    np.testing.assert_allclose(eng.db.record(0).pose[:3], [2.0, 2.0, 0.0])  # interpolated at t = 2 s


def test_environment_switches_follow_frame_order_and_auto_consolidation(engine_factory):
    eng = engine_factory(training__enabled=True, training__min_frames=1000, environment__auto_every_keyframes=4,
                         environment__initial="run")
    eng.start()
    feed(eng, circle_route(8, 1.0, t0_s=10.0))
    wait_for(lambda: eng.stats.counts().get("memory_pushes", 0) == 8, 20, "pushes")
    envs = [eng.db.record(i).env for i in range(8)]
    assert envs == ["run"] * 4 + ["run_1"] * 4
    assert eng.environment == "run_2"  # switched after keyframe 8 ...
    # ... but learned only once a keyframe of it arrives: never an empty environment
    assert eng.learner.environments == ["run", "run_1"]
    assert eng.learner.env_name == "run_1" and len(eng.learner.memory) == 4  # memory reset per environment
    out = eng.begin_environment("manual")
    assert out == {"previous": "run_2", "model_version": 0, "unchanged": False}
    assert eng.begin_environment("manual")["unchanged"] is True
    feed(eng, circle_route(8, 0.5, t0_s=100.0))
    wait_for(lambda: eng.learner.env_name == "manual", 20, "new environment learned")
    assert eng.learner.environments == ["run", "run_1", "manual"]
    assert eng.stats.counts()["environments"] == 3
    with pytest.raises(ValueError, match="non-empty"):
        eng.begin_environment(" ")


def test_autosave_and_final_save(engine_factory, tmp_path):
    state = str(tmp_path / "s.ckpt")
    eng = engine_factory(training__enabled=False, state_path=state, autosave_period_s=0.05)
    eng.start()
    feed(eng, circle_route(4, 1.0, t0_s=10.0))
    wait_for(lambda: os.path.exists(state) and eng.stats.counts().get("saves", 0) >= 1, 20,
             "an autosave")
    feed(eng, circle_route(4, 1.0, t0_s=100.0))
    eng.stop()  # final save covers the keyframes since the last autosave
    back = Engine(params(training__enabled=False, state_path=state))
    assert len(back.db) == 8 and back.selector.next_id == 8
    assert back.learner_version() == 0


def test_load_refuses_another_backbone(tmp_path, engine_factory):
    state = str(tmp_path / "s.ckpt")
    eng = engine_factory(training__enabled=False, state__directory=str(tmp_path))
    eng.start()
    eng.save_state(state)
    with pytest.raises(ValueError, match="dim"):
        Engine(params(state_path=state, model__dim=32))
    other = engine_factory(training__enabled=False, model__dim=32, state__directory=str(tmp_path))
    other.start()
    with pytest.raises(ValueError, match="dim"):
        other.load_state(state)
    assert other.learner.model.dim == 32


def test_image_within_tolerance_of_old_odometry_still_waits_for_the_next_sample(engine_factory):
    import threading
    eng = engine_factory(training__enabled=False, odom__wait_s=5.0, odom__tolerance_s=0.1)
    waiting = threading.Event()
    inner = eng.history.wait_until

    def spy(stamp, timeout_s):
        waiting.set()
        return inner(stamp, timeout_s)
    eng.history.wait_until = spy
    eng.start()
    eng.submit_pose(1_000_000_000, np.array([0.0, 0, 0, 0, 0, 0, 1]))
    eng.submit_image(1_050_000_000, "cam", place_image(0, 0, (60, 80)))  # 50 ms after the newest sample
    wait_for(waiting.is_set, 20, "the worker waiting for odometry")
    eng.submit_pose(1_100_000_000, np.array([1.0, 0, 0, 0, 0, 0, 1]))
    wait_for(lambda: len(eng.db) == 1, 20, "keyframe")
    np.testing.assert_allclose(eng.db.record(0).pose[:3], [0.5, 0, 0])  # interpolated, not the older sample


def test_database_that_cannot_reembed_keeps_query_and_database_on_one_version(engine_factory, tmp_path):
    # keyframes saved by a node without re-embedding carry no thumbnails: their descriptors can never be
    # recomputed, so a newer snapshot must not become the query model (it would compare descriptors of
    # two model versions)
    state = str(tmp_path / "s.ckpt")
    old = engine_factory(training__enabled=False, reembed__enabled=False, state__directory=str(tmp_path))
    old.start()
    feed(old, circle_route(8, 1.0, t0_s=10.0))
    old.save_state(state)
    old.stop(final_save=False)
    eng = engine_factory(state_path=state, training__enabled=True, reembed__min_version_delta=2,
                         training__snapshot_every_steps=2, labels__pos_dist_m=1.5, labels__neg_dist_m=4.0,
                         retrieval__min_similarity=-1.0)
    assert len(eng.db) == 8 and not eng.db.can_reembed()
    cands = []
    eng.on_candidate = cands.append
    eng.start()
    feed(eng, circle_route(16, 1.0, t0_s=100.0))
    wait_for(lambda: eng.stats.counts().get("snapshots", 0) >= 2, 60, "two newer snapshots")
    n = len(cands)
    feed(eng, circle_route(16, 0.5, t0_s=200.0), visit_offset=1)
    st = eng.status()
    assert st["model_version"] >= 4 and len(cands) > n
    assert st["query_model_version"] == st["database_version"] == 0
    assert {c.model_version for c in cands} == {0}
    assert set(eng.db.versions().tolist()) == {0}
    assert st["counts"].get("reembeds", 0) == 0


def test_verified_loops_become_positive_pairs_in_the_training_memory(engine_factory):
    from airloop_core.images import DepthImage
    from bags_tools.synth import world
    recs = list(world.generate(7, ["city"], 80))  # frames 64+ revisit the start
    # labels that never call two keyframes positive from poses (1 cm): only the geometry does
    eng = engine_factory(verification__enabled=True, verification__positive_labels=True, training__enabled=True,
                         training__min_frames=100000,
                         labels__pos_dist_m=0.01, labels__neg_dist_m=0.02, model__input_height=120,
                         model__input_width=160, retrieval__min_similarity=-1.0, retrieval__exclude_recent_s=3.0,
                         depth__wait_s=5.0)
    got = []
    eng.on_candidate = got.append
    assert eng.set_camera_info(recs[0].K, 160, 120)
    eng.start()
    for r in recs:
        ns = int(round(r.stamp * 1e9))
        eng.submit_pose(ns, r.pose)
        eng.submit_depth(ns, DepthImage(r.depth, np.isfinite(r.depth) & (r.depth > 0)))
        eng.submit_image(ns, "camera", r.image)
        wait_settled(eng)
        wait_for(lambda: eng.verifier.pending() == 0, 60, "verification done")
    assert got and all(c.verified for c in got)
    wait_for(lambda: eng.stats.counts().get("positive_labels", 0) == len(got), 30, "positive labels")
    mem = eng.trainer.learner.memory
    for c in got:
        assert mem.relations[mem.slot_of(c.query_id), mem.slot_of(c.match_id)] == 1
    assert int((mem.relations == 1).sum()) == 2 * len({(c.query_id, c.match_id) for c in got})


@pytest.mark.parametrize("buffer", [160, 8], ids=["buffer_covers_queue", "buffer_below_queue"])
def test_keyframes_queued_behind_a_lagging_worker_keep_their_depth(buffer):
    # The worker is held until every frame (and its depth) has arrived, so all wait in its queue at
    # once. With depth.buffer_size >= image.queue_size each keyframe still finds its depth when it
    # is described (verified with depth); below it, the oldest depth left for room: counted and warned.
    import logging
    import threading

    from airloop_core.images import DepthImage
    from airloop_ros.pipeline.records import embed_snapshot
    from airloop_ros.testing.sensors import verifying_params
    from bags_tools.synth import world
    recs = list(world.generate(7, ["city"], 90))  # a lap: revisits to verify

    class Log(logging.Logger):
        def __init__(self):
            super().__init__("test")
            self.warnings = []

        def warning(self, msg, *a, **k):
            self.warnings.append(msg)
    log = Log()
    p = params(**verifying_params(image__queue_size=128, depth__buffer_size=buffer, depth__wait_s=0.0))
    eng = Engine(p, logger=log)
    gate = threading.Event()
    eng._embed = lambda snap, frames: (gate.wait(60), embed_snapshot(snap, frames))[1]
    try:
        eng.start()
        h, w = recs[0].image.shape[:2]
        assert eng.set_camera_info(recs[0].K, w, h)
        for r in recs:
            stamp = int(round(r.stamp * 1e9))
            eng.submit_pose(stamp, r.pose)
            eng.submit_depth(stamp, DepthImage(r.depth, np.isfinite(r.depth) & (r.depth > 0)))
            eng.submit_image(stamp, "camera", r.image)
        assert len(eng._frames) >= len(recs) - 1  # all queued behind the held worker (none dropped)
        gate.set()
        wait_settled(eng, what="worker processed every frame")
        wait_for(lambda: eng.verifier.pending() == 0, 60, "verification done")
        counts, drops = eng.stats.counts(), eng.stats.drops()
        assert counts["keyframes"] >= 20 and counts.get("verifications", 0) > 0
        if buffer >= 128:
            assert "verification_without_depth" not in counts and "depth_evicted" not in drops
            assert counts.get("verifications_accepted", 0) > 0 and not log.warnings
            assert len(eng.pairing) <= 1  # processed frames released their depth
        else:
            assert drops["depth_evicted"] > 0 and counts["verification_without_depth"] >= drops["depth_evicted"]
            assert any("depth.buffer_size 8 < image.queue_size 128" in m for m in log.warnings)
    finally:
        gate.set()
        eng.stop(final_save=False)


@pytest.mark.parametrize("thumbnails", [True, False], ids=["older_keyframes_kept_thumbnails", "store_without_images"])
def test_verified_loops_to_an_older_session_bring_its_keyframe_into_the_memory_as_a_positive(engine_factory,
                                                                                              tmp_path, thumbnails):
    """training.cross_session_positives: yesterday's keyframe, verified as today's revisit (the verifier's
    on_verified), is trained on beside today's; a store without yesterday's images is counted, and nothing
    else changes. (Verification itself across sessions: test_node_multisession.py over DDS.)"""
    kw = dict(training__enabled=True, training__min_frames=100000, labels__pos_dist_m=0.01,
              labels__neg_dist_m=0.02, state_path=str(tmp_path / "state.ckpt"), reembed__enabled=thumbnails)
    day1 = engine_factory(**kw)
    day1.start()
    feed(day1, circle_route(12, 2.0, t0_s=10.0))
    day1.save_state()
    yesterday = day1.db.ids()
    day1.stop(final_save=False)
    day2 = engine_factory(**kw, load_on_start=True, environment__initial="night")
    assert day2.session_first_id == max(yesterday) + 1
    day2.start()
    feed(day2, circle_route(12, 2.0, t0_s=100.0))
    today = [i for i in day2.db.ids() if i not in yesterday]
    mem = day2.trainer.learner.memory
    wait_for(lambda: all(mem.slot_of(i) is not None for i in today), 30, "today's keyframes in the memory")
    pairs = [(today[3], yesterday[3]), (today[5], yesterday[5])]
    for q, m in pairs:
        day2._on_verified(q, m)
    day2._on_verified(today[6], today[2])  # within today: no cross-session pair (positive_labels is off)
    if thumbnails:
        wait_for(lambda: day2.stats.counts().get("cross_session_positives", 0) == 2, 30, "positives")
        for q, m in pairs:
            assert mem.relations[mem.slot_of(q), mem.slot_of(m)] == 1
            assert mem.meta(mem.slot_of(m)).env == "default"  # yesterday's keyframe keeps its environment
        # what training sees of it is what the node described yesterday (its stored thumbnail)
        want = day2.trainer.learner._items(day2.db.thumbnails([pairs[0][1]]))[0]
        assert np.array_equal(mem.items([mem.slot_of(pairs[0][1])])[0], want)
        assert "cross_session_positive_no_image" not in day2.stats.drops()
    else:
        wait_for(lambda: day2.stats.drops().get("cross_session_positive_no_image", 0) == 2, 30, "counted")
        assert not day2.stats.counts().get("cross_session_positives")
        assert all(mem.slot_of(m) is None for _, m in pairs)
    assert all(mem.slot_of(i) is None for i in yesterday if i not in {m for _, m in pairs})
    assert mem.relations[mem.slot_of(today[6]), mem.slot_of(today[2])] != 1


def test_a_relative_state_path_lies_in_state_directory_whatever_the_working_folder(tmp_path, monkeypatch):
    states, elsewhere = tmp_path / "states", tmp_path / "elsewhere"
    elsewhere.mkdir()
    kw = dict(training__enabled=False, state_path="robot.ckpt", state__directory=str(states))
    eng = Engine(params(**kw))
    eng.start()
    feed(eng, circle_route(4, 1.0, t0_s=10.0))
    assert eng.save_state()["path"] == str(states / "robot.ckpt")
    eng.stop(final_save=False)
    monkeypatch.chdir(elsewhere)   # a node started from another folder finds it, and saves over it
    back = Engine(params(**kw))
    try:
        assert len(back.db) == 4 and back.selector.next_id == 4
        assert not (elsewhere / "robot.ckpt").exists()
    finally:
        back.stop(final_save=False)


def test_no_state_where_one_is_configured_is_said_at_start(tmp_path, caplog):
    import logging

    with caplog.at_level(logging.WARNING, logger="airloop"):
        eng = Engine(params(training__enabled=False, state_path=str(tmp_path / "never.ckpt")))
    try:
        assert any("no state at" in r.message and "never.ckpt" in r.message for r in caplog.records)
        assert eng.stats.get("state_missing_at_start") == str(tmp_path / "never.ckpt")
    finally:
        eng.stop(final_save=False)


def test_one_engine_per_state_the_second_names_the_first(tmp_path):
    from airloop_ros.pipeline.training.state_file import StateInUse

    first = Engine(params(training__enabled=False, state_path=str(tmp_path / "a.ckpt")))
    try:
        with pytest.raises(StateInUse, match=f"pid {os.getpid()}"):
            Engine(params(training__enabled=False, state_path=str(tmp_path / "a.ckpt")))
        # a state of its own in the same folder: two nodes of one robot may share it
        Engine(params(training__enabled=False, state_path=str(tmp_path / "b.ckpt"))).stop(final_save=False)
    finally:
        first.stop(final_save=False)
    Engine(params(training__enabled=False, state_path=str(tmp_path / "a.ckpt"))).stop(final_save=False)  # free now
