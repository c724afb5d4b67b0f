"""Proximity search maths: horizontal sigma of a pose covariance, the search radius, the heading filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.proximity import BadUncertainty, ProximityConfig, horizontal_sigma, search_radius, select_nearby


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def cov6(xy=None, z=0.0, rot=(0.0, 0.0, 0.0)) -> np.ndarray:
    c = np.zeros((6, 6))
    if xy is not None:
        c[:2, :2] = xy
    c[2, 2] = z
    c[3, 3], c[4, 4], c[5, 5] = rot
    return c


# ---------------------------------------------------------------- horizontal_sigma

def test_an_all_zero_covariance_is_unknown_and_counts_as_zero():
    assert horizontal_sigma(np.zeros(36)) == (0.0, 0.0)
    assert horizontal_sigma(np.zeros((6, 6))) == (0.0, 0.0)


def test_diagonal_covariance_gives_the_worst_horizontal_axis_and_yaw_in_degrees():
    # y is the worse axis; z is larger still but not horizontal; roll/pitch are not yaw
    c = cov6(np.diag([0.04, 0.25]), z=9.0, rot=(0.5, 0.5, math.radians(2.0) ** 2))
    sxy, syaw = horizontal_sigma(c)
    assert sxy == pytest.approx(0.5)
    assert syaw == pytest.approx(2.0)
    assert horizontal_sigma(c.ravel()) == pytest.approx((0.5, 2.0))  # 36 flat values as in a message


def test_rotated_covariance_takes_the_largest_eigenvalue_not_the_diagonal():
    R = rot_z(35.0)
    xy = R @ np.diag([4.0, 0.09]) @ R.T  # sigma 2 m along a direction 35 deg off x
    c = cov6(xy, rot=(0.0, 0.0, 0.01))
    assert max(xy[0, 0], xy[1, 1]) < 4.0 - 0.5  # the diagonal alone would understate it
    sxy, syaw = horizontal_sigma(c)
    assert sxy == pytest.approx(2.0)
    assert syaw == pytest.approx(math.degrees(0.1))
    # correlation with the rotation block does not change the xy block's answer
    c[0, 5] = c[5, 0] = 0.001
    assert horizontal_sigma(c)[0] == pytest.approx(2.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_covariance_is_refused(bad):
    c = cov6(np.diag([1.0, 1.0]))
    c[3, 4] = bad
    with pytest.raises(BadUncertainty) as e:
        horizontal_sigma(c)
    assert e.value.reason == "covariance_non_finite"
    assert str(e.value).startswith("covariance_non_finite:")


def test_asymmetric_covariance_is_refused():
    c = cov6(np.diag([1.0, 1.0]), rot=(0.1, 0.1, 0.1))
    c[0, 1] = 0.3  # c[1, 0] stays 0
    with pytest.raises(BadUncertainty) as e:
        horizontal_sigma(c)
    assert e.value.reason == "covariance_not_spd" and "symmetric" in str(e.value)


def test_a_negative_eigenvalue_is_refused():
    # symmetric with a positive diagonal but indefinite: eigenvalues of [[1, 2], [2, 1]] are 3 and -1
    c = cov6(np.array([[1.0, 2.0], [2.0, 1.0]]), rot=(0.1, 0.1, 0.1))
    with pytest.raises(BadUncertainty) as e:
        horizontal_sigma(c)
    assert e.value.reason == "covariance_not_spd" and "negative eigenvalue" in str(e.value)
    # a negative variance on an axis that is not horizontal is refused too
    c = cov6(np.diag([1.0, 1.0]), rot=(0.1, 0.1, -0.2))
    with pytest.raises(BadUncertainty, match="covariance_not_spd"):
        horizontal_sigma(c)


def test_a_positive_semi_definite_covariance_is_accepted():
    c = cov6(np.diag([0.0, 1.0]))  # one exact zero eigenvalue: semi-definite is fine
    assert horizontal_sigma(c) == pytest.approx((1.0, 0.0))


@pytest.mark.parametrize("size", [0, 9, 35, 37, 49])
def test_a_covariance_of_the_wrong_size_is_refused(size):
    with pytest.raises(BadUncertainty) as e:
        horizontal_sigma(np.zeros(size))
    assert e.value.reason == "covariance_malformed" and str(size) in str(e.value)


# ---------------------------------------------------------------- search_radius

def test_search_radius_formula():
    cfg = ProximityConfig(base_radius_m=2.0, n_sigma=3.0, max_radius_m=50.0, drift_per_m=0.1)
    assert search_radius(cfg, 0.0, 0.0) == 2.0
    assert search_radius(cfg, 0.5, 0.0) == pytest.approx(3.5)
    assert search_radius(cfg, 0.0, 20.0) == pytest.approx(4.0)
    assert search_radius(cfg, 1.0, 10.0) == pytest.approx(2.0 + 3.0 + 1.0)
    assert search_radius(cfg, 0.0, -5.0) == 2.0  # a negative distance counts as none


def test_search_radius_is_capped_and_an_infinite_sigma_gives_the_cap():
    cfg = ProximityConfig(base_radius_m=3.0, n_sigma=3.0, max_radius_m=10.0, drift_per_m=0.05)
    assert search_radius(cfg, 2.0, 100.0) == 10.0  # 3 + 6 + 5 = 14 > 10
    assert search_radius(cfg, 2.0, 0.0) == pytest.approx(9.0)  # just under: not capped
    assert search_radius(cfg, math.inf, 0.0) == 10.0
    assert search_radius(cfg, 0.0, math.inf) == 10.0
    # 0 * inf is NaN: still the cap, never NaN
    assert search_radius(ProximityConfig(n_sigma=0.0), math.inf, 0.0) == 10.0


# ---------------------------------------------------------------- select_nearby

def test_heading_filter_keeps_keyframes_looking_the_same_way():
    cfg = ProximityConfig(max_yaw_deg=30.0, n_sigma=3.0, max_per_keyframe=10)
    ids = np.array([1, 2, 3, 4, 5])
    yaws = np.array([10.0, 45.0, -15.0, 180.0, 40.0])
    out = select_nearby(ids, np.arange(5.0), yaws, 10.0, cfg)
    assert out.tolist() == [1, 3, 5]  # 0, 35, 25, 170 and 30 deg away: exactly 30 is kept
    out = select_nearby(ids, np.arange(5.0), yaws, 15.0, cfg)
    assert out.tolist() == [1, 2, 3, 5]  # 5, 30, 30, 165 and 25 deg away


def test_heading_difference_wraps_at_180():
    cfg = ProximityConfig(max_yaw_deg=30.0, max_per_keyframe=10)
    ids = np.array([10, 11, 12, 13])
    yaws = np.array([-170.0, 170.0, 150.0, -140.0])
    # query at 175: -170 is 15 deg away across the wrap, 170 is 5, 150 is 25, -140 is 45
    assert select_nearby(ids, np.zeros(4), yaws, 175.0, cfg).tolist() == [10, 11, 12]
    # query at -175: 170 is 15 away across the wrap, -140 is 35
    assert select_nearby(ids, np.zeros(4), yaws, -175.0, cfg).tolist() == [10, 11]
    # angles given outside (-180, 180] wrap the same way
    assert select_nearby(ids, np.zeros(4), yaws + 360.0, -175.0 - 720.0, cfg).tolist() == [10, 11]


def test_yaw_uncertainty_widens_the_heading_filter():
    cfg = ProximityConfig(max_yaw_deg=30.0, n_sigma=2.0, max_per_keyframe=10)
    ids = np.array([1, 2, 3])
    yaws = np.array([0.0, 38.0, -41.0])
    assert select_nearby(ids, np.zeros(3), yaws, 0.0, cfg).tolist() == [1]
    assert select_nearby(ids, np.zeros(3), yaws, 0.0, cfg, sigma_yaw_deg=4.0).tolist() == [1, 2]  # 30 + 8
    assert select_nearby(ids, np.zeros(3), yaws, 0.0, cfg, sigma_yaw_deg=5.5).tolist() == [1, 2, 3]  # 30 + 11


def test_at_most_max_per_keyframe_nearest_are_kept_in_order():
    ids = np.array([7, 3, 9, 1, 5])  # nearest first, as the grid gives them
    d = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    yaws = np.array([0.0, 90.0, 0.0, 0.0, 0.0])  # 3 looks elsewhere: it takes no slot
    cfg = ProximityConfig(max_per_keyframe=2)
    assert select_nearby(ids, d, yaws, 0.0, cfg).tolist() == [7, 9]
    assert select_nearby(ids, d, yaws, 0.0, ProximityConfig(max_per_keyframe=3)).tolist() == [7, 9, 1]
    assert select_nearby(ids, d, yaws, 0.0, ProximityConfig(max_per_keyframe=0)).tolist() == []
    assert select_nearby(ids[:0], d[:0], yaws[:0], 0.0, cfg).tolist() == []


def test_max_per_keyframe_given_as_a_whole_float_is_used_as_the_integer_it_was_accepted_as():
    cfg = ProximityConfig(max_per_keyframe=2.0)  # the check accepts a whole float
    out = select_nearby(np.array([4, 5, 6]), np.zeros(3), np.zeros(3), 0.0, cfg)
    assert out.tolist() == [4, 5]


# ---------------------------------------------------------------- ProximityConfig

@pytest.mark.parametrize("name", ["base_radius_m", "n_sigma", "max_radius_m", "drift_per_m", "max_yaw_deg"])
@pytest.mark.parametrize("value", [-0.5, math.nan, math.inf])
def test_config_refuses_negative_or_non_finite_values(name, value):
    kwargs = {name: value}
    if name == "base_radius_m":
        kwargs["max_radius_m"] = 1e9  # so that only the bad value can be what is refused
    with pytest.raises(ValueError, match=name):
        ProximityConfig(**kwargs)


def test_config_refuses_a_max_radius_below_the_base_radius():
    with pytest.raises(ValueError, match="max_radius_m 2.0 < base_radius_m 3.0"):
        ProximityConfig(base_radius_m=3.0, max_radius_m=2.0)
    ProximityConfig(base_radius_m=3.0, max_radius_m=3.0)  # equal is fine


@pytest.mark.parametrize("value", [-1, 1.5, math.nan, math.inf])
def test_config_refuses_a_max_per_keyframe_that_is_no_integer_from_0(value):
    with pytest.raises(ValueError, match="max_per_keyframe"):
        ProximityConfig(max_per_keyframe=value)


def test_config_accepts_zeros_and_is_frozen():
    cfg = ProximityConfig(base_radius_m=0.0, n_sigma=0.0, max_radius_m=0.0, drift_per_m=0.0,
                          max_yaw_deg=0.0, max_per_keyframe=0)
    assert search_radius(cfg, 5.0, 5.0) == 0.0
    with pytest.raises(AttributeError):
        cfg.n_sigma = 1.0
