"""make demo's next day, scored and drawn from hand-made replay results (the replay itself: bench.sessions)."""

from __future__ import annotations

import numpy as np
import pytest

from airloop_ros.replay.bag_replay import NODES, Match, ReplayResult, backend_name
from airloop_ros.replay.demo_next_day import format_next_day, loop_segments, score_next_day, write_map_plot

DAY = 86_400 * 10**9


def _world():
    """Yesterday: 10 meadow keyframes 1.5 m apart on a circle (+ 3 city ones far away); today: the same places.

    The backend's map is yesterday's frame rotated 90 deg and shifted (what one alignment must undo);
    today's optimised keyframes sit 0.1 m off the truth, today's odometry 2 m off."""
    yaw90 = [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    ring = [np.array([5 * np.cos(0.3 * i), 5 * np.sin(0.3 * i), 0, 0, 0, 0, 1]) for i in range(10)]
    gt1 = {i * 10**8: ("meadow_summer", ring[i]) for i in range(10)}
    gt1 |= {(20 + i) * 10**8: ("city", np.array([500.0 + i, 0, 0, 0, 0, 0, 1])) for i in range(3)}
    gt2 = {DAY + i * 10**8: ("meadow_winter", ring[i]) for i in range(10)}

    def to_map(p):  # map = R90 world + (5, 5)
        return np.array([5.0 - p[1], 5.0 + p[0], p[2], *yaw90])
    stamps = sorted(gt1) + sorted(gt2)
    opt = np.array([to_map(gt1[s][1]) if s in gt1 else to_map(gt2[s][1] + [0, 0.1, 0, 0, 0, 0, 0])
                    for s in stamps])
    odo = np.array([to_map(gt1[s][1]) if s in gt1 else to_map(gt2[s][1] + [0, 2.0, 0, 0, 0, 0, 0])
                    for s in stamps])
    res = ReplayResult()
    for n in NODES:
        res.keyframes[n] = [(s, (gt1 | gt2)[s][0]) for s in stamps]
        res.backend[backend_name(n)] = (np.array(stamps, np.float64) * 1e-9, opt, odo)
        res.inputs[n] = {"images": 10, "dropped.image_queue_full": 0}
    ident = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    res.matches[NODES[0]] = [Match(DAY + 2 * 10**8, 2 * 10**8, 0.5, True, ident, "appearance"),
                             Match(DAY + 3 * 10**8, 3 * 10**8, 0.4, True, ident, "proximity"),
                             Match(DAY + 4 * 10**8, 4 * 10**8, 0.4, True, ident, "proximity"),
                             Match(DAY + 5 * 10**8, 21 * 10**8, 0.3, True, ident, "appearance"),  # the city: wrong
                             Match(DAY + 6 * 10**8, 6 * 10**8, 0.9, False, None, "appearance")]  # unverified
    res.matches[NODES[1]] = []
    res.proximity[NODES[0]] = {"tied_in": "True", "keyframes_until_tie_in": "3"}
    res.proximity[NODES[1]] = {"tied_in": "False", "keyframes_until_tie_in": "-1"}
    return res, gt1, gt2


def test_next_day_scores_tie_in_loops_to_yesterday_and_the_anchored_ate():
    res, gt1, gt2 = _world()
    s = score_next_day(NODES[0], res, gt1, gt2, "meadow_summer", 3.0, 30.0)
    assert s["keyframes"] == 10 and s["revisits"] == 10 and s["tied_in"] and s["keyframes_until_tie_in"] == 3
    a = s["loops"]["all"]
    assert (a["verified"], a["correct"]) == (4, 3) and a["precision"] == pytest.approx(0.75)
    assert a["recall"] == pytest.approx(0.3) and s["loops"]["proximity"]["verified"] == 2
    assert s["loops"]["proximity"]["precision"] == 1.0 and s["loops"]["appearance"]["correct"] == 1
    # one alignment fitted on yesterday's meadow undoes the map's rotation: today's error is what it was
    assert s["anchored_ate_opt"] == pytest.approx(0.1, abs=1e-6)
    assert s["anchored_ate_odom"] == pytest.approx(2.0, abs=1e-6)
    f = score_next_day(NODES[1], res, gt1, gt2, "meadow_summer", 3.0, 30.0)
    assert not f["tied_in"] and f["loops"]["all"]["verified"] == 0 and f["loops"]["all"]["recall"] == 0.0
    text = format_next_day({NODES[0]: s, NODES[1]: f}, "meadow_winter")
    assert "never" in text and "meadow_winter" in text and NODES[0] in text


def test_next_day_without_a_backend_trajectory_has_no_ate():
    res, gt1, gt2 = _world()
    del res.backend[backend_name(NODES[1])]
    f = score_next_day(NODES[1], res, gt1, gt2, "meadow_summer", 3.0, 30.0)
    assert np.isnan(f["anchored_ate_opt"]) and np.isnan(f["anchored_ate_odom"])


def test_the_next_day_map_is_a_png_with_both_nodes(tmp_path):
    res, gt1, gt2 = _world()
    out = write_map_plot(tmp_path / "m.png", res, gt1, gt2, "meadow_summer", 3.0, 30.0)
    import matplotlib.image
    img = matplotlib.image.imread(out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and img.shape[1] > 2 * img.shape[0] * 0.9  # two panels
    # what is drawn: the verified loops to yesterday with a position, correct and wrong apart
    where = {st: np.asarray(p[:3]) for st, (_, p) in (gt1 | gt2).items()}
    seg = loop_segments(res.matches[NODES[0]], where, gt1, gt2, 3.0, 30.0)
    assert sorted(ok for _, _, ok in seg) == [False, True, True, True]
    assert loop_segments(res.matches[NODES[0]], {}, gt1, gt2, 3.0, 30.0) == []
