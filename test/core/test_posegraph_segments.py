"""A session folder holds one TUM file per connected segment: untied segments share no frame, so
one file of all of them would mislead evo's aligned APE."""

from __future__ import annotations

import json

import numpy as np
import pytest

from airloop_core.geometry import relative_pose
from airloop_core.posegraph import PoseGraph
from airloop_core.posegraph.io import read_session, read_tum, segment_files, write_session

TRUTH = [np.array([float(i), 0, 0, 0, 0, 0, 1]) for i in range(8)]


def _two_segments() -> PoseGraph:
    """Keyframes 0..3, then a 50 m odometry jump: 4..7 start a segment no loop ties (yet)."""
    odom = [p.copy() for p in TRUTH[:4]] + [p - np.array([50.0, 0, 0, 0, 0, 0, 0]) for p in TRUTH[4:]]
    g = PoseGraph(robust_kernel="none")
    for i, p in enumerate(odom):
        g.add_keyframe(10 + i, 100.0 + i, p)
    assert g.n_segments == 2 and g.groups().tolist() == [0] * 4 + [1] * 4
    return g


def _tie(g: PoseGraph) -> None:
    # Two consistent loops between the segments (the first waits for the second).
    assert g.add_loop(15, 13, relative_pose(TRUTH[3], TRUTH[5]), np.eye(6) * 1e-6) == "held"
    assert g.add_loop(11, 17, relative_pose(TRUTH[7], TRUTH[1]), np.eye(6) * 1e-6) == "added"
    assert g.groups().tolist() == [0] * 8


def test_untied_segments_get_a_file_each_and_a_tie_merges_them(tmp_path):
    g = _two_segments()
    ids, stamps, poses = g.trajectory()
    out = g.write_session(tmp_path / "s")
    assert [f.name for f in segment_files(out)] == ["trajectory_segment_0.tum", "trajectory_segment_1.tum"]
    for k, part in enumerate((slice(0, 4), slice(4, 8))):
        st, p = read_tum(out / f"trajectory_segment_{k}.tum")
        np.testing.assert_array_equal(st, stamps[part])          # only its segment's keyframes
        np.testing.assert_allclose(p, poses[part], atol=1e-6)
    # trajectory.tum: the segment of the newest keyframe (the one the robot is in now)
    assert (out / "trajectory.tum").read_text() == (out / "trajectory_segment_1.tum").read_text()
    # the whole graph still reads back (poses from the g2o, stamps from odometry.tum) and loads
    r_ids, r_st, r_poses, _, _ = read_session(out)
    assert r_ids.tolist() == ids.tolist()
    np.testing.assert_array_equal(r_st, stamps)
    np.testing.assert_allclose(r_poses, poses, atol=1e-6)
    assert PoseGraph().load_session(*read_session(out)) == 8
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest) == {"pose_graph.g2o", "trajectory.tum", "odometry.tum", "trajectory_segment_0.tum",
                             "trajectory_segment_1.tum"}

    _tie(g)
    _, stamps, poses = g.trajectory()
    g.write_session(out)   # over the same folder: the earlier write's segment 1 must not survive
    assert [f.name for f in segment_files(out)] == ["trajectory_segment_0.tum"]
    st, p = read_tum(out / "trajectory_segment_0.tum")
    np.testing.assert_array_equal(st, stamps)
    np.testing.assert_allclose(p[:, 0], np.arange(8.0), atol=1e-3)   # one frame: the truth's
    assert (out / "trajectory.tum").read_text() == (out / "trajectory_segment_0.tum").read_text()
    assert "trajectory_segment_1.tum" not in json.loads((out / "manifest.json").read_text())
    read_session(out)
    assert not list(out.glob(".*tmp"))


def test_a_segment_file_of_another_write_is_refused_on_reading_and_removed_by_the_next_write(tmp_path):
    g = _two_segments()
    _tie(g)
    out = g.write_session(tmp_path / "s")
    stray = out / "trajectory_segment_3.tum"
    stray.write_text("100.0 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="trajectory_segment_3.tum is not in manifest.json"):
        read_session(out)
    keep = out / "trajectory_segment_x.tum"   # not a name the writer owns
    keep.write_text("mine\n")
    g.write_session(out)
    assert not stray.exists() and keep.read_text() == "mine\n"
    read_session(out)
    # a segment file that disagrees with its manifest (a write torn between files) is refused
    (out / "trajectory_segment_0.tum").write_text((out / "trajectory_segment_0.tum").read_text().splitlines()[0] + "\n")
    with pytest.raises(ValueError, match="trajectory_segment_0.tum does not match manifest.json"):
        read_session(out)
    (out / "manifest.json").unlink()   # without a manifest the files must still agree with each other
    with pytest.raises(ValueError, match="do not hold every keyframe exactly once"):
        read_session(out)


def test_a_folder_of_the_earlier_format_still_reads(tmp_path):
    # trajectory.tum of every keyframe (untied segments and all), no segment files
    g = _two_segments()
    ids, stamps, poses = g.trajectory()
    _, _, odom = g.odometry_trajectory()
    edges = [(a, b, p, c) for k, a, b, p, c in g.edges() if k != "prior"]
    out = write_session(tmp_path / "old", ids, stamps, poses, odom, edges)   # groups=None: one file
    for f in segment_files(out):
        f.unlink()
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({k: v for k, v in manifest.items() if "segment" not in k}))
    st, _ = read_tum(out / "trajectory.tum")
    assert len(st) == 8
    assert read_session(out)[0].tolist() == ids.tolist()


def test_groups_must_name_every_keyframe(tmp_path):
    g = _two_segments()
    ids, stamps, poses = g.trajectory()
    with pytest.raises(ValueError, match="one entry per keyframe"):
        write_session(tmp_path / "x", ids, stamps, poses, poses, [], groups=[0, 1])
