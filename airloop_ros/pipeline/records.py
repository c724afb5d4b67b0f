"""What the engine's parts hand each other: frames, snapshots, commands, retrieval results, candidates.

Plain records, below every part of :mod:`airloop_ros.pipeline.engine` (admission,
worker, trainer, re-embedder, candidate output, status): the parts import them
from here and never from the engine, so the engine composes the parts and no
import goes back up. :func:`sidecar_path` is here for the same reason: where
states written before one-file states kept their keyframe database (the
trainer still reads it; nothing writes it any more).
"""

from __future__ import annotations

import concurrent.futures as cf
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from airloop_core.model.embed import embed_frames

if TYPE_CHECKING:   # annotations only: the learner process imports this module without the index or the store
    from airloop_core.index import Match
    from airloop_ros.storage.database import KeyframeRecord

__all__ = ["Candidate", "Command", "Frame", "Matches", "Snapshot", "embed_snapshot", "sidecar_path"]


def sidecar_path(state_path: str) -> str:
    """Where an older (two-file) state kept its keyframe database, beside the learner file."""
    return f"{state_path}.keyframes.npz"


@dataclass(frozen=True)
class Candidate:
    """An accepted loop closure: the query keyframe revisits the match keyframe."""

    query_id: int
    query_stamp_ns: int
    query_frame_id: str
    query_pose: np.ndarray | None
    match_id: int
    match_stamp_ns: int
    match_pose: np.ndarray | None
    similarity: float
    environment: str
    model_version: int  # of the query descriptor
    latency_s: float  # image enqueue -> candidate ready (monotonic clock)
    # Geometric verification (airloop_ros.pipeline.verifier); unverified: no pose, no covariance.
    verified: bool = False
    relative_pose: np.ndarray | None = None  # T_match_query of the BODY poses, [x y z qx qy qz qw]
    covariance: np.ndarray | None = None  # 6x6 of xi in T_match_query = T_hat Exp(xi), (x y z rot_x rot_y rot_z)
    mode: str = ""  # 'rgbd' | 'mono' when verified
    match_model_version: int = 0  # of the match's stored descriptor (older while re-embedding catches up)
    source: str = "appearance"  # how the match was proposed: 'appearance' | 'proximity' (LoopCandidate.source)


@dataclass
class Frame:
    """An admitted image, queued for the worker."""

    stamp_ns: int
    frame_id: str
    rgb: np.ndarray  # model input size
    env: str  # the environment it was received in
    t_enqueue: float  # monotonic clock


@dataclass
class Snapshot:
    """An eval-mode copy of the learner's model and the training step it was taken at."""

    version: int
    model: torch.nn.Module


def embed_snapshot(snap: Snapshot, frames: np.ndarray) -> np.ndarray:
    """Descriptors (B, D) of uint8 ``frames`` with a snapshot's model (the worker's and re-embedder's)."""
    return embed_frames(snap.model, frames)


@dataclass
class Command:
    """A call run by the trainer thread between steps; the caller waits on ``future``."""

    fn: Callable
    future: cf.Future = field(default_factory=cf.Future)


@dataclass(frozen=True)
class Matches:
    """One keyframe's retrieval result, handed from the worker to what publishes it.

    ``frame`` is the keyframe's image as it was described (the thumbnail the
    database stores when thumbnails are kept); ``matches`` pairs each index
    match (best first) with the stored record of the matched keyframe. A
    stage that checks matches before they are published (geometric
    verification) takes this record and passes on the ones it keeps.
    """

    keyframe_id: int
    frame: Frame
    image: np.ndarray  # what the descriptor was computed from
    pose: np.ndarray | None
    model_version: int
    matches: tuple[tuple[Match, KeyframeRecord], ...]
    # the odometry's 6x6 pose covariance at the keyframe (ROS order); None: it had none
    pose_covariance: np.ndarray | None = None
    # one verification result per match (same order) once a verifier checked them; () = unchecked
    checks: tuple = ()
    # how each match was proposed (same order): "appearance" | "proximity"; () = all appearance
    sources: tuple = ()

    # indices of the matches that are older sessions' best for today's keyframe before the tie-in
    # (retrieval.older_session_top_k): verified besides the own top_k, published when accepted
    older: tuple = ()

    def source(self, i: int) -> str:
        return self.sources[i] if self.sources else "appearance"
