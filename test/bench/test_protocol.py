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


def test_validation_split_trains_on_the_same_frames_whichever_part_is_evaluated():
    import pytest

    src = Source("t", [("a", _env("a", 40))], "offset")
    kw = dict(dataset="x:y", test_fraction=0.25, split_mode="blocks", split_block=5, validation=True)
    on_val = prepare(src, BenchConfig(evaluate="val", **kw))[0]
    on_test = prepare(src, BenchConfig(evaluate="test", **kw))[0]
    assert [r.index for r in on_val.train] == [r.index for r in on_test.train]
    assert [r.index for r in on_val.test] == [10, 11, 12, 13, 14, 30, 31, 32, 33, 34]
    assert [r.index for r in on_test.test] == [15, 16, 17, 18, 19, 35, 36, 37, 38, 39]
    held_out = {r.index for r in on_val.test} | {r.index for r in on_test.test}
    assert not held_out & {r.index for r in on_val.train}
    # without validation the test part is the same, and training keeps the validation frames
    plain = prepare(src, BenchConfig(dataset="x:y", test_fraction=0.25, split_mode="blocks", split_block=5))[0]
    assert [r.index for r in plain.test] == [r.index for r in on_test.test] and len(plain.train) == 30
    explicit = Source("c", [("a", _env("a", 8))], "explicit", explicit={"a": (_env("a", 4), np.eye(4, 8, dtype=bool))})
    with pytest.raises(ValueError, match="validation split is not defined"):
        prepare(explicit, BenchConfig(dataset="x:y", validation=True))


def test_epochs_scale_the_steps_and_push_every_frame_once():
    from airloop_bench.config import quick_overrides
    from airloop_bench.protocol import run_cell

    rng = np.random.default_rng(0)
    recs = [FrameRecord(stamp=float(i), env="a", image=rng.integers(0, 255, (32, 48, 3), dtype=np.uint8),
                        index=i) for i in range(40)]
    splits = prepare(Source("t", [("a", recs)], "offset"), BenchConfig(dataset="x:y", test_fraction=0.25))
    base = {**quick_overrides(), "dataset": "x:y", "steps_per_frame": 0.5, "min_frames": 8}
    one = run_cell(splits, "offset", "finetune", 0, BenchConfig(**base))
    three = run_cell(splits, "offset", "finetune", 0, BenchConfig(**{**base, "epochs": 3}))
    assert one["counters"]["frames"] == three["counters"]["frames"] == 30
    owed = lambda c: c["counters"]["steps"] + c["counters"]["skipped_steps"]  # noqa: E731
    assert owed(one) == 15 and owed(three) == 45
    # no step before min_frames are stored: only the first pass skips
    assert three["counters"]["skipped_steps"] == one["counters"]["skipped_steps"] > 0
