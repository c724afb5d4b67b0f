"""The fleet store in-process: the wire format through real CDR serialisation, each bad keyframe refused
with its counted reason, replays / restarts told apart, per-robot bounds, and the query across robots."""

from __future__ import annotations

import array
import dataclasses

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

from airloop_msgs.msg import SharedKeyframe as Msg  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from airloop_core.verification import FeatureConfig, FeatureExtractor  # noqa: E402
from airloop_ros.fleet.auth import sign  # noqa: E402
from airloop_ros.fleet.sharing import FleetStore  # noqa: E402
from airloop_ros.fleet.wire import (  # noqa: E402
    FleetRejected,
    SharedKeyframe,
    decode,
    encode,
    robot_id_from_namespace,  # noqa: E402
)
from airloop_ros.ros.stats import Stats  # noqa: E402
from bags_tools.synth import world  # noqa: E402

DIM = 16
FAMILY = "tiny-d16-60x80-0123456789abcdef"


@pytest.fixture(scope="module")
def feats():
    rec = next(iter(world.generate(3, ["meadow_summer"], 2)))
    f = FeatureExtractor(FeatureConfig(kind="orb", n_features=300, detect_width=320)).extract(rec.image, rec.depth)
    assert len(f) > 50 and f.depth is not None and f.colours is not None
    return f, rec.K


def unit(seed, dim=DIM):
    v = np.random.default_rng(seed).normal(size=dim).astype(np.float32)
    return v / np.linalg.norm(v)


def shared(robot="robot2", kid=0, session=7, desc=None, env="meadow", features=None, K=None, family=FAMILY):
    return SharedKeyframe(robot, session, kid, 1_700_000_000_000_000_000 + kid * 10**8, "camera", env, family, 3,
                          unit(kid) if desc is None else desc, features, K)


def wire(kf) -> Msg:
    """Encoded and sent through CDR as DDS would carry it."""
    return deserialize_message(serialize_message(encode(kf, Msg())), Msg)


def store(**kw):
    base = dict(dim=DIM, family=FAMILY, stats=Stats(), session=1, top_k=2)
    base.update(kw)
    return FleetStore("robot1", **base)


def test_robot_id_from_the_namespace():
    assert robot_id_from_namespace("/robot1") == "robot1"
    assert robot_id_from_namespace("/fleet/a") == "fleet/a"
    assert robot_id_from_namespace("/") == ""
    with pytest.raises(ValueError, match="fleet.robot_id"):
        FleetStore("", DIM, FAMILY)


def test_wire_round_trip_keeps_descriptor_features_depth_and_camera(feats):
    f, K = feats
    kf = shared(features=f, K=K)
    got = decode(wire(kf))
    assert (got.robot_id, got.session, got.keyframe_id, got.stamp_ns, got.environment, got.model_version) == \
        ("robot2", 7, 0, kf.stamp_ns, "meadow", 3)
    assert abs(np.linalg.norm(got.descriptor) - 1) < 1e-6
    assert np.abs(got.descriptor - kf.descriptor).max() < 1e-3  # half floats
    g = got.features
    np.testing.assert_array_equal(g.keypoints, f.keypoints)
    np.testing.assert_array_equal(g.descriptors, f.descriptors)
    np.testing.assert_array_equal(g.colours, f.colours)
    np.testing.assert_array_equal(np.isnan(g.depth), np.isnan(f.depth))
    ok = ~np.isnan(f.depth)
    np.testing.assert_allclose(g.depth[ok], f.depth[ok], rtol=1e-3)  # half floats: 11-bit mantissa
    np.testing.assert_allclose(got.K, K)
    assert g.image_size == f.image_size
    # descriptor only: no features, nothing to verify against
    bare = decode(wire(shared()))
    assert bare.features is None and bare.K is None


def _reason(s: FleetStore, msg) -> str | None:
    before = dict(s.stats.drops())
    s.receive(msg)
    new = {k: n - before.get(k, 0) for k, n in s.stats.drops().items() if n != before.get(k, 0)}
    assert len(new) <= 1, new
    return next(iter(new), None)


def test_each_bad_keyframe_is_refused_with_its_counted_reason(feats):
    f, K = feats
    s = store()
    good = wire(shared(kid=5, features=f, K=K))

    def bad(**fields):
        m = wire(shared(kid=5, features=f, K=K))
        for k, v in fields.items():
            setattr(m, k, v)
        return m

    nan = np.full(DIM, np.nan, "<f2").tobytes()
    cases = {
        "fleet_robot_id_empty": bad(robot_id=""),
        "fleet_robot_id_too_long": bad(robot_id="r" * 1_000_000),
        "fleet_model_family_mismatch": bad(model_family="efficientnet_lite0-d16-60x80-ffff"),
        "fleet_descriptor_dim_mismatch": wire(shared(kid=5, desc=unit(1, DIM * 2))),
        "fleet_descriptor_malformed": bad(descriptor_fp16=nan[:-2]),
        "fleet_descriptor_not_finite": bad(descriptor_fp16=nan),
        "fleet_descriptor_zero": bad(descriptor_fp16=bytes(2 * DIM)),
        "fleet_environment_invalid": bad(environment="e" * 1000),
        "fleet_features_malformed": bad(keypoints=array.array("f", [1.0, 2.0, 3.0])),
        "fleet_camera_invalid": bad(k=[0.0] * 9),
    }
    # local descriptors one feature short, depth of another length, inf depth, a keypoint outside the image
    short = bad(local_descriptors=bytes(good.local_descriptors)[:-32])
    depth = bad(depth_fp16=bytes(good.depth_fp16)[:-2])
    inf = bytearray(good.depth_fp16)
    inf[0:2] = np.array([np.inf], "<f2").tobytes()
    kp = array.array("f", good.keypoints)
    kp[0] = 1e6
    for m in (short, depth, bad(depth_fp16=bytes(inf)), bad(keypoints=kp), bad(feature_kind="akaze")):
        assert _reason(s, m) == "fleet_features_malformed"
    for reason, m in cases.items():
        assert _reason(s, m) == reason, reason
    assert s.view()["fleet_robots"] == {}  # nothing refused was stored
    # the genuine one is stored; sent again it is a duplicate, an older one a replay
    assert _reason(s, good) is None and s.view()["fleet_robots"] == {"robot2": 1}
    assert _reason(s, wire(shared(kid=5, features=f, K=K))) == "fleet_duplicate"
    assert _reason(s, wire(shared(kid=4))) == "fleet_replayed"
    assert s.view()["fleet_robots"] == {"robot2": 1}
    # our own keyframes echoed back are ignored, not refused; our id from another session is a conflict
    assert _reason(s, wire(shared(robot="robot1", session=1))) is None
    assert s.stats.counts()["fleet_own_ignored"] == 1
    assert _reason(s, wire(shared(robot="robot1", session=99))) == "fleet_robot_id_conflict"
    assert set(s.stats.drops()) <= set(FleetRejected.REASONS)


def test_a_restarted_robot_replaces_its_keyframes_and_its_old_session_is_a_replay():
    s = store()
    for k in range(3):
        assert s.add(shared(kid=k, session=7))
    assert s.add(shared(kid=0, session=8))  # ids begin again: a restart, not a replay
    assert s.view()["fleet_robots"] == {"robot2": 1}
    c = s.stats.counts()
    assert c["fleet_robot_restarts"] == 1 and c["fleet_evicted"] == 3
    with pytest.raises(FleetRejected) as e:
        s.add(shared(kid=9, session=7))
    assert e.value.reason == "fleet_replayed"


def test_stores_are_bounded_per_robot_and_in_robots():
    s = store(max_per_robot=3, max_robots=2, top_k=1)
    for k in range(5):
        s.add(shared(kid=k))
    assert s.view()["fleet_robots"] == {"robot2": 3} and s.stats.counts()["fleet_evicted"] == 2
    # the evicted keyframes are gone from retrieval, the kept ones found exactly
    assert s.query(unit(0), "meadow")[0][1].keyframe_id != 0
    assert s.query(unit(4), "meadow")[0][0].id == 4
    s.add(shared(robot="robot3", kid=0))
    with pytest.raises(FleetRejected) as e:
        s.add(shared(robot="robot4", kid=0))
    assert e.value.reason == "fleet_too_many_robots"


def test_query_returns_the_best_across_robots_within_the_environment():
    s = store(top_k=2, min_similarity=0.5)
    q = unit(100)
    near = q + 0.05 * unit(101)
    s.add(shared(robot="robot2", kid=0, desc=near / np.linalg.norm(near)))
    s.add(shared(robot="robot3", kid=0, desc=q.copy()))
    s.add(shared(robot="robot3", kid=1, desc=unit(102)))  # unrelated: below min_similarity
    s.add(shared(robot="robot2", kid=1, desc=q.copy(), env="city"))  # same look, another environment
    got = s.query(q, "meadow")
    assert [(kf.robot_id, m.id) for m, kf in got] == [("robot3", 0), ("robot2", 0)]
    assert got[0][0].similarity > got[1][0].similarity > 0.5
    assert [(kf.robot_id, m.id) for m, kf in s.query(q, "city")] == [("robot2", 1)]
    across = store(top_k=3, within_environment=False)
    for kf in (shared(kid=0, desc=q.copy()), shared(kid=1, desc=q.copy(), env="city")):
        across.add(kf)
    assert len(across.query(q, "meadow")) == 2


def test_own_keyframes_are_shared_once_their_features_exist(feats):
    f, K = feats
    s = store(pending_size=1)
    out = []
    s.on_share = out.append
    s.own_keyframe(0, 10**18, "camera", "meadow", unit(0), 4)
    assert out == []  # waits for the verification thread
    s.own_features(0, f, K)
    assert len(out) == 1 and out[0].features is f and out[0].robot_id == "robot1" and out[0].session == 1
    # keyframes whose verification never comes go out without features once the wait list is full
    for k in range(1, 12):
        s.own_keyframe(k, 10**18 + k, "camera", "meadow", unit(k), 4)
    assert len(out) == 3 and all(kf.features is None for kf in out[1:])
    assert s.stats.counts()["fleet_shared_without_features"] == 2
    descriptor_only = store(share_features=False)
    descriptor_only.on_share = out.append
    descriptor_only.own_keyframe(0, 10**18, "camera", "meadow", unit(0), 4)
    assert len(out) == 4 and out[-1].features is None and out[-1].descriptor.shape == (DIM,)


# --------------------------------------------------------------------------- trust (fleet key, bytes, clock)
KEY = b"k" * 16 + b"fleet-test-key"


def signed(s: FleetStore, kf: SharedKeyframe) -> Msg:
    """``kf`` as the sending store publishes it: sequenced, encoded, signed, through CDR."""
    got = []
    s.on_share = got.append
    s._share(kf)
    return deserialize_message(serialize_message(s.to_message(got[-1], Msg())), Msg)


def test_the_key_file_must_be_the_owners_alone_and_long_enough(tmp_path):
    from airloop_ros.fleet.auth import read_key

    key = tmp_path / "fleet.key"
    key.write_bytes(KEY + b"\n")
    key.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others.*chmod 600"):
        read_key(str(key))
    key.chmod(0o600)
    assert read_key(str(key)) == KEY
    short = tmp_path / "short.key"
    short.write_bytes(b"abc")
    short.chmod(0o600)
    with pytest.raises(ValueError, match="holds 3 bytes"):
        read_key(str(short))
    with pytest.raises(ValueError, match="No such file"):
        read_key(str(tmp_path / "none.key"))
    with pytest.raises(ValueError, match="not a regular file"):
        read_key(str(tmp_path))


def test_with_a_key_forged_messages_touch_nothing_and_the_honest_peer_is_heard(feats):
    """A peer without the key: unsigned, wrongly signed, tampered after signing, a spoofed new session of
    an honest robot, a keyframe id of 2^64-1: all refused before the store changes; the honest robot's
    keyframes before, between and after them all stored."""
    f, K = feats
    rx = store(key=KEY)
    honest = store(key=KEY, session=7)
    honest.robot_id = "robot2"
    attacker = store(key=b"x" * 32, session=666)
    attacker.robot_id = "robot2"
    assert _reason(rx, signed(honest, shared(kid=0, session=7, features=f, K=K))) is None
    far = signed(attacker, shared(kid=1, session=7))
    far.keyframe_id = 2**64 - 1                                      # would lock robot2 out as replays
    sign(b"x" * 32, far)
    forged = [wire(shared(kid=1, session=7)),                        # unsigned
              signed(attacker, shared(kid=1, session=666)),         # another key: a new "session" of robot2
              far]
    tampered = signed(honest, shared(kid=1, session=7))
    tampered.keyframe_id = 2**64 - 1
    forged.append(tampered)
    for m in forged:
        assert _reason(rx, m) == "fleet_signature_invalid"
    assert rx.view()["fleet_robots"] == {"robot2": 1} and "fleet_robot_restarts" not in rx.stats.counts()
    for k in range(2, 12):
        assert _reason(rx, signed(honest, shared(kid=k, session=7))) is None
    assert rx.view()["fleet_robots"] == {"robot2": 11}
    # a genuine message sent again is a replay by its sequence (and its id), one from the future is refused
    old = signed(honest, shared(kid=12, session=7))
    assert _reason(rx, old) is None and _reason(rx, old) == "fleet_duplicate"
    again = signed(honest, shared(kid=13, session=7))
    again_seq = again.sequence
    assert _reason(rx, again) is None
    replay = signed(honest, shared(kid=14, session=7))
    replay.sequence = again_seq   # reordered: re-signed would need the key; here the signature breaks
    assert _reason(rx, replay) == "fleet_signature_invalid"


def test_a_sequence_not_above_the_last_is_a_replay_even_with_a_newer_keyframe_id():
    rx = store(key=KEY)
    a = store(key=KEY, session=7)
    a.robot_id = "robot2"
    first, second = signed(a, shared(kid=0, session=7)), signed(a, shared(kid=1, session=7))
    assert _reason(rx, second) is None
    first_newer_id = signed(a, shared(kid=5, session=7))
    first_newer_id.sequence = first.sequence
    sign(KEY, first_newer_id)   # a key holder re-sending an old sequence with a new id
    assert _reason(rx, first_newer_id) == "fleet_replayed"


def test_allow_list_and_stamps_ahead_of_the_clock():
    rx = store(allowed_robots=("robot2",), max_stamp_ahead_s=60.0)
    now = shared(kid=0).stamp_ns
    assert rx.receive(wire(shared(robot="robot3", kid=0)), now) is False
    assert rx.stats.drops() == {"fleet_robot_not_allowed": 1}
    year_2038 = dataclasses.replace(shared(kid=1), stamp_ns=(2**31 - 1) * 10**9)
    assert rx.receive(wire(year_2038), now) is False and rx.stats.drops()["fleet_stamp_ahead"] == 1
    assert rx.receive(wire(shared(kid=2)), now) is True   # 0.2 s ahead: within the margin
    assert rx.receive(wire(shared(kid=3)), 0) is True      # clock unknown (sim time before /clock): no check


def test_storage_is_bounded_in_bytes_per_robot_and_in_total(feats):
    f, K = feats
    one = shared(kid=0, features=f, K=K).nbytes
    s = store(max_per_robot=10**6, max_robots=100, max_bytes_per_robot=5 * one, max_bytes=12 * one)
    for k in range(20):
        assert s.add(shared(robot="robot2", kid=k, features=f, K=K))
    assert s.view()["fleet_robots"] == {"robot2": 5} and s.view()["fleet_bytes"] <= 5 * one
    for robot in ("robot3", "robot4"):
        for k in range(5):
            s.add(shared(robot=robot, kid=k, features=f, K=K))
    # 15 keyframes' worth against a total of 12: the fleet's oldest (robot2's) left first
    v = s.view()
    assert v["fleet_bytes"] <= 12 * one and v["fleet_robots"] == {"robot2": 2, "robot3": 5, "robot4": 5}
    assert s.query(shared(robot="robot2", kid=19).descriptor, "meadow")[0][1].keyframe_id == 19
    huge = store(max_bytes_per_robot=one // 2, max_bytes=one)
    with pytest.raises(FleetRejected) as e:
        huge.add(shared(kid=0, features=f, K=K))
    assert e.value.reason == "fleet_too_large"


def test_fuzz_forged_replayed_oversized_and_flooded_keyframes_with_a_key(feats):
    """Seeded random hostile traffic interleaved with one honest robot: every hostile message refused,
    every honest one stored, the bytes within bound."""
    f, K = feats
    rng = np.random.default_rng(5)
    one = shared(kid=0, features=f, K=K).nbytes
    rx = store(key=KEY, max_per_robot=10**6, max_robots=4, max_bytes_per_robot=50 * one, max_bytes=60 * one)
    honest = store(key=KEY, session=7)
    honest.robot_id = "robot2"
    sent, hostile, refused = [], 0, 0
    for k in range(200):
        m = signed(honest, shared(kid=k, session=7, features=f, K=K))
        sent.append(m)
        assert _reason(rx, m) is None
        for _ in range(int(rng.integers(1, 4))):
            kind = rng.integers(4)
            if kind == 0:     # replay of an earlier genuine message
                bad = sent[int(rng.integers(len(sent)))]
            elif kind == 1:   # forged under a random robot id and session
                bad = wire(shared(robot=f"robot{int(rng.integers(2, 40))}", kid=int(rng.integers(0, 2**63)),
                                  session=int(rng.integers(0, 2**63))))
            elif kind == 2:   # genuine but one byte flipped
                bad = signed(store(key=KEY, session=7), shared(kid=k + 1000, session=7))
                bad.descriptor_fp16 = bytes(b ^ (1 if i == 0 else 0) for i, b in enumerate(bad.descriptor_fp16))
            else:             # oversized: 20000 features, wrongly signed
                bad = wire(shared(kid=k + 10**6))
                bad.signature = rng.bytes(32)
            hostile += 1
            refused += _reason(rx, bad) is not None
    assert refused == hostile
    assert rx.stats.counts()["fleet_keyframes"] == 200 and rx.view()["fleet_bytes"] <= 60 * one
