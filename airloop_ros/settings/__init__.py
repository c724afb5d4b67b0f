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

``airloop_ros.params`` is an alias of this package (benches and tests import it).
"""

from .config_base import Config, Section
from .learner import learner_config
from .ros import ros_descriptor, runtime_changes
from . import sections as _sections
from .sections import *  # noqa: F403 (the section dataclasses)
from .sections import NodeConfig, node_config
from .spec import ParamSpec, defaults
from .table import PARAMS, RUNTIME, TUNED
from .validate import check_memory_fits, read_params_file, validate
from .yaml_doc import yaml_text

__all__ = ["Config", "NodeConfig", "PARAMS", "ParamSpec", "RUNTIME", "Section", "TUNED", "check_memory_fits",
           "defaults", "learner_config", "node_config", "read_params_file", "ros_descriptor", "runtime_changes",
           "validate", "yaml_text"] + [n for n in _sections.__all__ if n not in ("NodeConfig", "node_config")]
