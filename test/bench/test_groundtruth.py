import numpy as np

from airloop_bench.groundtruth import offset_gt, pose_gt


def _pose(x, y, yaw_deg):
    h = np.radians(yaw_deg) / 2
    return [x, y, 0.0, 0.0, 0.0, np.sin(h), np.cos(h)]


def test_offset_gt():
    g = offset_gt(np.array([0, 3, 4, 10]), 3)
    assert g.tolist() == [[True, True, False, False], [True, True, True, False],
                          [False, True, True, False], [False, False, False, True]]


def test_pose_gt_distance_and_wrapped_heading():
    p = np.array([_pose(0, 0, 179), _pose(9.9, 0, -179), _pose(10, 0, 179), _pose(0, 1, 160)])
    g = pose_gt(p, 10.0, 15.0)
    assert g[0, 1]            # 9.9 m, 2 deg across the +-180 wrap
    assert not g[0, 2]        # exactly 10 m is not < 10 m
    assert not g[0, 3]        # 19 deg
    assert (g == g.T).all()
