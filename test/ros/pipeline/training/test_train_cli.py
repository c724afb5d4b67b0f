"""``airloop-train``: a saved node state consolidated offline (steps on its memory, database re-embedded)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from airloop_ros.pipeline.engine import Engine
from airloop_ros.testing import TINY, wait_for, wait_settled
from airloop_ros.testing.synthetic import circle_route, place_image
from airloop_ros.pipeline.training.train_cli import main

# little training while the state is made: the benchmark's schedule (one step owed per two keyframes)
PARAMS = dict(TINY, **{"verification.enabled": False, "training.steps_per_keyframe": 0.5,
                       "labels.pos_dist_m": 1.5, "labels.neg_dist_m": 4.0})


def _params_file(path, params):
    """A ROS parameter file (nested, keyed /**) of flat dotted parameters."""
    tree: dict = {}
    for name, value in params.items():
        *parents, leaf = name.split(".")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": tree}}))
    return path


@pytest.fixture
def saved(tmp_path):
    """A state with keyframes in its memory and database; returns it, its params file, its model version."""
    state = tmp_path / "state.ckpt"
    eng = Engine({**PARAMS, "state_path": str(state)})
    eng.start()
    for stamp, pose, k, v in circle_route(16, 2.0, t0_s=10.0):
        ns = int(round(stamp * 1e9))
        eng.submit_pose(ns, pose)
        eng.submit_image(ns, "cam", place_image(k, v, (60, 80)))
        wait_settled(eng)
    wait_for(lambda: eng.stats.counts().get("memory_pushes", 0) == len(eng.db), 20, "memory filled")
    v0 = eng.save_state(include_memory=True)["model_version"]
    eng.stop(final_save=False)
    return state, _params_file(tmp_path / "params.yaml", PARAMS), v0


def test_consolidation_trains_on_the_saved_memory_and_reembeds_the_database(saved, tmp_path, capsys):
    state, params, v0 = saved
    out = tmp_path / "consolidated.ckpt"
    assert main([str(state), "--steps", "6", "--params-file", str(params), "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["steps"] == 6 and report["model_version"] == v0 + 6 and report["reembedded"]
    # the next node starts from one consistent pair: the trained model and a database at its version
    eng = Engine({**PARAMS, "state_path": str(out)})
    try:
        assert eng.learner_version() == v0 + 6 and eng.db.version == v0 + 6
        assert set(eng.db.versions().tolist()) == {v0 + 6}
        before = Engine({**PARAMS, "state_path": str(state)})
        try:  # the input state is untouched and its weights differ from the trained ones
            assert before.learner_version() == v0 and len(eng.db) == len(before.db) > 0
            # the memory is kept for the next consolidation
            assert len(eng.trainer.learner.memory) == len(before.trainer.learner.memory) > 0
            a = next(iter(before.learner.model.state_dict().values()))
            changed = [not np.array_equal(v.numpy(), before.learner.model.state_dict()[k].numpy())
                       for k, v in eng.learner.model.state_dict().items() if v.is_floating_point()]
            assert any(changed) and a is not None
        finally:
            before.stop(final_save=False)
    finally:
        eng.stop(final_save=False)


def test_bad_input_is_refused_with_what_was_wrong(saved, tmp_path, capsys):
    state, params, _ = saved
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing.ckpt"), "--steps", "3"])
    assert "no state file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(state), "--steps", "-1", "--params-file", str(params)])
    assert "--steps must be >= 0" in capsys.readouterr().err
    # a state saved without its memory has nothing to train on
    eng = Engine({**PARAMS, "state_path": str(state)})
    bare = tmp_path / "bare.ckpt"
    eng.trainer.save(str(bare), include_memory=False)
    eng.stop(final_save=False)
    assert main([str(bare), "--steps", "3", "--params-file", str(params)]) == 2
    assert "holds no training memory" in capsys.readouterr().err
