"""Candidate output: one Candidate per kept match, fields from the query frame and the match record."""

from __future__ import annotations

import numpy as np

from airloop_core.index import Match
from airloop_ros.pipeline.candidates import CandidateOutput
from airloop_ros.pipeline.records import Frame, Matches
from airloop_ros.ros.stats import Stats
from airloop_ros.storage.database import KeyframeRecord


def test_each_match_becomes_a_candidate_in_order():
    pose_q, pose_m = np.arange(7.0), np.ones(7)
    frame = Frame(5_000, "cam", np.zeros((4, 4, 3), np.uint8), "office", t_enqueue=0.0)
    recs = [KeyframeRecord(1, 1_000, 1e-6, "office", pose_m, "cam", 3), KeyframeRecord(2, 2_000, 2e-6, "office",
                                                                                       None, "cam", 3)]
    result = Matches(9, frame, frame.rgb, pose_q, 3, ((Match(1, 1e-6, 0.9), recs[0]), (Match(2, 2e-6, 0.8), recs[1])))
    got, stats = [], Stats()
    CandidateOutput(stats, got.append)(result)
    assert [(c.query_id, c.match_id, c.similarity) for c in got] == [(9, 1, 0.9), (9, 2, 0.8)]
    c = got[0]
    assert (c.query_stamp_ns, c.match_stamp_ns, c.environment, c.model_version) == (5_000, 1_000, "office", 3)
    assert c.query_pose is pose_q and c.match_pose is pose_m and got[1].match_pose is None
    assert c.latency_s > 0 and stats.counts()["candidates"] == 2
    CandidateOutput(stats)(result)  # without a callback: counted, nothing else
    assert stats.counts()["candidates"] == 4


def test_checked_matches_carry_the_verifier_pose_and_covariance_when_accepted():
    from airloop_core.geometry import pose_to_matrix
    from airloop_core.verification import VerificationResult

    frame = Frame(5_000, "cam", np.zeros((4, 4, 3), np.uint8), "office", t_enqueue=0.0)
    rec = KeyframeRecord(1, 1_000, 1e-6, "office", np.r_[0, 0, 0, 0, 0, 0, 1.0], "cam", 3)
    pose = np.r_[1.0, 2.0, 0.5, 0.0, 0.0, np.sin(0.2), np.cos(0.2)]
    cov = np.diag([0.01, 0.02, 0.03, 1e-4, 2e-4, 3e-4])
    ok = VerificationResult(True, "ok", pose_to_matrix(pose), cov, mode="rgbd")
    no = VerificationResult(False, "too_few_inliers", pose_to_matrix(pose), cov, mode="rgbd")
    result = Matches(9, frame, frame.rgb, None, 3, ((Match(1, 1e-6, 0.9), rec), (Match(1, 1e-6, 0.8), rec)),
                     checks=(ok, no))
    got, stats = [], Stats()
    CandidateOutput(stats, got.append)(result)
    a, b = got
    assert a.verified and a.mode == "rgbd"
    np.testing.assert_allclose(a.relative_pose, pose, atol=1e-12)
    np.testing.assert_array_equal(a.covariance, cov)
    # a rejected check publishes as unverified: no pose, no covariance
    assert not b.verified and b.relative_pose is None and b.covariance is None and b.mode == ""
    assert stats.counts()["candidates_verified"] == 1 and stats.counts()["candidates"] == 2


def test_a_match_described_by_an_older_model_says_so():
    # the query was described with model 5; the match's stored descriptor is still at 3 (re-embedding
    # catches up a slice at a time): the candidate carries both
    frame = Frame(5_000, "cam", np.zeros((4, 4, 3), np.uint8), "office", t_enqueue=0.0)
    old = KeyframeRecord(1, 1_000, 1e-6, "office", None, "cam", 3)
    new = KeyframeRecord(2, 2_000, 2e-6, "office", None, "cam", 5)
    got = []
    CandidateOutput(Stats(), got.append)(Matches(9, frame, frame.rgb, None, 5,
                                                 ((Match(1, 1e-6, 0.9), old), (Match(2, 2e-6, 0.8), new))))
    assert [(c.model_version, c.match_model_version) for c in got] == [(5, 3), (5, 5)]
