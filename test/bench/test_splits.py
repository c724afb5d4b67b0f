import numpy as np
import pytest

from airloop_bench.splits import split_env, split_positions
from bags_tools.records import FrameRecord


def test_tail_split_counts():
    tr, te = split_positions(10, 0.3)
    assert tr == list(range(7)) and te == [7, 8, 9]


def test_blocks_split_every_third_block():
    tr, te = split_positions(12, 0.3, "blocks", block=2)
    # period round(1/0.3) = 3: blocks 2 (pos 4,5) and 5 (pos 10,11) are test
    assert te == [4, 5, 10, 11]
    assert sorted(tr + te) == list(range(12))


def test_split_env_orders_by_route_index_keeps_stream_order():
    recs = [FrameRecord(stamp=float(k), env="e", image=np.zeros((2, 2, 3), np.uint8), index=i)
            for k, i in enumerate([3, 0, 2, 1])]
    train, test = split_env(recs, 0.25)
    assert [r.index for r in test] == [3]
    assert [r.stamp for r in train] == [1.0, 2.0, 3.0]


@pytest.mark.parametrize("bad", [0.0, 1.0, -0.1])
def test_bad_fraction(bad):
    with pytest.raises(ValueError, match="test_fraction"):
        split_positions(10, bad)


def test_too_short_and_bad_mode():
    with pytest.raises(ValueError, match="at least 2"):
        split_positions(1, 0.3)
    with pytest.raises(ValueError, match="split mode"):
        split_positions(10, 0.3, "random")


def test_blocks_validation_is_the_block_before_each_test_block():
    from airloop_bench.splits import split_positions_with_validation

    tr, va, te = split_positions_with_validation(16, 0.25, "blocks", block=2)
    # period 4 blocks of 2: phases train, train, validation, test
    assert va == [4, 5, 12, 13] and te == [6, 7, 14, 15]
    assert tr == [0, 1, 2, 3, 8, 9, 10, 11]
    # the test part is exactly the one split_positions holds out; training only lost validation
    assert split_positions(16, 0.25, "blocks", block=2)[1] == te


def test_tail_validation_is_the_stretch_before_the_test_stretch():
    from airloop_bench.splits import split_positions_with_validation

    assert split_positions_with_validation(10, 0.2) == ([0, 1, 2, 3, 4, 5], [6, 7], [8, 9])
    # too short for a whole period of blocks: the tail stretches, as without validation
    assert split_positions_with_validation(10, 0.25, "blocks", block=50) == ([0, 1, 2, 3, 4, 5], [6, 7], [8, 9])


def test_validation_bad_input():
    from airloop_bench.splits import split_positions_with_validation

    with pytest.raises(ValueError, match="1/3"):
        split_positions_with_validation(40, 0.5, "blocks", block=2)
    with pytest.raises(ValueError, match="at least 3"):
        split_positions_with_validation(2, 0.3)
    with pytest.raises(ValueError, match="test_fraction"):
        split_positions_with_validation(40, 1.5, "blocks", block=2)


def test_split_env_with_validation_keeps_stream_order_for_training():
    from airloop_bench.splits import split_env_with_validation

    order = [5, 0, 4, 1, 3, 2]
    recs = [FrameRecord(stamp=float(k), env="e", image=np.zeros((2, 2, 3), np.uint8), index=i)
            for k, i in enumerate(order)]
    train, val, test = split_env_with_validation(recs, 0.2)
    assert [r.index for r in test] == [5] and [r.index for r in val] == [4]
    assert [r.stamp for r in train] == [1.0, 3.0, 4.0, 5.0]   # indices 0, 1, 3, 2 in stream order
