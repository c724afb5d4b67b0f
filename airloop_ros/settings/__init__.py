"""The node's configuration: the one parameter table and what is derived from it.

============================  ==============================================================
module                        owns
============================  ==============================================================
``spec``                      :class:`ParamSpec` (one table entry), :func:`defaults`
``table`` (+ ``table_*``)     :data:`PARAMS` (in four parts, YAML order), :data:`RUNTIME`
``validate``                  :func:`validate`, :func:`check_memory_fits`, :func:`read_params_file`
``ros``                       :func:`ros_descriptor`, :func:`runtime_changes`
``yaml_doc``                  :func:`yaml_text` (airloop_ros/config/airloop.yaml)
``learner``                   :func:`learner_config` (parameters -> LearnerConfig)
``config_base``               the table -> typed sections machinery (:class:`Config`)
``sections``                  :class:`NodeConfig` and its section dataclasses
``backend``                   the pose-graph backend's table and :class:`BackendConfig`
============================  ==============================================================

``python -m airloop_ros.settings > airloop_ros/config/airloop.yaml`` regenerates the parameter file.
"""

from airloop_ros.settings import sections as _sections
from airloop_ros.settings.config_base import Config, Section
from airloop_ros.settings.learner import learner_config
from airloop_ros.settings.ros import ros_descriptor, runtime_changes
from airloop_ros.settings.sections import *  # noqa: F403 (the section dataclasses)
from airloop_ros.settings.sections import NodeConfig, node_config
from airloop_ros.settings.spec import ParamSpec, defaults
from airloop_ros.settings.table import PARAMS, RUNTIME, TUNED
from airloop_ros.settings.validate import check_memory_fits, read_params_file, validate
from airloop_ros.settings.yaml_doc import yaml_text

__all__ = ["Config", "NodeConfig", "PARAMS", "ParamSpec", "RUNTIME", "Section", "TUNED", "check_memory_fits",
           "defaults", "learner_config", "node_config", "read_params_file", "ros_descriptor", "runtime_changes",
           "validate", "yaml_text"] + [n for n in _sections.__all__ if n not in ("NodeConfig", "node_config")]
