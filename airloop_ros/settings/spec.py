"""One parameter's entry in a table: name, default, description, range, choices (and its learner field).

The tables (:mod:`airloop_ros.settings.table`, the backend's :mod:`airloop_ros.settings.backend`) are
tuples of these; everything else (validation, ROS descriptors, the YAML, the typed sections) is derived.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["ParamSpec", "defaults"]


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    learner_field: str | None = None   # the LearnerConfig field this parameter sets


def defaults(specs: tuple[ParamSpec, ...] | None = None) -> dict[str, Any]:
    """name -> default of ``specs`` (default the node's table), lists copied."""
    if specs is None:
        from airloop_ros.settings.table import PARAMS as specs
    return {p.name: list(p.default) if isinstance(p.default, list) else p.default for p in specs}
