"""Typed configuration sections (airloop_ros.settings): the one table maps onto them one to one, their
types are the defaults', and a runtime change set by the node reaches the part holding the section."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from airloop_ros.settings import PARAMS, RUNTIME, NodeConfig, StateConfig, defaults, validate
from airloop_ros.settings.backend import SPECS, BackendConfig
from airloop_ros.testing import TINY

CONFIGS = [(NodeConfig, PARAMS), (BackendConfig, SPECS)]
TYPES = {bool: bool, int: int, float: float, str: str, list: list[float]}


@pytest.mark.parametrize("config, table", CONFIGS, ids=["node", "backend"])
def test_every_table_entry_maps_to_exactly_one_field_and_every_field_to_one_entry(config, table):
    sections = config.section_types()
    fields = {(s, f.name) for s, t in sections.items() for f in dataclasses.fields(t)}
    placed = [config.place(spec.name) for spec in table]
    assert len(placed) == len(set(placed)), "two parameters share a field"
    assert set(placed) == fields
    for s, t in sections.items():   # each section knows its names (what Section.from_params reads)
        assert set(t.NAMES.values()) == {spec.name for spec in table if config.place(spec.name)[0] == s}


@pytest.mark.parametrize("config, table", CONFIGS, ids=["node", "backend"])
def test_field_types_are_the_defaults_and_no_default_is_repeated(config, table):
    for spec in table:
        section, field = config.place(spec.name)
        t = config.section_types()[section]
        assert typing.get_type_hints(t)[field] == TYPES[type(spec.default)], spec.name
    for t in config.section_types().values():
        for f in dataclasses.fields(t):   # the defaults live in the table only
            assert f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING, f.name


def test_undotted_names_are_placed_explicitly_and_keep_their_names():
    assert NodeConfig.place("state_path") == ("state", "path")
    assert NodeConfig.place("torch_threads") == ("compute", "torch_threads")
    assert NodeConfig.place("output.lio_sam.enabled") == ("output", "lio_sam_enabled")
    assert BackendConfig.place("map_frame") == ("map", "frame")
    undotted = {s.name for s in PARAMS if "." not in s.name}
    assert undotted == set(NodeConfig.UNDOTTED)


def test_built_once_from_validated_values_and_back_to_the_flat_form():
    p = validate(TINY | {"state_path": "s.ckpt", "verification.body_T_camera": [1, 2, 3, 0, 0, 0, 1]})
    cfg = NodeConfig.from_params(p)
    assert cfg.to_params() == p and list(cfg.to_params()) == [s.name for s in PARAMS]
    assert cfg.state.path == "s.ckpt" and cfg.model.dim == TINY["model.dim"]
    assert cfg.verification.body_T_camera == [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]
    assert cfg.verification.body_T_camera is not p["verification.body_T_camera"]   # lists copied
    assert NodeConfig.from_params(defaults()).to_params() == defaults()
    assert StateConfig.from_params(p) == cfg.state   # one section from a flat dict holding it
    with pytest.raises(KeyError, match="no.such"):
        NodeConfig.from_params(p | {"no.such": 1})
    with pytest.raises(KeyError):
        NodeConfig.from_params({k: v for k, v in p.items() if k != "model.dim"})
    with pytest.raises(KeyError, match="no.such"):
        cfg.set("no.such", 1)


def test_the_engine_hands_out_its_sections_by_reference_and_a_set_reaches_the_part():
    from airloop_ros.pipeline.engine import Engine

    eng = Engine(TINY | {"verification.enabled": True, "fleet.enabled": True, "fleet.robot_id": "r1"})
    try:
        c = eng.config
        assert eng.worker.retrieval_cfg is c.retrieval and eng.verifier.cfg is c.verification
        assert eng.trainer.training_cfg is c.training and eng.reembedder.cfg is c.reembed
        assert eng.fleet.gate is c.retrieval
        c.set("retrieval.min_similarity", 0.25)
        c.set("verification.shed_queue", 5)
        c.set("training.enabled", False)
        assert eng.worker.retrieval_cfg.min_similarity == 0.25
        assert eng.fleet.min_similarity == 0.25 and eng.verifier.cfg.shed_queue == 5
        assert eng.status()["training_enabled"] is False and eng.p["retrieval.min_similarity"] == 0.25
    finally:
        eng.stop()


def test_the_verifier_owns_how_many_matches_retrieval_fetches_for_it():
    from airloop_ros.pipeline.engine import Engine

    over = {"retrieval.max_candidates": 2, "verification.top_k": 5}
    eng = Engine(TINY | over | {"verification.enabled": True})
    try:
        assert eng.verifier.fetch_count() == eng.worker.fetch_count() == 5
    finally:
        eng.stop()
    eng = Engine(TINY | over)   # no verifier: what is published is what is fetched
    try:
        assert eng.verifier is None and eng.worker.fetch_count() == 2
    finally:
        eng.stop()


def test_a_runtime_change_set_by_the_node_reaches_the_parts_holding_the_section(ros):
    from rclpy.parameter import Parameter

    node = ros.airloop(training__enabled=False, verification__enabled=True)
    eng = node.engine
    assert RUNTIME >= {"retrieval.min_similarity", "verification.shed_queue", "diagnostics.stale_after_s"}
    r = node.set_parameters([Parameter("retrieval.min_similarity", value=0.5),
                             Parameter("verification.shed_queue", value=3),
                             Parameter("training.idle_after_s", value=12.0),
                             Parameter("diagnostics.stale_after_s", value=7.0)])
    assert all(x.successful for x in r), [x.reason for x in r]
    assert eng.worker.retrieval_cfg.min_similarity == 0.5
    assert eng.verifier.cfg.shed_queue == 3
    assert eng.trainer.training_cfg.idle_after_s == 12.0
    assert eng.config.diagnostics.stale_after_s == 7.0
    r = node.set_parameters([Parameter("keyframes.min_distance_m", value=2.0)])
    assert not r[0].successful and eng.config.keyframes.min_distance_m == TINY["keyframes.min_distance_m"]


def test_the_backend_sets_a_runtime_change_on_its_sections(ros):
    from rclpy.parameter import Parameter

    from airloop_ros.backend.pose_graph_node import PoseGraphNode

    node = ros.add(PoseGraphNode(context=ros.context))
    assert node.cfg.candidates.use_unverified is False
    r = node.set_parameters([Parameter("candidates.use_unverified", value=True),
                             Parameter("graph.hold_sigma_m", value=3.0)])
    assert all(x.successful for x in r), [x.reason for x in r]
    assert node.cfg.candidates.use_unverified is True and node.graph.hold_sigma_m == 3.0
    assert not node.set_parameters([Parameter("odom.gap_s", value=2.0)])[0].successful


def test_the_flat_dict_entry_points_benches_call_still_take_the_flat_dict(tmp_path):
    """bench/ (not changed with the sections) builds these from ``validate(...)`` dicts."""
    import logging
    import threading

    from airloop_ros.pipeline.records import embed_snapshot
    from airloop_ros.pipeline.reembedder import Reembedder
    from airloop_ros.pipeline.retrieval import RetrievalState
    from airloop_ros.ros.stats import Stats
    from airloop_ros.settings import ReembedConfig, learner_config
    from airloop_ros.storage.database import KeyframeDatabase
    from airloop_ros.pipeline.training.state_file import read_state, write_state
    from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot

    p = validate(TINY | {"reembed.batch_size": 7})
    learner = learner_from_params(p)
    assert learner.learner_config == learner_config(p) == learner_config(NodeConfig.from_params(p))
    snap = make_snapshot(learner)
    r = RetrievalState(KeyframeDatabase(p["model.dim"], True, 90, keep_thumbnails=True), snap, True)
    re = Reembedder(p, r, Stats(), logging.getLogger("test"), embed_snapshot, lambda: snap, threading.Event())
    assert isinstance(re.cfg, ReembedConfig) and re.cfg.batch_size == 7
    write_state(str(tmp_path / "s.ckpt"), learner.state_dict(), r.db.state_arrays())
    assert read_state(str(tmp_path / "s.ckpt"), p).db is not None
