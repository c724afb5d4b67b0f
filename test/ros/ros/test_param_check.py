"""Parameters a node was given but does not have: the pure rules, then a real node process."""

from __future__ import annotations

import pytest

from airloop_ros.ros.param_check import params_files, section_matches, unknown_parameters


def test_params_files_are_read_from_the_ros_arguments_only():
    argv = ["prog", "--params-file", "not_ros.yaml", "--ros-args", "-p", "a:=1", "--params-file", "a.yaml",
            "-r", "__node:=x", "--params-file", "b.yaml", "--", "--params-file", "user.yaml"]
    assert params_files(argv) == ["a.yaml", "b.yaml"]


@pytest.mark.parametrize("key, fqn, want", [
    ("/**", "/robot1/airloop_node", True),
    ("airloop_node", "/robot1/airloop_node", True),
    ("airloop_pose_graph", "/airloop_node", False),
    ("/airloop_node", "/airloop_node", True),
    ("/airloop_node", "/robot1/airloop_node", False),
    ("/robot1/airloop_node", "/robot1/airloop_node", True),
    ("/*/airloop_node", "/robot1/airloop_node", True),
    ("/*/airloop_node", "/airloop_node", False),
    ("/**/airloop_node", "/a/b/airloop_node", True),
    ("/**/airloop_node", "/airloop_node", True),
    ("/robot1/*", "/robot1/loops", True),
    ("/robot2/*", "/robot1/loops", False),
    ("/air*", "/airloop_node", True),
])
def test_a_section_applies_by_ros_wildcard_rules(key, fqn, want):
    assert section_matches(key, fqn) is want


def test_unknown_names_come_with_the_nearest_known_one():
    known = ["retrieval.min_similarity", "retrieval.top_k", "training.lr", "use_sim_time"]
    got = unknown_parameters(["retrieval.min_similarty", "training.lr", "completely.else"], known)
    assert got == [("completely.else", None), ("retrieval.min_similarty", "retrieval.min_similarity")]
    assert unknown_parameters(known, known) == []
