"""airloop_bench.streams: the corridor's ground-truth file is read without running pickled code."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from airloop_bench.streams import Source, group_by_env, load_corridor, load_match_lists
from bags_tools.records import FrameRecord


class _RunsCode:
    """Pickles as a call of os.mkdir: loading it with plain pickle would create the folder."""

    def __init__(self, folder):
        self.folder = str(folder)

    def __reduce__(self):
        return (os.mkdir, (self.folder,))


def match_rows(rows) -> np.ndarray:
    a = np.empty((len(rows), 2), dtype=object)
    for k, (q, m) in enumerate(rows):
        a[k, 0], a[k, 1] = q, m
    return a


def corridor(tmp_path, n_ref=3, n_query=2):
    root = tmp_path / "corridor"
    for sub, n in (("ref", n_ref), ("query", n_query)):
        (root / sub).mkdir(parents=True)
        for k in range(n):
            img = np.full((8, 8, 3), 40 * k, np.uint8)
            assert cv2.imwrite(str(root / sub / f"{k:04d}.jpg"), img)
    return root


def test_corridor_layout_loads(tmp_path):
    root = corridor(tmp_path)
    np.save(root / "ground_truth_new.npy", match_rows([(0, [0, 1]), (np.int64(1), [np.int64(2)])]),
            allow_pickle=True)
    assert load_match_lists(root / "ground_truth_new.npy") == [(0, [0, 1]), (1, [2])]
    src = load_corridor(root)
    query, gt = src.explicit["corridor"]
    assert len(query) == 2 and gt.tolist() == [[True, True, False], [False, False, True]]


def test_real_corridor_file_loads(shared_data):
    rows = load_match_lists(shared_data / "corridor" / "ground_truth_new.npy")
    assert rows and all(isinstance(q, int) and all(isinstance(m, int) for m in ms) for q, ms in rows)


def test_crafted_object_array_is_refused_without_running_it(tmp_path):
    root = corridor(tmp_path)
    marker = tmp_path / "code_ran"
    np.save(root / "ground_truth_new.npy", match_rows([(0, _RunsCode(marker))]), allow_pickle=True)
    with pytest.raises(ValueError, match=r"refused to load: it refers to posix\.mkdir"):
        load_corridor(root)
    assert not marker.exists()


@pytest.mark.parametrize("make, msg", [
    (lambda p: np.savez(p, rows=np.arange(3)), "not a readable .npy"),
    (lambda p: np.save(p, np.arange(6).reshape(3, 2)), "as an object array, got dtype int64"),
    (lambda p: np.save(p, np.array([[0, "x"]], dtype=object), allow_pickle=True),
     "matches must be a list of indices, got str"),
    (lambda p: np.save(p, match_rows([(0.5, [1])]), allow_pickle=True), "row 0 query index must be an integer"),
    (lambda p: np.save(p, match_rows([(0, [True])]), allow_pickle=True), "reference index must be an integer"),
    (lambda p: np.save(p, np.array([0, 1], dtype=object), allow_pickle=True), r"expected an \(N, 2\) array"),
])
def test_other_layouts_are_refused(tmp_path, make, msg):
    path = tmp_path / "gt.npy"
    with open(path, "wb") as fh:
        make(fh)
    with pytest.raises(ValueError, match=msg):
        load_match_lists(path)


def test_out_of_range_indices_name_the_file(tmp_path):
    root = corridor(tmp_path)
    np.save(root / "ground_truth_new.npy", match_rows([(0, [5])]), allow_pickle=True)
    with pytest.raises(ValueError, match="ground_truth_new.npy: reference index 5 out of range 0..2"):
        load_corridor(root)


def test_environments_must_be_contiguous():
    rec = [FrameRecord(stamp=float(k), env=e, image=np.zeros((2, 2, 3), np.uint8), index=k) for k, e in enumerate("aab")]
    assert [n for n, _ in group_by_env(rec)] == ["a", "b"]
    with pytest.raises(ValueError, match="reappears"):
        group_by_env(rec + [FrameRecord(stamp=9.0, env="a", image=np.zeros((2, 2, 3), np.uint8), index=9)])
    with pytest.raises(ValueError, match="holds no frames"):
        Source(name="x", envs=[], label_kind="pose")
