"""bench/route_revisits.py: where on today's route the ground-truth revisits of older sessions lie."""

import json

import numpy as np
import pytest

from bench.route_revisits import first_revisits, first_run, keyframe_index, main, session_rows


def _pose(x, yaw_deg=0.0):
    h = np.radians(yaw_deg) / 2
    return [x, 0.0, 0.0, 0.0, 0.0, np.sin(h), np.cos(h)]


def test_a_revisit_needs_the_place_and_the_heading():
    older = np.array([_pose(0.0), _pose(10.0)])
    today = np.array([_pose(1.0), _pose(1.0, 180.0), _pose(5.0), _pose(9.0, 20.0)])
    assert first_revisits(today, older, 3.0, 30.0).tolist() == [True, False, False, True]
    assert first_revisits(today, np.zeros((0, 7)), 3.0, 30.0).tolist() == [False] * 4


def test_a_sustained_revisit_is_the_first_run_long_enough():
    hit = np.array([1, 1, 0, 1, 1, 1, 0, 1, 1, 1, 1], dtype=bool)
    assert first_run(hit, 2) == 0 and first_run(hit, 3) == 3 and first_run(hit, 4) == 7
    assert first_run(hit, 5) is None
    with pytest.raises(ValueError, match="run length"):
        first_run(hit, 0)


def test_keyframes_before_a_frame_follow_the_shipped_distance_rule():
    # a straight line at 0.5 m a frame: the 1.5 m rule keeps frames 0, 3, 6, ...
    poses = np.array([_pose(0.5 * i) for i in range(10)])
    assert keyframe_index(poses, 7) == 3 and keyframe_index(poses, 0) == 0 and keyframe_index(poses, None) is None


def test_the_session_that_drives_the_first_ones_route_is_a_revisit_from_its_first_frame():
    rows = session_rows(7, ["meadow_summer", "meadow_dense_fog", "meadow_night"], 200, 3.0, 30.0, 20)
    assert [r["session"] for r in rows] == ["meadow_dense_fog", "meadow_night"]
    fog, night = rows
    assert fog["first_revisit_frame"] == 0 and fog["first_sustained_frame"] == 0 and fog["revisit_share"] == 1.0
    # the night drives the figure eight the other way round first: no long same-heading stretch at its start
    assert night["first_sustained_frame"] > 20 and night["keyframes_before_sustained"] > 0
    assert night["revisit_share"] < 1.0


def test_the_command_writes_its_rows_and_names_bad_input(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["--seeds", "7", "--sessions", "meadow_summer", "meadow_fog", "--frames", "50",
                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 1 and rows[0]["session"] == "meadow_fog" and rows[0]["seed"] == 7
    for argv, said in ((["--seeds", "7", "--sessions", "meadow_summer"], "at least two"),
                       (["--seeds", "7", "--sessions", "meadow_summer", "nowhere"], "nowhere"),
                       (["--seeds", "-1"], "--seeds"), (["--seeds", "7", "--run", "0"], "--run")):
        with pytest.raises(SystemExit):
            main(argv)
        assert said in capsys.readouterr().err
