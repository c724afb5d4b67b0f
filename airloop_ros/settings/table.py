"""Every parameter of the node, in one table: the four parts in YAML order, and those a running node takes.

ROS-free so the engine, the demo, the bench and the tests share one table; the
node turns each entry into a declared parameter with a ParameterDescriptor
(:func:`airloop_ros.settings.ros.ros_descriptor`). Names with dots are nested in
YAML (``image: {topic: ...}``); the typed sections (:mod:`airloop_ros.settings.sections`)
are derived from the names.
"""

from __future__ import annotations

from airloop_ros.settings.spec import ParamSpec
from airloop_ros.settings.table_inputs import INPUTS
from airloop_ros.settings.table_learning import LEARNING, TUNED
from airloop_ros.settings.table_matching import MATCHING
from airloop_ros.settings.table_node import NODE

__all__ = ["BY_NAME", "PARAMS", "RUNTIME", "TUNED"]

PARAMS: tuple[ParamSpec, ...] = INPUTS + LEARNING + MATCHING + NODE

BY_NAME = {p.name: p for p in PARAMS}

# Parameters a running node takes at its next frame (each part reads them where it uses them);
# ros2 param set on any other is refused with a message saying it needs a restart.
RUNTIME = frozenset({"training.enabled",
                     "retrieval.min_similarity", "retrieval.min_similarity_other_environment",
                     "retrieval.older_session_top_k",
                     "verification.shed_queue", "training.idle_after_s", "training.idle_steps",
                     "diagnostics.stale_after_s"})
