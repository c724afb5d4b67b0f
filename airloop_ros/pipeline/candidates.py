"""Candidate output: a keyframe's matches -> one :class:`Candidate` each, to ``on_candidate``.

The last stage of the worker's path, called on the worker thread with the
:class:`~airloop_ros.pipeline.records.Matches` of one keyframe. A stage that checks
matches first (geometric verification) is built with this output as the place
it passes the kept matches on to, and is handed to the worker as its
``on_matches`` instead. State: ``on_candidate`` only (set before start or
replaced whole; a reference swap is atomic). Matches that a verifier checked
(``Matches.checks``) become verified candidates with the verifier's body-frame
pose and covariance when accepted. A match against another robot's shared
keyframe (:class:`~airloop_ros.fleet.wire.SharedKeyframe`, ``fleet.enabled``)
becomes an :class:`InterRobotCandidate`: ``query_robot`` this robot's id,
``match_robot`` the other's, no match pose (it lives in the other robot's
odometry frame).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from airloop_ros.fleet.wire import SharedKeyframe
from airloop_ros.pipeline.records import Candidate, Matches
from airloop_ros.ros.stats import Stats

__all__ = ["CandidateOutput", "InterRobotCandidate"]


@dataclass(frozen=True)
class InterRobotCandidate(Candidate):
    """A candidate whose match is another robot's keyframe (LoopCandidate query_robot / match_robot)."""

    query_robot: str = ""
    match_robot: str = ""


class CandidateOutput:
    """``robot_id``: this robot's fleet id, the ``query_robot`` of inter-robot candidates."""

    def __init__(self, stats: Stats, on_candidate: Callable[[Candidate], None] | None = None, robot_id: str = ""):
        self.stats = stats
        self.on_candidate = on_candidate or (lambda c: None)
        self.robot_id = robot_id

    def __call__(self, result: Matches) -> None:
        f = result.frame
        checks = result.checks or (None,) * len(result.matches)
        for i, ((m, rec), check) in enumerate(zip(result.matches, checks)):
            verified = check is not None and check.accepted
            fields = dict(verified=verified, relative_pose=check.pose7 if verified else None,
                          covariance=np.asarray(check.covariance, np.float64) if verified else None,
                          mode=(check.mode or "") if verified else "", source=result.source(i),
                          match_model_version=int(rec.model_version if isinstance(rec, SharedKeyframe) else rec.version))
            if isinstance(rec, SharedKeyframe):
                fields.update(query_robot=self.robot_id, match_robot=rec.robot_id)
                self.stats.count("candidates_inter_robot")
            make = InterRobotCandidate if isinstance(rec, SharedKeyframe) else Candidate
            c = make(result.keyframe_id, f.stamp_ns, f.frame_id, result.pose, m.id, rec.stamp_ns, rec.pose,
                     float(m.similarity), f.env, result.model_version, time.monotonic() - f.t_enqueue, **fields)
            self.stats.count("candidates")
            if verified:
                self.stats.count("candidates_verified")
            self.stats.count(f"candidates_source.{c.source}")
            self.on_candidate(c)
