"""Descriptor matching: correct correspondences on real frames, ratio and mutual filters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from airloop_core.geometry import pose_to_matrix, relative_pose
from airloop_core.verification.features import FeatureConfig, FeatureExtractor
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA as B
from airloop_core.verification.matching import match_features
from airloop_core.verification.rgbd import backproject, project
from bags_tools.synth import world


@pytest.fixture(scope="module")
def views():
    env = world.SynthEnvironment(1, "meadow_summer", 500)
    frames = {i: env.render(i) for i in (100, 101)}
    return env, frames


def _correct_fraction(env, fm, fq, m, q, iq, im):
    """Fraction of matches (with depth in m) that land within 3 px of the ground-truth projection."""
    T = np.linalg.inv(np.linalg.inv(B) @ pose_to_matrix(relative_pose(env.camera_poses[m], env.camera_poses[q])) @ B)
    ok = fm.valid_depth[im]
    Xq = backproject(fm.keypoints[im[ok]], fm.depth[im[ok]], env.K) @ T[:3, :3].T + T[:3, 3]
    front = Xq[:, 2] > 0
    err = np.linalg.norm(project(Xq[front], env.K) - fq.keypoints[iq[ok]][front], axis=1)
    return float(np.mean(err < 3.0)), int(ok.sum())


@pytest.mark.parametrize("kind", ["orb", "sift"])
def test_matches_of_neighbouring_frames_are_mostly_correct(views, kind):
    env, frames = views
    ext = FeatureExtractor(FeatureConfig(kind=kind))
    fm, fq = ext.extract(*frames[100]), ext.extract(*frames[101])
    iq, im = match_features(fq, fm)
    assert iq.dtype == np.int64 and len(iq) == len(im)
    assert len(set(im.tolist())) == len(im)  # mutual: one-to-one
    frac, n = _correct_fraction(env, fm, fq, 100, 101, iq, im)
    assert n >= 20 and frac > 0.6, (frac, n)  # chance level is ~0; RANSAC removes the rest


def test_ratio_and_mutual_filters_remove_matches_and_raise_precision(views):
    env, frames = views
    ext = FeatureExtractor()
    fm, fq = ext.extract(*frames[100]), ext.extract(*frames[101])
    loose = match_features(fq, fm, ratio=None, mutual=False)
    strict = match_features(fq, fm, ratio=0.7, mutual=True)
    assert len(loose[0]) == len(fq) and len(strict[0]) < len(loose[0])
    f_loose, _ = _correct_fraction(env, fm, fq, 100, 101, *loose)
    f_strict, _ = _correct_fraction(env, fm, fq, 100, 101, *strict)
    assert f_strict > f_loose


def test_degenerate_and_bad_input(views):
    _, frames = views
    orb = FeatureExtractor().extract(frames[100][0])
    sift = FeatureExtractor(FeatureConfig(kind="sift", n_features=50)).extract(frames[100][0])
    with pytest.raises(ValueError, match="cannot match"):
        match_features(orb, sift)
    with pytest.raises(TypeError):
        match_features(orb, orb.descriptors)
    with pytest.raises(ValueError, match="ratio"):
        match_features(orb, orb, ratio=1.5)
    empty = dataclasses.replace(orb, keypoints=orb.keypoints[:0], descriptors=orb.descriptors[:0],
                                colours=orb.colours[:0])
    iq, im = match_features(empty, orb)
    assert iq.shape == (0,) and im.shape == (0,)
