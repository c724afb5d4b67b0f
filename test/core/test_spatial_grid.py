"""SpatialGrid: radius queries against a brute-force scan, nearest-first order, moves and removals, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airloop_core.spatial_grid import SpatialGrid


def brute(points: dict[int, tuple[float, float]], x: float, y: float, r: float) -> tuple[list[int], list[float]]:
    """Ids within r of (x, y) by scanning every point, nearest first, ties by id."""
    rows = sorted((math.hypot(px - x, py - y), k) for k, (px, py) in points.items()
                  if math.hypot(px - x, py - y) <= r)
    return [k for _, k in rows], [d for d, _ in rows]


def filled(points: dict[int, tuple[float, float]], cell_m: float) -> SpatialGrid:
    g = SpatialGrid(cell_m)
    for k, (x, y) in points.items():
        g.set(k, x, y)
    return g


@pytest.mark.parametrize("cell_m", [0.7, 3.0])
def test_radius_queries_equal_a_brute_force_scan(cell_m):
    rng = np.random.default_rng(7)
    # spread over negative and positive coordinates, some points exactly on cell borders
    pts = {k: (float(x), float(y)) for k, (x, y) in enumerate(rng.uniform(-40, 25, size=(400, 2)))}
    for k in range(400, 440):
        i, j = rng.integers(-12, 9, size=2)
        pts[k] = (float(i) * cell_m, float(j) * cell_m)
    g = filled(pts, cell_m)
    assert len(g) == len(pts)
    queries = [(float(x), float(y)) for x, y in rng.uniform(-45, 30, size=(25, 2))]
    queries += [(0.0, 0.0), (-cell_m, 2 * cell_m), (-3 * cell_m, -5 * cell_m)]  # on cell corners
    checked = 0
    for x, y in queries:
        for r in (0.0, 0.3, cell_m, 2.5, 7.3, 9 * cell_m + 0.01, 30.0):  # 30 m spans many cells
            ids, d = g.within(x, y, r)
            want_ids, want_d = brute(pts, x, y, r)
            assert ids.tolist() == want_ids, (x, y, r)
            np.testing.assert_allclose(d, want_d, atol=1e-12)
            checked += len(want_ids)
    assert checked > 1000  # the queries really found points, not just empty discs


def test_points_exactly_on_a_cell_border_and_at_the_radius_are_found():
    g = SpatialGrid(1.0)
    g.set(1, 1.0, 0.0)  # border between cells 0 and 1, exactly 1 m from the query
    g.set(2, -1.0, 0.0)  # border on the negative side, cell -1
    g.set(3, 0.0, -2.0)  # two cells down, exactly at radius 2
    g.set(4, 2.0, 2.0)  # corner; at 2*sqrt(2) > 2
    assert g.within(0.0, 0.0, 1.0)[0].tolist() == [1, 2]
    ids, d = g.within(0.0, 0.0, 2.0)
    assert ids.tolist() == [1, 2, 3] and d.tolist() == [1.0, 1.0, 2.0]
    # a query on a negative border reaching a point in a cell several cells away
    assert g.within(-1.0, -1.0, math.hypot(3.0, 3.0))[0].tolist() == [2, 3, 1, 4]
    # radius 0: only a point exactly at the query
    assert g.within(-1.0, 0.0, 0.0)[0].tolist() == [2]


def test_nearest_first_with_ties_broken_by_id():
    g = SpatialGrid(2.0)
    # equal distances inserted in an order different from id order, and across cells
    for k, (x, y) in [(9, (0.0, 1.5)), (4, (1.5, 0.0)), (7, (-1.5, 0.0)), (2, (0.0, -1.5)),
                      (5, (0.5, 0.0)), (30, (3.0, 0.0)), (1, (0.0, 3.0))]:
        g.set(k, x, y)
    ids, d = g.within(0.0, 0.0, 5.0)
    assert ids.tolist() == [5, 2, 4, 7, 9, 1, 30]
    assert np.all(np.diff(d) >= 0)
    assert ids.dtype == np.int64


def test_set_moves_an_id_between_cells():
    g = SpatialGrid(1.0)
    g.set(5, 0.5, 0.5)
    g.set(6, 0.6, 0.5)
    g.set(5, 10.5, -20.5)  # another cell: the old one must forget it
    assert len(g) == 2
    assert g.within(0.5, 0.5, 0.5)[0].tolist() == [6]
    ids, d = g.within(10.5, -20.5, 0.1)
    assert ids.tolist() == [5] and d[0] == pytest.approx(0.0)
    assert g.position(5) == (10.5, -20.5)
    # a move within its cell updates the distance it is found at
    g.set(5, 10.9, -20.5)
    ids, d = g.within(10.5, -20.5, 1.0)
    assert ids.tolist() == [5] and d[0] == pytest.approx(0.4)
    # moving the last member out leaves nothing behind in the old cell
    g.set(6, -3.2, 4.4)
    assert g.within(0.5, 0.5, 0.5)[0].size == 0
    assert g.within(-3.2, 4.4, 0.0)[0].tolist() == [6]


def test_a_move_to_a_neighbouring_cell_is_found_once_and_leaves_no_cells_behind():
    g = SpatialGrid(1.0)
    g.set(1, 0.5, 0.5)
    g.set(1, 1.5, 0.5)  # the next cell: a query reaching both must see the id once, at its new place
    ids, d = g.within(1.0, 0.5, 2.0)
    assert ids.tolist() == [1] and d.tolist() == [0.5]
    # poses move after every optimisation: the cells an id has left must not pile up
    rng = np.random.default_rng(0)
    for x, y in rng.uniform(-500, 500, size=(2000, 2)):
        g.set(1, float(x), float(y))
    assert len(g._cells) == 1
    g.remove(1)
    assert len(g._cells) == 0


def test_remove_len_and_contains():
    g = SpatialGrid(1.0)
    assert len(g) == 0 and 3 not in g
    assert g.within(0.0, 0.0, 10.0)[0].size == 0
    for k in range(5):
        g.set(k, float(k), 0.0)
    assert len(g) == 5 and 3 in g and np.int64(3) in g and 5 not in g
    assert g.remove(3) is True
    assert g.remove(3) is False  # already gone
    assert g.remove(99) is False
    assert len(g) == 4 and 3 not in g and g.position(3) is None
    assert g.within(3.0, 0.0, 0.5)[0].size == 0
    assert g.within(0.0, 0.0, 10.0)[0].tolist() == [0, 1, 2, 4]
    g.set(3, 3.0, 0.0)  # it can come back
    assert g.within(3.0, 0.0, 0.5)[0].tolist() == [3] and len(g) == 5


@pytest.mark.parametrize("cell_m", [0.0, -1.0, math.inf, math.nan])
def test_bad_cell_size_is_refused(cell_m):
    with pytest.raises(ValueError, match="cell_m"):
        SpatialGrid(cell_m)


@pytest.mark.parametrize("x, y", [(math.nan, 0.0), (0.0, math.inf), (-math.inf, 1.0)])
def test_non_finite_position_is_refused_and_leaves_the_id_where_it_was(x, y):
    g = SpatialGrid(1.0)
    g.set(4, 2.0, 2.0)
    with pytest.raises(ValueError, match="not finite"):
        g.set(4, x, y)
    with pytest.raises(ValueError, match="not finite"):
        g.set(8, x, y)
    assert len(g) == 1 and 8 not in g
    assert g.position(4) == (2.0, 2.0)
    assert g.within(2.0, 2.0, 0.0)[0].tolist() == [4]


@pytest.mark.parametrize("x, y, r", [(0.0, 0.0, -0.1), (0.0, 0.0, math.nan), (0.0, 0.0, math.inf),
                                     (math.nan, 0.0, 1.0), (0.0, math.inf, 1.0)])
def test_bad_query_is_refused(x, y, r):
    g = SpatialGrid(1.0)
    g.set(1, 0.0, 0.0)
    with pytest.raises(ValueError, match="radius"):
        g.within(x, y, r)
