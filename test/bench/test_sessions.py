"""bench.sessions' pure parts (most of them bench.sessions_summary's) on hand-made inputs: cross-session R@1 /
R@K, tie-in, verified loops by source, anchored ATE, the summary and its paired intervals, the JSON, and argument
checks (no DDS)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from airloop_ros.replay.bag_replay import Match
from bench import sessions as S
from bench import sessions_summary as SU
from bench.results import jsonable


def pose(x, y=0.0, yaw_deg=0.0):
    h = math.radians(yaw_deg) / 2
    return np.array([x, y, 0.0, 0.0, 0.0, math.sin(h), math.cos(h)])


def unit(deg):
    return [math.cos(math.radians(deg)), math.sin(math.radians(deg))]


# --------------------------------------------------------------------------- appearance retrieval
# --------------------------------------------------------------------------- tie-in
def test_tie_in_index_is_the_first_of_todays_keyframes_with_a_verified_loop_to_an_older_session():
    today = [300, 100, 200, 400]   # order by stamp: 100, 200, 300, 400
    older = {5, 6}
    matches = [Match(400, 5, 0.9, True), Match(100, 6, 0.9, False),   # unverified: not a tie
               Match(200, 100, 0.9, True),                            # within today: not a tie
               Match(300, 6, 0.9, True)]
    assert SU.tie_in_index(today, matches, older) == 2
    assert SU.tie_in_index(today, matches[1:3], older) is None
    assert SU.tie_in_index([], matches, older) is None


def test_revisits_after_tie_in_are_the_revisits_from_the_tie_in_keyframe_on():
    today = [300, 100, 200, 400]   # in stamp order: 100, 200, 300, 400
    revisits = {100, 300, 400}
    assert SU.revisits_after_tie_in(today, revisits, 2) == {300, 400}
    assert SU.revisits_after_tie_in(today, revisits, 0) == revisits
    assert SU.revisits_after_tie_in(today, revisits, None) == set()   # never tied in: no "after"


def test_revisits_before_count_only_the_revisits_a_session_passed():
    today = [300, 100, 200, 400, 500]   # 100 and 200 have no older keyframe of their place
    revisits = {300, 400, 500}
    assert SU.revisits_before(today, revisits, 2) == 0     # the wait so far is the route's, not retrieval's
    assert SU.revisits_before(today, revisits, 4) == 2
    assert SU.revisits_before(today, revisits, None) == 3  # never: all of them


def test_tie_in_prefers_the_nodes_status_and_falls_back_to_the_bench():
    node = {"tied_in": "True", "keyframes_until_tie_in": "7", "tie_ins": "1"}
    assert SU.tie_in(node, 3) == {"tied_in": True, "keyframes_until_tie_in": 7, "tie_in_from": "node"}
    untied = {"tied_in": "False", "keyframes_until_tie_in": "-1"}
    assert SU.tie_in(untied, 3) == {"tied_in": False, "keyframes_until_tie_in": None, "tie_in_from": "node"}
    for absent in (None, {}, {"proposals": "4"}):
        assert SU.tie_in(absent, 3) == {"tied_in": True, "keyframes_until_tie_in": 3, "tie_in_from": "bench"}
        assert SU.tie_in(absent, None) == {"tied_in": False, "keyframes_until_tie_in": None, "tie_in_from": "bench"}


# --------------------------------------------------------------------------- verified loops
def gt_of(poses: dict) -> dict:
    return {ns: ("meadow", p) for ns, p in poses.items()}


# --------------------------------------------------------------------------- anchored ATE
def test_images_dropped_sums_the_dropped_counters():
    assert SU.images_dropped({"images": "120", "dropped.queue_full": "3", "dropped.no_odom": "2"}) == 5
    assert SU.images_dropped({}) == 0 and SU.images_dropped(None) == 0


# --------------------------------------------------------------------------- summary and JSON
def session_row(k, r1, tied, until, keyframes=20, dropped=0, source="bench", first=None, passed=None):
    return {"tie_in_bench": first, "revisits_before_tie_in": passed, "revisits_before_first_loop": passed, "session": k, "environment": f"env{k}", "keyframes": keyframes, "revisits": 10,
            "appearance_r1": r1, "appearance_rk": r1 + 0.1, "tied_in": tied, "tie_in_from": source,
            "keyframes_until_tie_in": until, "verified_recall": 0.2, "verified_precision": 1.0,
            "verified_pose_ok": 0.5, "within_session_precision": 1.0, "anchored_ate_opt": 1.0,
            "anchored_ate_odom": 3.0, "images_dropped": dropped, "images_missing": 0}


def seed_row(seed, kind_sessions, forgetting):
    return {"seed": seed, "wall_s": 1.0,
            **{kind: {"sessions": kind_sessions[kind], "forgetting": forgetting[kind]} for kind in SU.KINDS}}


def rows():
    return [
        seed_row(1, {"learning": [session_row(2, 0.5, True, 4, source="node", first=1),
                                  session_row(3, 0.6, True, 2, first=0, passed=1)],
                     "frozen": [session_row(2, 0.4, True, 6), session_row(3, 0.4, False, None, keyframes=30, passed=9)]},
                 {"learning": {"r1_first_model": 0.8, "r1_final_model": 0.7},
                  "frozen": {"r1_first_model": 0.6, "r1_final_model": 0.6}}),
        seed_row(2, {"learning": [session_row(2, float("nan"), False, None, dropped=4),
                                  session_row(3, 0.8, True, 10, first=8, passed=5)],
                     "frozen": [session_row(2, 0.2, True, 2), session_row(3, 0.4, True, 12, first=9, passed=8)]},
                 {"learning": {"r1_first_model": 0.9, "r1_final_model": 0.9},
                  "frozen": {"r1_first_model": 0.5, "r1_final_model": 0.5}}),
    ]


def test_summarise_means_tie_in_share_and_paired_intervals():
    s = SU.summarise(rows())
    assert [x["session"] for x in s["learning"]] == [2, 3] and [x["environment"] for x in s["frozen"]] == ["env2", "env3"]
    l2, l3 = s["learning"]
    assert l2["appearance_r1"] == 0.5            # the NaN seed is left out of the mean
    assert l2["tied_in"] == {"all": False, "share": 0.5} and l3["tied_in"] == {"all": True, "share": 1.0}
    assert l2["keyframes_until_tie_in"] == 4.0   # over the seeds that tied
    assert l2["keyframes_until_tie_in_censored"] == 12.0   # (4 + 20) / 2: the untied seed counts all of its
    assert l2["images_dropped"] == 2.0 and l3["appearance_r1"] == pytest.approx(0.7)
    assert l2["tie_in_from_node"] == 0.5 and l3["tie_in_from_node"] == 0.0
    assert l2["anchored_ate_opt"] == 1.0 and l2["anchored_ate_opt_median"] == 1.0
    assert SU._median([1.0, 600.0, None, float("nan"), 2.0]) == 2.0 and math.isnan(SU._median([None]))
    f3 = s["frozen"][1]
    assert f3["tied_in"]["all"] is False and f3["keyframes_until_tie_in"] == 12.0
    # learning - frozen at the last session: R@1 0.6-0.4, 0.8-0.4 -> 0.2, 0.4; t(1) = 12.7062
    p = s["paired_r1_last"]
    h = 12.7062 * np.std([0.2, 0.4], ddof=1) / math.sqrt(2)
    assert p["mean"] == pytest.approx(0.3) and p["low"] == pytest.approx(0.3 - h) and p["high"] == pytest.approx(0.3 + h)
    assert p["n"] == 2
    # keyframes until tie-in, censored: (2 - 30), (10 - 12) -> mean -15
    assert s["paired_until_tie_in_last"]["mean"] == pytest.approx(-15.0)
    # before the first verified loop: a session without one counts all its keyframes (frozen seed 1: 30)
    assert l2["keyframes_until_first_loop"] == pytest.approx(10.5)   # 1 and 20
    assert s["paired_first_loop_last"]["mean"] == pytest.approx(-15.5)   # (0 - 30), (8 - 9)
    assert s["learning"][1]["revisits_before_tie_in"] == pytest.approx(3.0)  # 1 and 5
    assert math.isnan(l2["revisits_before_tie_in"])   # rows saved before the figure existed
    assert s["paired_revisits_before_tie_in_last"]["mean"] == pytest.approx(-5.5)   # (1 - 9), (5 - 8)
    fg = s["forgetting"]
    assert fg["learning_r1_first_model"] == pytest.approx(0.85) and fg["learning_r1_final_model"] == pytest.approx(0.8)
    assert fg["frozen_r1_final_model"] == pytest.approx(0.55)
    assert fg["paired_learning_minus_frozen"]["mean"] == pytest.approx(0.25)     # 0.1, 0.4
    assert fg["paired_learning_final_minus_first"]["mean"] == pytest.approx(-0.05)  # -0.1, 0.0


def test_summarise_refuses_seeds_with_different_session_counts_and_no_seeds():
    bad = rows()
    bad[1]["frozen"]["sessions"] = bad[1]["frozen"]["sessions"][:1]
    with pytest.raises(ValueError, match="number of sessions"):
        SU.summarise(bad)
    with pytest.raises(ValueError):
        SU.summarise([])


REQUIRED = {"appearance_r1", "appearance_rk", "tied_in", "keyframes_until_tie_in", "verified_recall",
            "verified_precision", "anchored_ate_opt", "anchored_ate_odom", "images_dropped"}


def test_the_summary_json_has_the_issue_keys_and_is_strict_json():
    s = SU.summarise(rows())
    text = json.dumps(jsonable({"summary": s}), allow_nan=False)
    back = json.loads(text)["summary"]
    for kind in SU.KINDS:
        assert isinstance(back[kind], list) and len(back[kind]) == 2
        for x in back[kind]:
            assert REQUIRED <= set(x)
            assert set(x["tied_in"]) == {"all", "share"}
    assert {"mean", "low", "high"} <= set(back["paired_r1_last"])
    assert {"mean", "low", "high"} <= set(back["paired_until_tie_in_last"])
    assert {"mean", "low", "high"} <= set(back["paired_first_loop_last"])
    assert "paired_learning_minus_frozen" in back["forgetting"]
    assert back["learning"][0]["appearance_rk"] == pytest.approx(0.6)
    # NaN (nothing to score) becomes null; numpy scalars plain numbers
    assert jsonable({"a": float("nan"), "b": np.float32(0.5), "c": np.int64(3), "d": np.bool_(True)}) == \
        {"a": None, "b": 0.5, "c": 3, "d": True}


def test_format_table_lists_every_session_of_both_nodes():
    t = SU.format_table(SU.summarise(rows()), top_k=3)
    assert "R@3" in t and t.count("| learning |") == 2 and t.count("| frozen |") == 2
    assert "+0.300" in t  # the paired R@1 at the last session


# --------------------------------------------------------------------------- arguments
def test_a_saved_run_is_summarised_again_and_a_wrong_file_is_named(tmp_path, capsys):
    seeds = rows()
    for r in seeds:
        for kind in SU.KINDS:
            for x in r[kind]["sessions"]:
                x["top_k"] = 3
    run = tmp_path / "run.json"
    run.write_text(json.dumps({"seeds": seeds}))
    assert SU.main([str(run)]) == 0
    out = capsys.readouterr().out
    assert "R@3" in out and "first verified loop" in out and "-15.500" in out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"summary": {}}))
    assert SU.main([str(bad)]) == 2
    assert "bad.json: not a run of python -m bench.sessions" in capsys.readouterr().err


def test_arguments_unknown_environment_is_named(capsys, tmp_path):
    with pytest.raises(SystemExit):
        S.parse_args(["--seeds", "1", "--sessions", "meadow_summer", "meadow_wintr", "--json", str(tmp_path / "o.json")])
    err = capsys.readouterr().err
    assert "meadow_wintr" in err and "unknown environment" in err


def test_arguments_need_two_sessions_of_one_place(capsys, tmp_path):
    out = str(tmp_path / "o.json")
    with pytest.raises(SystemExit):
        S.parse_args(["--seeds", "1", "--sessions", "meadow_summer", "--json", out])
    assert "at least 2 sessions" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        S.parse_args(["--seeds", "1", "--sessions", "meadow_summer", "city", "--json", out])
    assert "one place" in capsys.readouterr().err
    a = S.parse_args(["--seeds", "3", "4", "--json", out])
    assert a.sessions == list(S.DEFAULT_SESSIONS) and a.frames == S.DEFAULT_FRAMES and len(a.sessions) >= 5


def test_summarise_adds_the_parked_chain_when_every_seed_has_it():
    rs = rows()
    assert "learning_idle" not in SU.summarise(rs) and "paired_r1_last_idle" not in SU.summarise(rs)
    for r, (a, b) in zip(rs, [(0.7, 0.9), (0.6, 0.9)]):
        r[SU.IDLE] = {"sessions": [session_row(2, a, True, 3), session_row(3, b, True, 1)],
                     "forgetting": {"r1_first_model": 0.8, "r1_final_model": 0.8}}
    s = SU.summarise(rs)
    assert [x["appearance_r1"] for x in s[SU.IDLE]] == [pytest.approx(0.65), pytest.approx(0.9)]
    assert s["paired_r1_last_idle"]["mean"] == pytest.approx(0.5)                   # 0.9-0.4, 0.9-0.4
    assert s["paired_r1_last_idle_minus_learning"]["mean"] == pytest.approx(0.2)    # 0.9-0.6, 0.9-0.8
    assert s["paired_until_tie_in_last_idle"]["mean"] == pytest.approx(-20.0)       # 1-30, 1-12
    assert "learning_idle" in SU.format_table(s, 3)


def test_arguments_refuse_negative_idle_steps(capsys, tmp_path):
    with pytest.raises(SystemExit):
        S.parse_args(["--seeds", "1", "--idle-steps", "-5", "--json", str(tmp_path / "o.json")])
    assert "--idle-steps must be >= 0" in capsys.readouterr().err


def test_arguments_params_file_defaults_to_the_preset_and_must_exist(capsys, tmp_path):
    from airloop_ros.replay.bag_replay import PRESET

    out = str(tmp_path / "o.json")
    assert S.parse_args(["--seeds", "1", "--json", out]).params_file == str(PRESET.resolve())
    with pytest.raises(SystemExit):
        S.parse_args(["--seeds", "1", "--json", out, "--params-file", str(tmp_path / "nope.yaml")])
    assert "nope.yaml" in capsys.readouterr().err
    deeper = tmp_path / "deeper.yaml"
    deeper.write_text("/**:\n  ros__parameters:\n    model:\n      freeze_stages: 5\n")
    a = S.parse_args(["--seeds", "1", "--json", out, "--params-file", str(deeper)])
    # what the states are read with follows the file, with the cross-session setting on top
    p = S.node_params(a.params_file)
    assert p["model.freeze_stages"] == 5 and p["retrieval.within_environment"] is False
