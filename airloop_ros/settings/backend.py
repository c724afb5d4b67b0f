"""The pose-graph backend's (``airloop_pose_graph``) parameters: its table and its typed sections.

Declared as the node's are (:class:`~airloop_ros.settings.spec.ParamSpec`, validated by
:func:`~airloop_ros.settings.validate.validate` with ``SPECS``); the graph settings take their
defaults from :class:`airloop_core.posegraph.PoseGraph`'s signature (:func:`graph_default`), not
repeated here. :class:`BackendConfig` is built once at configure; ``RUNTIME`` ones a running backend
takes (``ros2 param set``), the rest need a restart.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import ClassVar

from airloop_core.posegraph import PoseGraph
from airloop_core.posegraph.graph import ROBUST_KERNELS
from airloop_ros.settings.config_base import Config, Section, bind
from airloop_ros.settings.spec import ParamSpec

__all__ = ["BackendConfig", "PARAMS", "RUNTIME", "SPECS", "graph_default"]


def graph_default(name: str):
    """PoseGraph's own default for ``name``: one home for the backend's graph settings."""
    return inspect.signature(PoseGraph.__init__).parameters[name].default


_graph = graph_default

SPECS = (
    ParamSpec("keyframes.topic", "airloop_node/keyframes", "airloop_msgs/Keyframe topic (relative: in the namespace)."),
    ParamSpec("candidates.topic", "airloop_node/loop_candidates", "airloop_msgs/LoopCandidate topic."),
    ParamSpec("candidates.use_unverified", False, "Also add candidates without geometric verification."),
    ParamSpec("odom.topic", "odom", "nav_msgs/Odometry, watched for gaps, resets and frame changes."),
    ParamSpec("odom.gap_s", 1.0, "An odometry silence longer than this before a keyframe inflates its edge.",
              1e-6, 3600.0),
    ParamSpec("graph.robust_kernel", _graph("robust_kernel"), "Robust kernel of loop edges.",
              choices=ROBUST_KERNELS),
    ParamSpec("graph.robust_param", _graph("robust_param"), "The kernel's parameter.", 1e-6, 1e6),
    ParamSpec("graph.consistency_gate", _graph("consistency_gate"), "Chi-square (6 dof) a loop's residual must "
              "stay under given the graph's uncertainty; 0 = off.", 0.0, 1e9),
    ParamSpec("graph.max_speed_mps", _graph("max_speed_mps"), "Faster motion between keyframes is an odometry "
              "jump: a new segment.", 1e-3, 1e6),
    ParamSpec("graph.stamp_tolerance_s", _graph("stamp_tolerance_s"), "A loop's stamps must match its keyframes' "
              "within this.", 0.0, 10.0),
    ParamSpec("graph.hold_sigma_m", _graph("hold_sigma_m"), "A loop the graph predicts looser than this waits "
              "for a second consistent one.", 1e-6, 1e6),
    ParamSpec("graph.hold_keyframes", _graph("hold_keyframes"), "Keyframes a held loop waits.", 1, 1000000),
    ParamSpec("graph.max_stamp_jump_s", _graph("max_stamp_jump_s"), "A keyframe this far ahead waits for the next "
              "to confirm it.", 1e-3, 1e12),
    ParamSpec("graph.max_id_jump", _graph("max_id_jump"), "A keyframe id this far ahead waits for the next to "
              "confirm it.", 1, 2**62),
    ParamSpec("graph.load_dir", "", "Start from an earlier session's folder (this node's output.dir then)."),
    ParamSpec("map_frame", "map", "Frame of ~/path and of the map <- odom correction."),
    ParamSpec("tf.enabled", True, "Broadcast map_frame -> odometry frame on /tf (tf2_msgs/TFMessage); false when "
              "another node owns that transform."),
    ParamSpec("tf.publish_rate_hz", 20.0, "Rate of the /tf broadcast (steady clock); 0 = none.", 0.0, 1000.0),
    ParamSpec("tf.future_dating_s", 0.1, "Added to the newest odometry stamp to stamp /tf (slam_toolbox's "
              "transform_timeout), so lookups at the newest odometry stamp need no extrapolation.", 0.0, 10.0),
    ParamSpec("output.dir", "", "Where the graph and trajectories are written at shutdown and by ~/write."),
    ParamSpec("output.allow_any_path", False, "Let ~/write write outside output.dir."),
    ParamSpec("diagnostics.period_s", 1.0, "Seconds between /diagnostics messages.", 1e-3, 3600.0),
    ParamSpec("lifecycle.managed", False, "Managed (lifecycle) mode: wait for configure (loads graph.load_dir) "
              "and activate; deactivate stops processing and publishing, cleanup writes output.dir. False: "
              "configure and activate at start."),
)
PARAMS = {spec.name: spec.default for spec in SPECS}
RUNTIME = frozenset({"candidates.use_unverified", "graph.consistency_gate", "graph.hold_sigma_m",
                     "tf.future_dating_s"})

section = dataclass(slots=True)


@section
class BackendKeyframesConfig(Section):
    topic: str


@section
class BackendCandidatesConfig(Section):
    topic: str
    use_unverified: bool


@section
class BackendOdomConfig(Section):
    topic: str
    gap_s: float


@section
class BackendGraphConfig(Section):
    """``graph.*``: :class:`~airloop_core.posegraph.PoseGraph`'s arguments, and the folder it starts from."""
    robust_kernel: str
    robust_param: float
    consistency_gate: float
    max_speed_mps: float
    stamp_tolerance_s: float
    hold_sigma_m: float
    hold_keyframes: int
    max_stamp_jump_s: float
    max_id_jump: int
    load_dir: str


@section
class BackendMapConfig(Section):
    """The undotted ``map_frame`` (-> ``frame``)."""
    frame: str


@section
class BackendTfConfig(Section):
    enabled: bool
    publish_rate_hz: float
    future_dating_s: float


@section
class BackendOutputConfig(Section):
    dir: str
    allow_any_path: bool


@section
class BackendDiagnosticsConfig(Section):
    period_s: float


@section
class BackendLifecycleConfig(Section):
    managed: bool


@bind
@dataclass(slots=True)
class BackendConfig(Config):
    """The backend's configuration, one attribute per section (as the node's
    :class:`~airloop_ros.settings.sections.NodeConfig`)."""

    TABLE: ClassVar = SPECS
    UNDOTTED: ClassVar = {"map_frame": ("map", "frame")}

    keyframes: BackendKeyframesConfig
    candidates: BackendCandidatesConfig
    odom: BackendOdomConfig
    graph: BackendGraphConfig
    map: BackendMapConfig
    tf: BackendTfConfig
    output: BackendOutputConfig
    diagnostics: BackendDiagnosticsConfig
    lifecycle: BackendLifecycleConfig
