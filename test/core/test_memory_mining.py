"""hardest_candidates: the candidate most like its anchor, unknown descriptors never preferred."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_core.memory.mining import hardest_candidates


def unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_the_most_similar_candidate_is_chosen_per_anchor():
    rng = np.random.default_rng(0)
    a = unit(rng.normal(size=(5, 16)))
    c = unit(rng.normal(size=(5, 7, 16)))
    want = np.argmax(np.einsum("nkd,nd->nk", c, a), axis=1)
    np.testing.assert_array_equal(hardest_candidates(a, c), want)
    # a candidate equal to its anchor is the hardest there is
    c[2, 4] = a[2]
    assert hardest_candidates(a, c)[2] == 4


def test_unknown_descriptors_fall_back_to_the_uniform_draw():
    a = unit(np.eye(3, 4))
    c = np.stack([unit(np.eye(3, 4))] * 3)            # (3, 3, 4): candidate j = e_j
    c[0, 0] = np.nan                                  # anchor 0's best (e_0) unknown: the best known wins
    c[1] = np.nan                                     # every candidate of anchor 1 unknown: column 0
    a2 = a.copy()
    a2[2] = np.nan                                    # anchor 2 unknown: column 0
    got = hardest_candidates(a2, c)
    assert got[1] == 0 and got[2] == 0
    assert got[0] in (1, 2)                           # e_1, e_2 tie at 0 against e_0: never the NaN one
    assert hardest_candidates(a, np.stack([unit(np.eye(3, 4))] * 3))[1] == 1


def test_shapes_that_do_not_match_are_refused():
    with pytest.raises(ValueError, match="anchors"):
        hardest_candidates(np.zeros((2, 4)), np.zeros((3, 2, 4)))
    with pytest.raises(ValueError, match="anchors"):
        hardest_candidates(np.zeros((2, 4)), np.zeros((2, 4)))
