"""airloop_core.similarity_gate: a threshold carried between models by the share of pairs it passes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.similarity_gate import matched_threshold


def test_an_increasing_transform_carries_the_threshold_with_it():
    rng = np.random.default_rng(3)
    ref = rng.uniform(-0.2, 1.0, 5000)
    new = 0.5 * ref ** 3 - 0.1            # increasing: a lower, stretched scale
    t = matched_threshold(ref, new, 0.8)
    assert np.count_nonzero(new >= t) == np.count_nonzero(ref >= 0.8)
    assert t == pytest.approx(0.5 * ref[ref >= 0.8].min() ** 3 - 0.1)


def test_pairs_are_matched_by_share_not_by_position():
    ref = np.array([0.9, 0.85, 0.1, 0.2, 0.3])     # two pairs pass 0.8
    new = np.array([0.1, 0.2, 0.7, 0.6, 0.5])      # the new model ranks other pairs first
    assert matched_threshold(ref, new, 0.8) == pytest.approx(0.6)   # the two largest: 0.7, 0.6


def test_nothing_passing_maps_to_infinity_and_everything_to_the_minimum():
    ref, new = np.array([0.1, 0.2]), np.array([0.3, 0.4])
    assert matched_threshold(ref, new, 0.9) == math.inf
    assert matched_threshold(ref, new, -1.0) == pytest.approx(0.3)


@pytest.mark.parametrize("ref, new, t, word", [
    ([0.1, 0.2], [0.1], 0.5, "reference similarities"),
    ([], [], 0.5, "no pairs"),
    ([0.1, float("nan")], [0.1, 0.2], 0.5, "finite"),
    ([0.1, 0.2], [0.1, 0.2], float("nan"), "reference_threshold"),
])
def test_bad_input_names_what_is_wrong(ref, new, t, word):
    with pytest.raises(ValueError, match=word):
        matched_threshold(ref, new, t)
