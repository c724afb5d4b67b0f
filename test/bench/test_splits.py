import pytest

from airloop_bench.splits import split_env, split_positions
from bags_tools.records import FrameRecord
import numpy as np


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
