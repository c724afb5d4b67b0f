"""Alias of :mod:`airloop_ros.settings` (the parameter table, validation, the YAML, the typed sections).

Kept because bench/ and the tests import ``airloop_ros.params`` (``validate``, ``defaults``,
``read_params_file``, ``PARAMS``, ``learner_config``, ...), and because
``python -m airloop_ros.params > airloop_ros/config/airloop.yaml`` regenerates the parameter file
(whose header names this command). New code imports :mod:`airloop_ros.settings`.
"""

from __future__ import annotations

from .settings import (PARAMS, RUNTIME, TUNED, NodeConfig, ParamSpec, check_memory_fits, defaults,  # noqa: F401
                       learner_config, read_params_file, ros_descriptor, runtime_changes, validate, yaml_text)

__all__ = ["ParamSpec", "PARAMS", "defaults", "validate", "learner_config", "read_params_file", "yaml_text"]

if __name__ == "__main__":
    print(yaml_text(), end="")
