"""Keyframe database: per-environment retrieval, per-keyframe versions, blobs in the store, save/load."""

from __future__ import annotations

import os

import numpy as np
import pytest

from airloop_core.verification import LocalFeatures
from airloop_ros.storage.database import KeyframeDatabase


def unit(v):
    v = np.asarray(v, dtype=np.float32)
    return v / np.linalg.norm(v)


def thumb(value):
    return np.full((12, 16, 3), value, np.uint8)


def thumb_jpeg(value):
    return KeyframeDatabase(1).make_thumbnail(thumb(value))[0]


def filled(within=True):
    db = KeyframeDatabase(dim=3, within_environment=within)
    db.add(0, 0, "a", np.array([0, 0, 0, 0, 0, 0, 1.0]), "cam", unit([1, 0, 0]), 5, thumb(10))
    db.add(1, 10_000_000_000, "a", None, "cam", unit([0, 1, 0]), 5, thumb(20))
    db.add(2, 20_000_000_000, "b", np.array([1, 0, 0, 0, 0, 0, 1.0]), "cam", unit([1, 0.1, 0]), 6, thumb(30))
    return db


def test_query_respects_environment_and_exclusion():
    db = filled(within=True)
    q = unit([1, 0.05, 0])
    m = db.query(q, "a", 100.0, k=2, min_similarity=0.5, exclude_recent_s=0, exclude_recent_n=0)
    assert [x.id for x in m] == [0]  # keyframe 2 is in env b; keyframe 1 below 0.5
    assert db.query(q, "c", 100.0, 1, 0.0, 0, 0) == []
    # exclusion: keyframe 0 at t=0 is within 150 s of now
    assert db.query(q, "a", 100.0, 1, 0.0, exclude_recent_s=150, exclude_recent_n=0) == []
    glob = filled(within=False)
    m = glob.query(q, "a", 100.0, k=2, min_similarity=0.5, exclude_recent_s=0, exclude_recent_n=0)
    assert sorted(x.id for x in m) == [0, 2]
    # the most recent keyframe (2) excluded by count
    m = glob.query(q, "a", 100.0, k=3, min_similarity=0.5, exclude_recent_s=0, exclude_recent_n=1)
    assert [x.id for x in m] == [0]


def test_duplicate_id_refused_and_records():
    db = filled()
    with pytest.raises(ValueError, match="already"):
        db.add(1, 30_000_000_000, "a", None, "cam", unit([0, 0, 1]), 7, None)
    assert len(db) == 3 and 2 in db and 9 not in db
    r = db.record(1)
    assert r.stamp == 10.0 and r.stamp_ns == 10_000_000_000
    r = db.record(0)
    assert r.stamp == 0.0 and r.env == "a" and r.version == 5 and r.frame_id == "cam"
    assert db.record(1).pose is None
    with pytest.raises(KeyError, match="keyframe 9"):
        db.record(9)


def test_update_descriptors_moves_single_keyframes_and_their_versions():
    db = filled()
    assert db.layout() == {"a": [0, 1], "b": [2]}
    th = db.thumbnails([0, 1])
    assert th.shape == (2, 12, 16, 3) and abs(int(th[1].mean()) - 20) <= 2
    assert db.version == 5 and sorted(db.versions().tolist()) == [5, 5, 6]
    assert db.stalest(10, below=9) == [0, 1, 2] and db.stalest(1, below=9) == [0] and db.stalest(5, below=6) == [0, 1]
    # a new model turns keyframe 1 towards (1, 0, 0); keyframe 0 keeps its old descriptor
    assert db.update_descriptors([1], unit([1, 0, 0])[None], 9) == 1
    m = db.query(unit([1, 0, 0]), "a", 100.0, 2, 0.0, 0, 0)
    assert {x.id for x in m} == {0, 1} and db.record(1).version == 9 and db.record(0).version == 5
    assert db.versions().tolist() == [5, 9, 6] and db.version == 5
    assert db.lag(9) == {"behind": 2, "max_age": 4, "mean_age": (4 + 3) / 3}
    assert db.stalest(10, below=9) == [0, 2]  # oldest version first; keyframe 1 is at 9 already
    # already at that version (or newer), or gone: skipped
    assert db.update_descriptors([1, 99], np.stack([unit([0, 1, 0])] * 2), 9) == 0
    with pytest.raises(ValueError, match="shape"):
        db.update_descriptors([0, 2], unit([1, 0, 0])[None], 10)
    assert db.update_descriptors([0, 2], np.stack([unit([0, 1, 0]), unit([0, 0, 1])]), 9) == 2
    assert db.version == 9 and db.lag(9)["behind"] == 0
    assert db.query(unit([0, 1, 0]), "a", 100.0, 1, 0.0, 0, 0)[0].id == 0


def format2_arrays(db):
    """A state's database arrays as format 2 wrote them (blobs inside): what older files hold."""
    a = db.state_arrays()
    ids = [int(k) for k in a["ids"]]
    thumbs = [db.store.read(int(o), k, 1) if o >= 0 else b"" for k, o in zip(ids, a["thumb_offsets"])]
    for k in ("thumb_offsets", "feat_offsets", "store_id", "store_length", "thumb_bytes", "feat_bytes"):
        del a[k]
    a["format"] = np.array(2)
    a["thumb_lengths"] = np.array([len(t) for t in thumbs], np.int64)
    a["thumb_data"] = np.frombuffer(b"".join(thumbs), np.uint8)
    return a


def orb(n, seed):
    rng = np.random.default_rng(seed)
    return LocalFeatures("orb", rng.random((n, 2), np.float32) * 50, rng.integers(0, 256, (n, 32), np.uint8),
                         (120, 160), depth=rng.random(n, np.float32),
                         colours=rng.integers(0, 256, (n, 3), np.uint8), white=np.ones(3, np.float32))


def same_features(a, b):
    for name in ("keypoints", "descriptors", "depth", "colours", "white"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.kind == b.kind and a.image_size == b.image_size


def test_save_load_roundtrip(tmp_path):
    db = filled()
    db.set_features(2, orb(40, 1))
    db.update_descriptors([1], unit([0, 1, 1])[None], 8)  # per-keyframe versions: 5, 8, 6
    path = tmp_path / "kf.npz"
    db.save(path, extra={"next_keyframe_id": 3, "environment": "b"})
    arrays = dict(np.load(path))
    assert not {"thumb_data", "feat_keypoints"} & set(arrays)  # blobs are in the store, not the state
    assert (tmp_path / f"kf.npz.{arrays['store_id']}.kfstore").exists()
    back, extra = KeyframeDatabase.load(path)
    assert extra == {"next_keyframe_id": 3, "environment": "b"}
    assert len(back) == 3 and back.version == 5 and back.layout() == db.layout()
    assert back.versions().tolist() == [5, 8, 6] and back.lag(8) == db.lag(8)
    assert back.record(1).pose is None
    np.testing.assert_allclose(back.record(2).pose, [1, 0, 0, 0, 0, 0, 1])
    assert back.record(2).version == 6 and back.record(2).stamp_ns == 20_000_000_000
    assert back.can_reembed() and back.thumbnail_bytes() == db.thumbnail_bytes() > 0
    np.testing.assert_array_equal(back.thumbnails([0, 2]), db.thumbnails([0, 2]))
    same_features(back.features(2), db.features(2))
    assert back.features(0) is None
    q = unit([1, 0.05, 0])
    assert back.query(q, "a", 100.0, 1, 0.0, 0, 0)[0].id == 0
    # loaded into a global layout: ids in time order
    glob, _ = KeyframeDatabase.load(path, within_environment=False)
    assert glob.layout() == {"": [0, 1, 2]}


def test_a_crash_mid_save_leaves_the_previous_state_and_the_next_save_cleans_up(tmp_path):
    path = tmp_path / "kf.npz"
    db = filled()
    db.save(path)
    first = dict(np.load(path))
    store_file = tmp_path / f"kf.npz.{first['store_id']}.kfstore"
    db.add(3, 30 * 10**9, "a", None, "cam", unit([0, 0, 1]), 7, thumb(40))
    db.set_features(3, orb(10, 2))
    # the next save died after making the store durable, before the state file was renamed in;
    # a copy to a new store died half-written (its temporary is left)
    arrays = db.state_arrays()
    db.persist_store(path, int(arrays["store_length"]))
    (tmp_path / f".kf.npz.{'b' * 16}.kfstore.zz9_zz9_.tmp").write_bytes(b"half")
    assert store_file.stat().st_size > int(first["store_length"])
    # a fresh process: the previous state loads whole; writing cuts the store back to what it committed
    db.close_store()
    back, _ = KeyframeDatabase.load(path)
    assert back.ids() == [0, 1, 2] and back.features(2) is None
    np.testing.assert_array_equal(back.thumbnails([1]), filled().thumbnails([1]))
    back.add(3, 30 * 10**9, "a", None, "cam", unit([0, 0, 1]), 7, thumb(40))
    assert store_file.stat().st_size == int(first["store_length"]) + 24 + len(thumb_jpeg(40))
    back.save(path)
    assert sorted(os.listdir(tmp_path)) == ["kf.npz", store_file.name]  # no temporaries, one store
    again, _ = KeyframeDatabase.load(path)
    assert again.ids() == [0, 1, 2, 3]


def test_older_states_with_blobs_inside_still_load(tmp_path):
    db = filled()
    db.set_features(1, orb(25, 3))
    old = format2_arrays(db)
    feats = db.features(1)
    old |= {  # format 2's feature arrays: keyframe 1 has 25 features, the others none
        "feat_kind": np.array("orb"), "feat_counts": np.array([-1, 25, -1]),
        "feat_image_size": np.array([(0, 0), (120, 160), (0, 0)]), "feat_has_depth": np.array([False, True, False]),
        "feat_has_colour": np.array([False, True, False]), "feat_white": np.stack([np.zeros(3), feats.white,
                                                                                    np.zeros(3)]).astype(np.float32),
        "feat_keypoints": feats.keypoints, "feat_descriptors": feats.descriptors, "feat_depth": feats.depth,
        "feat_colours": feats.colours}
    np.savez(tmp_path / "old.npz", **old)
    back, _ = KeyframeDatabase.load(tmp_path / "old.npz")
    assert back.ids() == [0, 1, 2] and back.versions().tolist() == [5, 5, 6] and back.can_reembed()
    np.testing.assert_array_equal(back.thumbnails([0, 1, 2]), db.thumbnails([0, 1, 2]))
    same_features(back.features(1), feats)
    assert back.features(0) is None
    no_features = {k: v for k, v in old.items() if not k.startswith("feat_")}
    back, _ = KeyframeDatabase.from_arrays(no_features)
    assert all(back.features(k) is None for k in back.ids())
    with pytest.raises(ValueError, match="feat_keypoints"):
        KeyframeDatabase.from_arrays(dict(old, feat_keypoints=feats.keypoints[:-1]))


def test_load_refuses_bad_files(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        KeyframeDatabase.load(bad)
    with pytest.raises(FileNotFoundError):
        KeyframeDatabase.load(tmp_path / "missing.npz")
    arrays = format2_arrays(filled())
    arrays["thumb_data"] = arrays["thumb_data"][:-5]
    np.savez(tmp_path / "trunc.npz", **arrays)
    with pytest.raises(ValueError, match="truncated"):
        KeyframeDatabase.load(tmp_path / "trunc.npz")
    arrays = filled().state_arrays()
    del arrays["descriptors"]
    np.savez(tmp_path / "lack.npz", **arrays)
    with pytest.raises(ValueError, match="lacks"):
        KeyframeDatabase.load(tmp_path / "lack.npz")
    db = filled()
    db.save(tmp_path / "kf.npz")
    arrays = dict(np.load(tmp_path / "kf.npz"))
    np.savez(tmp_path / "far.npz", **dict(arrays, thumb_offsets=arrays["thumb_offsets"] + 10**9))
    with pytest.raises(ValueError, match="outside its store"):
        KeyframeDatabase.load(tmp_path / "far.npz")
    np.savez(tmp_path / "nostore.npz", **arrays)  # its store is kf.npz's, not beside this name
    with pytest.raises(ValueError, match="missing"):
        KeyframeDatabase.load(tmp_path / "nostore.npz")
    with pytest.raises(ValueError, match="needs state_path or store"):
        KeyframeDatabase.from_arrays(arrays)


def test_without_thumbnails_cannot_reembed():
    db = KeyframeDatabase(dim=3, keep_thumbnails=False)
    db.add(0, 0, "a", None, "cam", unit([1, 0, 0]), 0, thumb(1))
    assert not db.can_reembed() and db.thumbnail_bytes() == 0
    with pytest.raises(KeyError, match="thumbnail"):
        db.thumbnails([0])


def test_strings_are_stored_once_and_bounded(tmp_path):
    from airloop_ros.storage.database import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES

    def saved_size(db, name):
        db.save(tmp_path / name)
        return (tmp_path / name).stat().st_size

    def normal(n, frame_of=lambda i: "cam"):
        db = KeyframeDatabase(dim=3, keep_thumbnails=False)
        for i in range(n):
            db.add(i, i * 10**9, "env", None, frame_of(i), unit([1, i, 0]), 0, None)
        return db
    base = saved_size(normal(200), "a.npz")
    longest = "f" * MAX_FRAME_ID_BYTES
    one_long = saved_size(normal(200, lambda i: longest if i == 7 else "cam"), "b.npz")
    # a fixed-width column padded to the longest string would add 200 * 4 * 256 bytes
    assert one_long - base < 2 * MAX_FRAME_ID_BYTES
    back, _ = KeyframeDatabase.load(tmp_path / "b.npz")
    assert back.record(7).frame_id == longest and back.record(8).frame_id == "cam"
    db = KeyframeDatabase(dim=3)
    with pytest.raises(ValueError, match=f"frame_id is .* the limit is {MAX_FRAME_ID_BYTES}"):
        db.add(0, 0, "env", None, "c" * 100_000, unit([1, 0, 0]), 0, None)
    with pytest.raises(ValueError, match=f"environment name .* the limit is {MAX_ENVIRONMENT_BYTES}"):
        db.add(0, 0, "e" * (MAX_ENVIRONMENT_BYTES + 1), None, "cam", unit([1, 0, 0]), 0, None)
    assert len(db) == 0
    # a crafted file: an index outside the string table, or a string over the limit
    src = normal(2)
    arrays = src.state_arrays()
    bad = dict(arrays, frame_ids=np.array([0, 99], np.int32))
    with pytest.raises(ValueError, match="outside its string table"):
        KeyframeDatabase.from_arrays(bad, store=src.store)
    data = np.frombuffer(b"x" * 1000, np.uint8)
    huge = dict(arrays, str_data=data, str_offsets=np.array([0, 1000], np.int64),
                envs=np.zeros(2, np.int32), keys=np.zeros(2, np.int32), frame_ids=np.zeros(2, np.int32))
    with pytest.raises(ValueError, match="limit"):
        KeyframeDatabase.from_arrays(huge, store=src.store)


def test_keyframe_by_image_stamp():
    db = filled()
    assert db.ids_at_stamps([10_000_000_000, 20_000_000_000, 0, 5]) == [1, 2, 0, None]


def saved_state(tmp_path, db=None):
    """(arrays of a saved state, the state's path): what a crafted file is made from."""
    db = db or filled()
    path = tmp_path / "kf.npz"
    db.save(path)
    db.close_store()
    return dict(np.load(path)), path


def test_a_loaded_state_is_checked_row_by_row_and_the_bad_keyframe_named(tmp_path):
    from airloop_ros.storage.database import MAX_ENVIRONMENT_BYTES
    arrays, path = saved_state(tmp_path)

    def refused(match, **changes):
        np.savez(path, **dict(arrays, **changes))
        with pytest.raises(ValueError, match=match):
            KeyframeDatabase.load(path)
    poses = arrays["poses"].copy()
    poses[2, 1] = np.nan  # one NaN is a broken pose, not "no pose" (that is a row of NaN)
    refused(r"keyframe 2: .*keyframe 2 pose contains NaN", poses=poses)
    poses = arrays["poses"].copy()
    poses[0, 3:] = 0.0
    refused(r"keyframe 0: .*keyframe 0 pose quaternion has zero norm", poses=poses)
    poses[0] = np.inf
    refused(r"keyframe 0: .*NaN/inf", poses=poses)
    refused(r"poses must be \(3, 7\)", poses=arrays["poses"][:, :6])
    # an environment name over the limit, used by keyframe 1 only
    long_env = "e" * (MAX_ENVIRONMENT_BYTES + 1)
    strings = [bytes(arrays["str_data"][a:b]).decode() for a, b in zip(arrays["str_offsets"], arrays["str_offsets"][1:])]
    data = np.frombuffer("".join(strings + [long_env]).encode(), np.uint8)
    offsets = np.append(arrays["str_offsets"], arrays["str_offsets"][-1] + len(long_env))
    envs = arrays["envs"].copy()
    envs[list(arrays["ids"]).index(1)] = len(strings)
    refused(rf"keyframe 1: environment name is {MAX_ENVIRONMENT_BYTES + 1} bytes .* the limit is "
            rf"{MAX_ENVIRONMENT_BYTES}", str_data=data, str_offsets=offsets, envs=envs)
    refused(r"keyframe 1: keyframe 1 is already in the database", ids=np.array([0, 1, 1], np.uint64))
    refused(r"ids must be a 1-D integer column", ids=np.array([0.0, 1.0, 2.0]))
    refused(r"model_versions must be a 1-D integer column", model_versions=np.array(["a", "b", "c"]))
    refused(r"keyframe id -1 is not a uint64", ids=np.array([-1, 1, 2]))
    descs = arrays["descriptors"].copy()
    descs[1] = np.nan
    refused(r"descriptors of index 'a'.*NaN", descriptors=descs)
    # what a valid file holds comes back as add() would have taken it: a quaternion off unit norm is
    # renormalised exactly as as_pose does; rows of NaN are keyframes without a pose
    from airloop_core.geometry import as_pose
    poses = arrays["poses"].copy()
    poses[0, 3:] = [0, 0, 0.3, 2.0]
    np.savez(path, **dict(arrays, poses=poses))
    back, _ = KeyframeDatabase.load(path)
    np.testing.assert_array_equal(back.record(0).pose, as_pose(poses[0]))
    assert back.record(1).pose is None
    np.testing.assert_array_equal(back.record(2).pose, poses[2])
    back.close_store()


def test_keyframes_added_out_of_order_are_found_saved_and_loaded(tmp_path):
    db = KeyframeDatabase(dim=3)
    # ids and stamps that do not grow (a database merged from elsewhere): lookups fall back to scans
    for kid, stamp, env in ((5, 50, "a"), (2, 20, "b"), (9, 20, "a"), (1, 90, "a")):
        db.add(kid, stamp, env, np.array([kid, 0, 0, 0, 0, 0, 1.0]), "cam", unit([1, kid, 0]), kid, thumb(kid))
    assert db.ids() == [1, 2, 5, 9] and 9 in db and 3 not in db and len(db) == 4
    assert db.versions().tolist() == [1, 2, 5, 9] and db.record(9).env == "a" and db.record(2).pose[0] == 2
    assert db.ids_at_stamps([20, 50, 7, 90, 21]) == [9, 5, None, 1, None]
    assert db.layout() == {"a": [5, 9, 1], "b": [2]}
    assert db.stalest(3, below=9) == [1, 2, 5]
    with pytest.raises(ValueError, match="keyframe 2 is already"):
        db.add(2, 99, "a", None, "cam", unit([0, 0, 1]), 0, None)
    path = tmp_path / "kf.npz"
    db.save(path)
    back, _ = KeyframeDatabase.load(path)
    # loaded in id order (ids stand for arrival order in a saved state)
    assert back.ids() == [1, 2, 5, 9] and back.layout() == {"a": [1, 5, 9], "b": [2]}
    assert back.versions().tolist() == [1, 2, 5, 9] and back.ids_at_stamps([20]) == [9]
    np.testing.assert_array_equal(back.thumbnails([9, 1]), db.thumbnails([9, 1]))
    for kid in (1, 2, 5, 9):
        a, b = db.record(kid), back.record(kid)
        assert (a.stamp_ns, a.env, a.frame_id, a.version) == (b.stamp_ns, b.env, b.frame_id, b.version)
        np.testing.assert_array_equal(a.pose, b.pose)
    back.close_store()


def test_stalest_follows_the_order_keyframes_reached_their_version():
    db = KeyframeDatabase(dim=3, keep_thumbnails=False)
    for kid in range(6):
        db.add(kid, kid, "a", None, "cam", unit([1, kid, 1]), 0, None)
    db.update_descriptors([4, 1], np.stack([unit([1, 0, 0])] * 2), 3)  # 4 reached version 3 before 1
    db.update_descriptors([0], unit([1, 0, 0])[None], 3)
    assert db.stalest(10, below=9) == [2, 3, 5, 4, 1, 0]
    assert db.stalest(4, below=9) == [2, 3, 5, 4] and db.stalest(10, below=3) == [2, 3, 5]
    assert sorted(db.versions().tolist()) == [0, 0, 0, 3, 3, 3] and db.version == 0


def test_bookkeeping_per_keyframe_is_a_row_of_columns_not_python_objects():
    import tracemalloc
    db = KeyframeDatabase(dim=4, keep_thumbnails=False)
    pose = np.array([1, 2, 3, 0, 0, 0, 1.0])
    vecs = np.random.default_rng(0).standard_normal((6000, 4)).astype(np.float32)
    for kid in range(1000):  # the first growth steps, before measuring
        db.add(kid, kid * 10**8, "env", pose, "camera", vecs[kid], 0, None)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for kid in range(1000, 6000):
        db.add(kid, kid * 10**8, "env", pose, "camera", vecs[kid], 0, None)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    # database columns (112 B) and the index's id, stamp, slot and 4-float vector (40 B), each grown by
    # half when full; a Python record, pose array and dict entries per keyframe were ~1 KB
    assert grown / 5000 < 400, grown / 5000


def test_a_node_state_gives_the_descriptors_back_bit_for_bit(tmp_path):
    from airloop_core.checkpoint import load_checkpoint
    from airloop_ros.pipeline.training.state_file import write_state
    db = filled()
    db.update_descriptors([1], unit([0.3, 0.7, 0.1])[None], 8)
    arrays = db.state_arrays()
    length = int(arrays["store_length"])
    store = db.persist_store(tmp_path / "state", length)
    arrays["store_id"] = np.array(store.id)
    write_state(str(tmp_path / "state"), {}, arrays)
    saved = load_checkpoint(tmp_path / "state")["database"]
    back, _ = KeyframeDatabase.load(tmp_path / "state")
    again = back.state_arrays()
    np.testing.assert_array_equal(np.asarray(saved["descriptors"]), arrays["descriptors"])
    assert again["descriptors"].dtype == np.float32 and again["descriptors"].tobytes() == arrays["descriptors"].tobytes()
    assert back.bookkeeping_bytes() >= 3 * 112  # a row of columns per keyframe
    back.close_store()


def test_a_damaged_record_fails_the_read_that_touches_it_not_the_load(tmp_path):
    db = filled()
    db.set_features(2, orb(30, 4))
    arrays, path = saved_state(tmp_path, db)
    store = tmp_path / f"kf.npz.{arrays['store_id']}.kfstore"
    off = int(arrays["feat_offsets"][list(arrays["ids"]).index(2)])
    with open(store, "r+b") as fh:  # a flipped byte inside keyframe 2's features, after the state was written
        fh.seek(off + 24 + 100)
        b = fh.read(1)
        fh.seek(off + 24 + 100)
        fh.write(bytes([b[0] ^ 0x55]))
    back, _ = KeyframeDatabase.load(path)  # opening the store walks no records
    np.testing.assert_array_equal(back.thumbnails([0, 1, 2]), filled().thumbnails([0, 1, 2]))
    with pytest.raises(ValueError, match="record of keyframe 2 at .* is torn or corrupt"):
        back.features(2)
    back.close_store()


def test_a_format_1_state_with_fixed_width_string_columns_still_loads():
    db = filled()
    old = format2_arrays(db)
    table = [bytes(old["str_data"][a:b]).decode() for a, b in zip(old["str_offsets"], old["str_offsets"][1:])]
    for k in ("envs", "frame_ids"):
        old[k] = np.array([table[i] for i in old[k]])  # np.str_ columns, as format 1 wrote them
    for k in ("str_offsets", "str_data", "keys"):
        del old[k]
    old["format"] = np.array(1)
    back, _ = KeyframeDatabase.from_arrays(old)
    assert back.layout() == db.layout() and back.record(2).env == "b" and back.record(0).frame_id == "cam"
    np.testing.assert_array_equal(back.thumbnails([0, 1, 2]), db.thumbnails([0, 1, 2]))
    old["envs"] = np.array(["a", "e" * 200, "b"])
    with pytest.raises(ValueError, match="keyframe 1: environment name is 200 bytes"):
        KeyframeDatabase.from_arrays(old)


def test_feature_blobs_keep_every_array_of_the_features_and_older_blobs_still_read():
    import struct

    from airloop_ros.storage.database import pack_features, unpack_features
    f = orb(40, 5)
    rich = LocalFeatures(f.kind, f.keypoints, f.descriptors, f.image_size, depth=f.depth, colours=f.colours,
                         white=f.white, cloud=np.random.default_rng(1).random((64, 5), np.float32))
    for feats in (rich, orb(0, 1), LocalFeatures("orb", f.keypoints, f.descriptors, (120, 160))):
        back = unpack_features(pack_features(feats))
        assert back.to_arrays().keys() == feats.to_arrays().keys()
        for name, value in feats.to_arrays().items():
            np.testing.assert_array_equal(back.to_arrays()[name], value)
            assert back.to_arrays()[name].dtype == np.asarray(value).dtype
    # the fixed layout older stores hold: header (kind, has depth, has colours, n, h, w, white), arrays
    old = struct.pack("<BBBxIII3f", 0, 1, 1, len(f), 120, 160, *f.white) + f.keypoints.tobytes() + \
        f.descriptors.tobytes() + f.depth.tobytes() + f.colours.tobytes()
    same_features(unpack_features(old), f)
    blob = pack_features(rich)
    for bad, match in ((blob[:-3], "ends inside its cloud"), (blob + b"x", "bytes after its arrays"),
                       (blob[:9], "truncated or garbled"), (old[:-1], "ends inside its colours")):
        with pytest.raises(ValueError, match=match):
            unpack_features(bad)
    no_kind = pack_features(f).replace(b"kind", b"kinx", 1)
    with pytest.raises(ValueError, match="lack.*kind"):
        unpack_features(no_kind)
