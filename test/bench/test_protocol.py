"""Stream preparation: splits, cross-environment ground truth, joint interleaving."""

import numpy as np

from airloop_bench.config import BenchConfig
from airloop_bench.protocol import JOINT_CHUNK, _joint_stream, prepare
from airloop_bench.streams import Source
from bags_tools.records import FrameRecord


def _env(name, n):
    return [FrameRecord(stamp=float(i), env=name, image=np.zeros((4, 4, 3), np.uint8), index=i) for i in range(n)]


def test_prepare_offset_split_and_cross_gt():
    src = Source("t", [("a", _env("a", 20)), ("b", _env("b", 20))], "offset")
    cfg = BenchConfig(dataset="x:y", test_fraction=0.25)
    splits = prepare(src, cfg)
    a, b = splits
    assert [r.index for r in a.test] == [15, 16, 17, 18, 19] and len(a.train) == 15
    # within: |d| <= 3 on indices 15..19
    assert a.gt[0].tolist() == [True, True, True, True, False]
    # cross: a's queries vs b's test frames, same rule across environments
    assert [r.env for r in a.cross_db] == ["b"] * 5
    assert a.cross_gt[4].tolist() == [False, True, True, True, True]
    assert a.has_positive
    cfg.cross_eval = False
    assert prepare(src, cfg)[0].cross_db is None


def test_joint_stream_keeps_8_frame_chunks_and_every_frame_once():
    src = Source("t", [("a", _env("a", 30)), ("b", _env("b", 30))], "offset")
    splits = prepare(src, BenchConfig(dataset="x:y", test_fraction=0.2))
    stream = _joint_stream(splits, seed=3)
    keys = [(r.env, r.index) for r in stream]
    assert sorted(keys) == sorted((s.name, r.index) for s in splits for r in s.train)
    assert {k[0] for k in keys[:40]} == {"a", "b"}  # interleaved, not one env after the other
    # each chunk of 8 consecutive frames of one environment stays together
    starts = [k for k in range(len(stream)) if k == 0 or stream[k].env != stream[k - 1].env
              or stream[k].index != stream[k - 1].index + 1]
    for s, e in zip(starts, starts[1:] + [len(stream)]):
        assert (e - s) % JOINT_CHUNK == 0 or stream[e - 1].index == 23  # last, short chunk of an env
    assert [r.index for r in _joint_stream(splits, seed=3)] == [r.index for r in stream]  # seeded
