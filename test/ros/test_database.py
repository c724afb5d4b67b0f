"""Keyframe database: per-environment retrieval, re-embedding swap, save/load round trip."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_ros.database import KeyframeDatabase


def unit(v):
    v = np.asarray(v, dtype=np.float32)
    return v / np.linalg.norm(v)


def thumb(value):
    return np.full((12, 16, 3), value, np.uint8)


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


def test_replace_descriptors_changes_ranking_and_versions():
    db = filled()
    layout = db.layout()
    assert layout == {"a": [0, 1], "b": [2]}
    th = db.thumbnails([0, 1])
    assert th.shape == (2, 12, 16, 3) and abs(int(th[1].mean()) - 20) <= 2
    # new model swaps the directions of keyframes 0 and 1
    db.replace_descriptors({"a": np.stack([unit([0, 1, 0]), unit([1, 0, 0])]), "b": unit([0, 0, 1])[None]}, 9)
    m = db.query(unit([1, 0, 0]), "a", 100.0, 1, 0.0, 0, 0)
    assert m[0].id == 1
    assert db.version == 9 and set(db.versions().tolist()) == {9}
    with pytest.raises(ValueError, match="covers"):
        db.replace_descriptors({"a": np.zeros((2, 3))}, 10)
    with pytest.raises(ValueError, match="rows"):
        db.replace_descriptors({"a": np.ones((1, 3)), "b": np.ones((1, 3))}, 10)
    assert db.version == 9


def test_save_load_roundtrip(tmp_path):
    db = filled()
    db.version = 6
    path = tmp_path / "kf.npz"
    db.save(path, extra={"next_keyframe_id": 3, "environment": "b"})
    back, extra = KeyframeDatabase.load(path)
    assert extra == {"next_keyframe_id": 3, "environment": "b"}
    assert len(back) == 3 and back.version == 6 and back.layout() == db.layout()
    assert back.record(1).pose is None
    np.testing.assert_allclose(back.record(2).pose, [1, 0, 0, 0, 0, 0, 1])
    assert back.record(2).version == 6 and back.record(2).stamp_ns == 20_000_000_000
    assert back.can_reembed()
    np.testing.assert_array_equal(back.thumbnails([0, 2]), db.thumbnails([0, 2]))
    q = unit([1, 0.05, 0])
    assert back.query(q, "a", 100.0, 1, 0.0, 0, 0)[0].id == 0
    # loaded into a global layout: ids in time order
    glob, _ = KeyframeDatabase.load(path, within_environment=False)
    assert glob.layout() == {"": [0, 1, 2]}


def test_load_refuses_bad_files(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        KeyframeDatabase.load(bad)
    with pytest.raises(FileNotFoundError):
        KeyframeDatabase.load(tmp_path / "missing.npz")
    arrays = filled().state_arrays()
    arrays["thumb_data"] = arrays["thumb_data"][:-5]
    np.savez(tmp_path / "trunc.npz", **arrays)
    with pytest.raises(ValueError, match="truncated"):
        KeyframeDatabase.load(tmp_path / "trunc.npz")
    arrays = filled().state_arrays()
    del arrays["descriptors"]
    np.savez(tmp_path / "lack.npz", **arrays)
    with pytest.raises(ValueError, match="lacks"):
        KeyframeDatabase.load(tmp_path / "lack.npz")


def test_without_thumbnails_cannot_reembed():
    db = KeyframeDatabase(dim=3, keep_thumbnails=False)
    db.add(0, 0, "a", None, "cam", unit([1, 0, 0]), 0, thumb(1))
    assert not db.can_reembed() and db.thumbnail_bytes() == 0
    with pytest.raises(KeyError, match="thumbnail"):
        db.thumbnails([0])


def test_strings_are_stored_once_and_bounded(tmp_path):
    from airloop_ros.database import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES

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
    arrays = normal(2).state_arrays()
    bad = dict(arrays, frame_ids=np.array([0, 99], np.int32))
    with pytest.raises(ValueError, match="outside its string table"):
        KeyframeDatabase.from_arrays(bad)
    data = np.frombuffer(b"x" * 1000, np.uint8)
    huge = dict(arrays, str_data=data, str_offsets=np.array([0, 1000], np.int64),
                envs=np.zeros(2, np.int32), keys=np.zeros(2, np.int32), frame_ids=np.zeros(2, np.int32))
    with pytest.raises(ValueError, match="limit"):
        KeyframeDatabase.from_arrays(huge)


def test_keyframe_by_image_stamp():
    db = filled()
    assert db.id_at_stamp(10_000_000_000) == 1 and db.id_at_stamp(20_000_000_000) == 2
    assert db.id_at_stamp(0) == 0 and db.id_at_stamp(5) is None
