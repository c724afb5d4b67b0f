"""The verification stage in the engine: synthetic revisits with depth and K -> verified candidates whose
body-frame pose matches the ground truth; monocular without depth; bad input counted; features saved."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.geometry import quat_normalize, relative_pose
from airloop_core.images import DepthImage
from airloop_core.verification import DEPTH_FALLBACK_REASONS
from airloop_ros.pipeline.verifier import scale_intrinsics
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.testing import TINY, wait_for, wait_settled
from bags_tools.synth import world
from bags_tools.synth.mounting import MOUNT

FRAMES = 110


@pytest.fixture(scope="module")
def city():
    """A synthetic route through the city with revisits (frames 64+ pass earlier places)."""
    return list(world.generate(7, ["city"], FRAMES))


def params(**kw):
    p = dict(TINY)
    p.update({"model.input_height": 120, "model.input_width": 160, "retrieval.min_similarity": -1.0,
              "retrieval.exclude_recent_s": 3.0, "verification.enabled": True, "training.enabled": False,
              "depth.wait_s": 5.0, "verification.body_T_camera": MOUNT.body_T_camera_pose7})  # the world's camera
    p.update({k.replace("__", "."): v for k, v in kw.items()})
    return p


@pytest.fixture
def make(engines):
    return lambda **kw: engines(params(**kw))


def ns(rec) -> int:
    return int(round(rec.stamp * 1e9))


def feed(eng, recs, depth=True, depth_of=None):
    for r in recs:
        eng.submit_pose(ns(r), r.pose)
        if depth:
            d = r.depth if depth_of is None else depth_of(r)
            eng.submit_depth(ns(r), DepthImage(d, np.isfinite(d) & (d > 0)))
        eng.submit_image(ns(r), "camera", r.image)
        wait_settled(eng, what="worker processed the frame")
        # one keyframe at a time through verification too: nothing dropped, results deterministic
        wait_for(lambda: eng.verifier.pending() == 0, 60, "verification finished")


def pose_error(c, by_stamp):
    gt = relative_pose(by_stamp[c.match_stamp_ns].pose, by_stamp[c.query_stamp_ns].pose)
    dt = np.linalg.norm(c.relative_pose[:3] - gt[:3])
    dq = abs(float(np.dot(quat_normalize(c.relative_pose[3:]), quat_normalize(gt[3:]))))
    return dt, np.degrees(2 * np.arccos(min(1.0, dq)))


def test_scale_intrinsics_keeps_pixel_centres():
    K = np.array([[80.0, 0, 79.5], [0, 80.0, 59.5], [0, 0, 1]])
    half = scale_intrinsics(K, (120, 160), (60, 80))
    np.testing.assert_allclose(half, [[40, 0, 39.5], [0, 40, 29.5], [0, 0, 1]])
    np.testing.assert_allclose(scale_intrinsics(half, (60, 80), (120, 160)), K)


def test_rgbd_revisits_are_verified_with_the_ground_truth_body_pose(make, city):
    eng = make()
    got = []
    eng.on_candidate = got.append
    assert eng.set_camera_info(city[0].K, 160, 120)
    eng.start()
    feed(eng, city)
    c = eng.stats.counts()
    assert c["verifications"] >= c["verifications_accepted"] > 0
    # verification.required: only verified; within one environment no depth fallback (cross_environment)
    assert got and all(x.verified and x.mode == "rgbd" for x in got)
    by_stamp = {ns(r): r for r in city}
    for x in got:
        dt, dr = pose_error(x, by_stamp)
        assert dt < 0.5 and dr < 5.0, (x.query_id, x.match_id, dt, dr)
        cov = x.covariance
        assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert sum(v for k, v in c.items() if k.startswith("verification_rejected.")) == \
        c["verifications"] - c["verifications_accepted"]
    s = eng.status()
    assert 0 < s["verification_time_median_s"] <= s["verification_time_p99_s"]
    with eng._db_lock:
        assert all(eng.db.features(k) is not None and eng.db.features(k).has_depth for k in eng.db.ids())


def test_verification_stops_once_the_published_matches_are_decided(make, city):
    """top_k 3, max_candidates 1: after the best match that verifies, the others are not fitted
    (counted verifications_not_needed); what is published is that first verified match."""
    eng = make(verification__top_k=3, retrieval__max_candidates=1)
    got = []
    eng.on_candidate = got.append
    assert eng.set_camera_info(city[0].K, 160, 120)
    stage = eng.verifier
    per_keyframe: dict[int, list] = {}
    current = {}
    process, verify = stage.process, stage._verify

    def process_logged(result, depth=None):
        current["kf"] = result.keyframe_id
        current["ids"] = [int(m.id) for m, _ in result.matches]
        per_keyframe[result.keyframe_id] = []
        return process(result, depth)

    def verify_logged(query, match, K, depth_policy=True, **kw):
        res = verify(query, match, K, depth_policy, **kw)
        per_keyframe[current["kf"]].append(res)
        return res

    stage.process, stage._verify = process_logged, verify_logged
    eng.start()
    feed(eng, city)
    c = eng.stats.counts()
    assert c.get("verifications_not_needed", 0) > 0
    assert c["verifications"] == sum(len(v) for v in per_keyframe.values())
    for kf, results in per_keyframe.items():
        accepted = [i for i, r in enumerate(results) if r is not None and r.accepted]
        assert not accepted or accepted == [len(results) - 1], (kf, [r.accepted for r in results])
    published = {x.query_id for x in got}
    assert published == {kf for kf, rs in per_keyframe.items() if rs and rs[-1] is not None and rs[-1].accepted}


def test_under_load_only_the_best_match_is_verified(make, city):
    """verification.shed_queue: with that many keyframes waiting, one fit per keyframe (the best
    match), the rest counted verifications_shed; keyframes are not dropped."""
    eng = make(verification__top_k=3, verification__shed_queue=4)
    stage = eng.verifier
    stage._waiting = lambda: 4  # as if four keyframes queued behind each one
    fits = []
    verify = stage._verify
    stage._verify = lambda *a, **kw: fits.append(1) or verify(*a, **kw)
    processed = []
    process = stage.process
    stage.process = lambda result, depth=None: processed.append(len(result.matches)) or process(result, depth)
    assert eng.set_camera_info(city[0].K, 160, 120)
    eng.start()
    feed(eng, city)
    c = eng.stats.counts()
    with_matches = [n for n in processed if n]
    assert len(fits) == c["verifications"] == len(with_matches)  # one fit per keyframe with matches
    # after the one fit: shed, or not needed when that fit was accepted (the candidate is decided)
    assert c["verifications_shed"] > 0
    assert c["verifications_shed"] + c.get("verifications_not_needed", 0) == sum(min(n, 3) - 1 for n in with_matches)
    assert "verification_queue_full" not in {k.split(".", 1)[-1] for k in c}


def test_bad_input_is_counted_and_verification_goes_on(make, city):
    eng = make(verification__required=False)
    got = []
    eng.on_candidate = got.append
    assert not eng.set_camera_info(np.zeros((3, 3)), 160, 120)  # zero focal length
    assert not eng.set_camera_info(city[0].K, 0, 0)
    assert eng.status()["drops"]["camera_info_invalid"] == 2
    nan = np.full((120, 160), np.nan, np.float32)
    assert not eng.submit_depth(ns(city[0]), DepthImage(nan, np.zeros((120, 160), bool)))
    assert eng.status()["drops"]["depth_no_valid_pixels"] == 1
    eng.start()

    def holes(r):  # zero, negative and NaN depth: invalid pixels, their keypoints have no depth
        z = r.depth.copy()
        z[:, :40] = 0.0
        z[:, 40:60] = -1.0
        z[:20] = np.nan
        return z
    # before a valid CameraInfo: keyframes get features, matches go out unverified, skips counted
    feed(eng, city[:64], depth_of=holes)
    c = eng.stats.counts()
    assert c.get("verification_skipped.no_camera_info", 0) > 0 and "verifications" not in c
    assert got and not any(x.verified for x in got)
    assert eng.set_camera_info(city[0].K, 160, 120)
    feed(eng, city[64:84], depth_of=holes)
    assert eng.stats.counts().get("verification_mode.rgbd", 0) > 0
    assert any(x.verified and x.mode == "rgbd" for x in got)
    # depth of another size than the camera's: dropped with its reason, the keyframe without depth
    feed(eng, city[84:100], depth_of=lambda r: r.depth[::2, ::2].copy())
    assert eng.status()["drops"]["depth_size_mismatch"] == 16
    with eng._db_lock:
        assert not eng.db.features(eng.db.ids()[-1]).has_depth
    assert all(eng.alive().values()) and "verification_error" not in eng.status()["drops"]


def test_features_are_saved_with_the_state_and_old_states_load(make, city, tmp_path):
    eng = make(state_path=str(tmp_path / "state.ckpt"))
    eng.set_camera_info(city[0].K, 160, 120)
    eng.start()
    feed(eng, city[:30])
    eng.save_state()
    db, _ = KeyframeDatabase.load(str(tmp_path / "state.ckpt"))
    with eng._db_lock:
        ids = eng.db.ids()
        assert db.ids() == ids
        for k in ids:
            a, b = eng.db.features(k), db.features(k)
            for name in ("keypoints", "descriptors", "depth", "colours", "white"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            assert a.image_size == b.image_size and a.kind == b.kind
        arrays = eng.db.state_arrays()
    # an older state (format 2: thumbnails inside, no features): loads, its keyframes without features
    thumbs = [eng.db.store.read(int(o), int(k), 1) for k, o in zip(arrays["ids"], arrays["thumb_offsets"])]
    old = {k: v for k, v in arrays.items() if not k.startswith("feat_")
           and k not in ("thumb_offsets", "store_id", "store_length", "thumb_bytes")}
    old.update(format=np.array(2), thumb_lengths=np.array([len(t) for t in thumbs], np.int64),
               thumb_data=np.frombuffer(b"".join(thumbs), np.uint8))
    back, _ = KeyframeDatabase.from_arrays(old)
    assert back.ids() == ids and all(back.features(k) is None for k in ids)
    broken = dict(arrays, feat_offsets=arrays["feat_offsets"][:-1])
    with pytest.raises(ValueError, match="feat_offsets"):
        KeyframeDatabase.from_arrays(broken)




@pytest.fixture(scope="module")
def winter_revisits(condition_pairs):
    """(summer frame, winter frame) pairs of the same place (<= 1.5 m, 20 deg), rendered at 120x160."""
    summer, winter, revisits, _ = condition_pairs(5, "meadow_summer", "meadow_winter", 240)
    pairs = [(summer.render(m), winter.render(q)) for m, q in revisits]
    return summer.K, pairs[:8]


def _verify_pairs(eng, K, pairs, query_env="meadow_winter"):
    stage, ext = eng.verifier, eng.verifier.extractor
    return [stage._verify(ext.extract(*q), ext.extract(*m), K, stage._depth_policy(query_env, "meadow_summer"))
            for m, q in pairs]


def test_across_seasons_the_depth_fallback_verifies_and_is_shed_under_load(make, winter_revisits):
    K, pairs = winter_revisits
    assert len(pairs) == 8
    # an idle stage: the features find nothing across the season, the depth registration does
    idle = make()
    res = _verify_pairs(idle, K, pairs)
    depth = [r for r in res if r.accepted and r.mode == "depth"]
    assert len(depth) >= 4, [r.reason for r in res]
    c = idle.stats.counts()
    assert c["verification_accepted_mode.depth"] == len(depth)
    assert "verification_depth_shed" not in c
    # a stage with keyframes waiting (depth_max_queue 0: always "loaded") sheds the registration, counted
    loaded = make(verification__depth_max_queue=0)
    res = _verify_pairs(loaded, K, pairs)
    assert not any(r.mode == "depth" for r in res)
    undecided = sum(not r.accepted and r.reason in DEPTH_FALLBACK_REASONS for r in res)
    assert loaded.stats.counts()["verification_depth_shed"] == undecided >= len(depth)
    # ... except for a keyframe's first match, which keeps it under load: the one most likely to pay
    stage, ext = loaded.verifier, loaded.verifier.extractor
    firsts = [stage._verify(ext.extract(*q), ext.extract(*m), K, stage._depth_policy("meadow_winter", "meadow_summer"),
                            first=True) for m, q in pairs]
    assert sum(r.accepted and r.mode == "depth" for r in firsts) == len(depth)
    assert loaded.stats.counts()["verification_depth_shed"] == undecided  # none more shed
    # with the fallback off, or (cross_environment) within one environment, there is nothing to shed
    for eng, env in ((make(verification__depth_fallback="never"), "meadow_winter"), (idle, "meadow_summer")):
        before = eng.stats.counts().get("verification_mode.depth", 0)
        res = _verify_pairs(eng, K, pairs, query_env=env)
        assert not any(r.mode == "depth" for r in res)
        assert eng.stats.counts().get("verification_mode.depth", 0) == before
        assert "verification_depth_shed" not in eng.stats.counts()
    # "always" lets geometry decide within one environment too
    res = _verify_pairs(make(verification__depth_fallback="always"), K, pairs, query_env="meadow_summer")
    assert sum(r.accepted and r.mode == "depth" for r in res) == len(depth)


@pytest.mark.parametrize("loaded", [False, True])
def test_other_robots_matches_are_verified_after_the_own_and_shed_under_load(make, city, loaded):
    """A fleet: another robot's keyframes of the same route are in the store. Unloaded, they are
    verified (after the keyframe's own matches); with verification.shed_queue keyframes waiting,
    none is (verifications_inter_robot_shed) while the own keyframes still get their fit."""
    from airloop_ros.fleet.wire import SharedKeyframe

    eng = make(verification__top_k=3, verification__shed_queue=4, fleet__enabled=True, fleet__robot_id="robot1",
               fleet__top_k=2)
    stage = eng.verifier
    if loaded:
        stage._waiting = lambda: 4
    assert eng.set_camera_info(city[0].K, 160, 120)
    K = scale_intrinsics(stage._camera[0], stage._camera[1], city[0].image.shape[:2])
    rng = np.random.default_rng(0)
    for i, rec in enumerate(city[:60:3]):   # robot2 drove the first part of the route
        f = stage.extractor.extract(rec.image, rec.depth)
        d = rng.normal(size=eng.fleet.dim).astype(np.float32)
        eng.fleet.add(SharedKeyframe("robot2", 3, i, ns(rec), "camera", eng.environment, eng.fleet.family, 0,
                                     d / np.linalg.norm(d), f, K))
    eng.start()
    feed(eng, city[60:])
    c = eng.stats.counts()
    assert c["verifications"] > 0   # the own keyframes are verified either way
    if loaded:
        assert c["verifications_inter_robot_shed"] > 0 and "verifications_inter_robot" not in c
    else:
        assert c["verifications_inter_robot"] > 0 and "verifications_inter_robot_shed" not in c
