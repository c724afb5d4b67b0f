"""The replay's node and backend command lines: the preset once, only what a replay must set."""

from __future__ import annotations

from airloop_ros.replay.bag_replay import PRESET, backend_cmd, node_cmd
from airloop_ros.settings import read_params_file


def test_commands_use_the_preset_once_and_set_only_what_a_replay_must(tmp_path):
    cmd = node_cmd("airloop_frozen", tmp_path / "s.ckpt", learning=False)
    assert cmd.count("--params-file") == 1 and cmd[cmd.index("--params-file") + 1] == str(PRESET)
    assert cmd.index("--params-file") < cmd.index("-p")  # a params file after -p would override them
    flags = dict(c.split(":=", 1) for c in cmd if ":=" in c)
    assert flags["training.enabled"] == "false" and flags["state_path"] == str(tmp_path / "s.ckpt")
    assert flags["__node"] == "airloop_frozen" and len(flags) <= 7
    b = dict(c.split(":=", 1) for c in backend_cmd("airloop_frozen", tmp_path / "g") if ":=" in c)
    assert b["__node"] == "airloop_frozen_graph" and b["keyframes.topic"] == "/airloop_frozen/keyframes"
    assert b["candidates.topic"] == "/airloop_frozen/loop_candidates" and b["output.dir"] == str(tmp_path / "g")
    p = read_params_file(PRESET)
    assert p["retrieval.exclude_recent_s"] == 10.0 and "use_sim_time" not in p   # rclpy's own, not the node's
    assert "use_sim_time: true" in PRESET.read_text()   # the replays follow the bag's /clock
    assert p["labels.pos_dist_m"] == 2.0  # a default the preset leaves alone
