"""The keyframe store: blobs round-trip by offset; torn appends are found and dropped; states own their stores."""

from __future__ import annotations

import fcntl
import os

import pytest

from airloop_ros.storage.keyframe_store import (
    FEATURES,
    HEADER_BYTES,
    THUMBNAIL,
    KeyframeStore,
    remove_unreferenced,
    store_name,
)


def blobs(n):
    return [(k, THUMBNAIL if k % 2 else FEATURES, os.urandom(50 + 37 * k)) for k in range(n)]


def test_blobs_round_trip_and_a_read_checks_what_it_reads(tmp_path):
    store = KeyframeStore.create(tmp_path / "state.ckpt")
    assert store.path == store_name(tmp_path / "state.ckpt", store.id) and store.path.exists()
    written = [(k, kind, data, store.append(k, kind, data)) for k, kind, data in blobs(6)]
    for k, kind, data, off in written:
        assert store.read(off, k, kind) == data
    k, kind, _, off = written[3]
    with pytest.raises(ValueError, match="not keyframe 4's blob"):
        store.read(off, 4, kind)  # another keyframe's record
    with pytest.raises(ValueError, match="kind"):
        store.read(off, k, FEATURES if kind == THUMBNAIL else THUMBNAIL)
    with pytest.raises(ValueError, match="file ends"):
        store.read(store.length + 10, 0, THUMBNAIL)
    with pytest.raises(ValueError, match="blob kind"):
        store.append(1, 7, b"x")
    # a flipped byte inside a payload is caught by the record's checksum
    with open(store.path, "r+b") as fh:
        fh.seek(written[2][3] + 30)
        b = fh.read(1)
        fh.seek(written[2][3] + 30)
        fh.write(bytes([b[0] ^ 0xFF]))
    with pytest.raises(ValueError, match="torn or corrupt"):
        store.read(written[2][3], written[2][0], written[2][1])
    store.close()


def test_a_torn_append_is_detected_and_cut_off_when_the_state_opens_it(tmp_path):
    state = tmp_path / "state.ckpt"
    store = KeyframeStore.create(state)
    offs = [store.append(k, THUMBNAIL, b"j" * 100) for k in range(3)]
    committed = store.length
    store.sync()
    sid = store.id
    # a crash mid-append: the header and half of the payload of a fourth record reached the file
    head_and_half = KeyframeStore.temporary()
    off = head_and_half.append(3, THUMBNAIL, b"t" * 100)
    torn = os.pread(head_and_half._fd, 24 + 50, off)
    os.pwrite(store._fd, torn, committed)
    store.close()
    assert os.path.getsize(store_name(state, sid)) == committed + len(torn)
    back = KeyframeStore.open(state, sid, committed)  # to read: the file is left as it is
    assert back.length == committed and os.path.getsize(back.path) == committed + len(torn)
    assert [back.read(o, k, THUMBNAIL) for k, o in enumerate(offs)] == [b"j" * 100] * 3
    with pytest.raises(ValueError, match="torn or corrupt"):
        back.read(committed, 3, THUMBNAIL)  # the torn record is recognised as such
    new = back.append(9, THUMBNAIL, b"after")  # writing cuts the torn tail and goes on from the commit
    assert new == committed and back.read(new, 9, THUMBNAIL) == b"after"
    assert os.path.getsize(back.path) == committed + 24 + len(b"after")
    assert [back.read(o, k, THUMBNAIL) for k, o in enumerate(offs)] == [b"j" * 100] * 3  # the records before stay
    back.close()
    head_and_half.close()


def test_open_refuses_what_is_not_the_committed_store(tmp_path):
    state = tmp_path / "state.ckpt"
    store = KeyframeStore.create(state)
    store.append(0, THUMBNAIL, b"x" * 10)
    sid, length = store.id, store.length
    store.close()
    with pytest.raises(ValueError, match="missing"):
        KeyframeStore.open(state, "0123456789abcdef", length)
    with pytest.raises(ValueError, match="16 hex"):
        KeyframeStore.open(state, "../../etc", length)
    with pytest.raises(ValueError, match="truncated"):
        KeyframeStore.open(state, sid, length + 1)
    os.rename(store_name(state, sid), store_name(state, "fedcba9876543210"))
    with pytest.raises(ValueError, match="bad header"):
        KeyframeStore.open(state, "fedcba9876543210", length)
    os.rename(store_name(state, "fedcba9876543210"), store_name(state, sid))
    # another node appending to it holds its lock: reading is fine, writing is refused
    fd = os.open(store_name(state, sid), os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    a = KeyframeStore.open(state, sid, length)
    assert a.read(HEADER_BYTES, 0, THUMBNAIL) == b"x" * 10
    with pytest.raises(ValueError, match="in use"):
        a.append(1, THUMBNAIL, b"y")
    os.close(fd)
    off = a.append(1, THUMBNAIL, b"y")  # free again: it takes the file over
    b = KeyframeStore.open(state, sid, a.length)
    with pytest.raises(ValueError, match="in use"):
        b.append(2, THUMBNAIL, b"z")  # one writer, also within one process
    a.release()
    b.append(2, THUMBNAIL, b"z")
    assert b.read(off, 1, THUMBNAIL) == b"y"
    b.release()
    with pytest.raises(ValueError, match="written by another node"):
        a.append(3, THUMBNAIL, b"w")  # b's record past a's end stays: a cannot go on
    a.close()
    b.close()


def test_persist_copies_a_temporary_store_beside_the_state_and_continues_there(tmp_path):
    tmp = KeyframeStore.temporary(tmp_path)
    offs = [tmp.append(k, FEATURES, bytes([k]) * 64) for k in range(4)]
    length = tmp.length
    tail = tmp.append(4, FEATURES, b"later")  # appended after the arrays were taken
    state = tmp_path / "s.ckpt"
    copy = tmp.persist(state, length)
    assert copy is not tmp and copy.path == store_name(state, copy.id) and copy.length == length
    assert [copy.read(o, k, FEATURES) for k, o in enumerate(offs)] == [bytes([k]) * 64 for k in range(4)]
    copy.catch_up(tmp, length)
    assert copy.read(tail, 4, FEATURES) == b"later"  # same offsets in the copy
    assert copy.persist(state, copy.length) is copy  # already the state's store: nothing copied
    tmp.close()
    copy.close()


def test_remove_unreferenced_keeps_the_state_s_store_and_what_others_hold(tmp_path):
    state = tmp_path / "s.ckpt"
    keep = KeyframeStore.create(state)
    old = KeyframeStore.create(state)
    old.close()
    held = KeyframeStore.create(state)  # open in this process: in use
    dead_tmp = tmp_path / f".s.ckpt.{'a' * 16}.kfstore.abcd1234.tmp"  # a killed copy's temporary
    dead_tmp.write_bytes(b"partial")
    other = tmp_path / "t.ckpt.0000000000000000.kfstore"  # another state's store
    other.write_bytes(b"x")
    removed = remove_unreferenced(state, keep.id)
    assert sorted(p.name for p in removed) == sorted([old.path.name, dead_tmp.name])
    assert keep.path.exists() and held.path.exists() and other.exists()
    held.close()
    assert remove_unreferenced(state, keep.id) == [held.path]
    keep.close()
    assert len(remove_unreferenced(state, None)) == 1 and not keep.path.exists()
    assert HEADER_BYTES == 32
