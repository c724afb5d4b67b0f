"""bench.cross_season: a tiny real run (the node's learner trains; JSON keys and ranges) and bad inputs."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from bench import cross_season

SEASONS = ("summer", "winter")


@pytest.fixture(scope="module")
def tiny_route(tmp_path_factory, request):
    """40 consecutive real Nordland places of both seasons (20 to train, 20 to test)."""
    shared = request.getfixturevalue("shared_data")
    src = shared / "nordland64"
    if not all((src / s).is_dir() for s in SEASONS):
        pytest.skip(f"real data not available: {src} lacks summer/ or winter/")
    names = sorted(p.name for p in (src / "summer").glob("*.png"))[300:340]
    root = tmp_path_factory.mktemp("route")
    for s in SEASONS:
        (root / s).mkdir()
        for n in names:
            shutil.copy(src / s / n, root / s / n)
    return root


def _write_pngs(folder, names):
    folder.mkdir(parents=True)
    img = np.zeros((8, 16, 3), np.uint8)
    for n in names:
        assert cv2.imwrite(str(folder / n), img)


def _error(argv) -> str:
    with pytest.raises(SystemExit) as e:
        cross_season.main(argv)
    return str(e.value.code)


def test_tiny_real_run_trains_the_nodes_learner(tiny_route, tmp_path, monkeypatch):
    built = []
    real = cross_season.learner_from_params

    def spy(p):
        learner = real(p)
        built.append((p, learner))
        return learner

    monkeypatch.setattr(cross_season, "learner_from_params", spy)
    out = tmp_path / "sub" / "r.json"
    cross_season.main(["--data", str(tiny_route), "--seeds", "0", "1", "--steps", "6", "--json", str(out),
                       "--quiet"])
    r = json.loads(out.read_text())

    s = r["summary"]
    assert 0.0 <= s["learning_r1"] <= 1.0 and 0.0 <= s["frozen_r1"] <= 1.0
    assert set(s["paired"]) >= {"mean", "low", "high"}
    assert s["paired"]["low"] <= s["paired"]["mean"] <= s["paired"]["high"]
    assert [row["seed"] for row in r["seeds"]] == [0, 1]
    diffs = [row["learning_r1"] - row["frozen_r1"] for row in r["seeds"]]
    assert s["paired"]["mean"] == pytest.approx(np.mean(diffs))
    assert s["learning_r1"] == pytest.approx(np.mean([row["learning_r1"] for row in r["seeds"]]))
    assert r["args"]["seeds"] == [0, 1] and r["args"]["steps"] == 6 and r["wall_s"] > 0
    assert r["data"]["train_places"] == [0, 19] and r["data"]["eval_places"] == [20, 39]
    for row in r["seeds"]:
        assert row["steps_run"] == row["model_version"] == 6
        assert row["ties"] == 20 and row["memory"] == 40
        assert row["weight_change"] > 0   # the steps moved the weights
        assert row["environments"] == ["summer", "winter"]

    # One learner for the shared trunk, then one per seed: the node's, with its parameters.
    seeds = built[1:]
    assert [p["training.seed"] for p, _ in seeds] == [0, 1]
    for p, learner in seeds:
        assert p["training.reset_memory_per_env"] is False and p["training.store"] == "features"
        assert learner.version == 6 and len(learner.memory) == 40
        # every stored keyframe has its cross-season tie as a positive
        assert (learner.memory.positive_counts >= 1).all()


def test_no_steps_learning_equals_frozen(tiny_route):
    args = cross_season.build_parser().parse_args(["--data", str(tiny_route), "--seeds", "3", "--steps", "0",
                                                   "--quiet"])
    r = cross_season.run(args)
    row = r["seeds"][0]
    assert row["steps_run"] == 0 and row["weight_change"] == 0.0
    assert row["learning_r1"] == row["frozen_r1"]
    assert r["summary"]["paired"]["low"] is None   # one seed: no interval (and valid JSON)
    json.dumps(r, allow_nan=False)


def test_missing_folders_are_named(tmp_path):
    assert "does not exist" in _error(["--data", str(tmp_path / "nowhere")])
    _write_pngs(tmp_path / "summer", [f"images-{i:05d}.png" for i in range(40)])
    msg = _error(["--data", str(tmp_path)])
    assert "missing season folder" in msg and "winter" in msg


def test_mismatched_names_are_named(tmp_path):
    _write_pngs(tmp_path / "summer", ["a.png", "b.png", "same.png"])
    _write_pngs(tmp_path / "winter", ["a.png", "c.png", "same.png"])
    msg = _error(["--data", str(tmp_path)])
    assert "file names differ" in msg and "b.png" in msg and "c.png" in msg


def test_too_few_frames_is_named(tmp_path):
    names = [f"images-{i:05d}.png" for i in range(10)]
    for s in SEASONS:
        _write_pngs(tmp_path / s, names)
    msg = _error(["--data", str(tmp_path)])
    assert "too few frames" in msg and "10" in msg and str(cross_season.min_frames("test")) in msg
    assert cross_season.min_frames("validation") > cross_season.min_frames("test")


def test_unreadable_image_is_named(tmp_path):
    names = [f"images-{i:05d}.png" for i in range(cross_season.min_frames("test"))]
    for s in SEASONS:
        _write_pngs(tmp_path / s, names)
    (tmp_path / "winter" / names[5]).write_bytes(b"not a png")
    msg = _error(["--data", str(tmp_path), "--steps", "1"])
    assert "unreadable image" in msg and names[5] in msg and "winter" in msg
