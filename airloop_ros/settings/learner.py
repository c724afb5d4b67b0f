"""The learner's arguments from the parameters: every entry with a ``learner_field``, and the lambdas
``training.lambda_scale`` gives (one mapping, used by the node, the learner process and the benches)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from airloop_core.learner import LearnerConfig
from airloop_core.methods import scaled_lambdas
from airloop_ros.settings.table import PARAMS

__all__ = ["learner_config"]


def learner_config(p) -> LearnerConfig:
    """The learner's arguments from validated parameters (a flat dict or a
    :class:`~airloop_ros.settings.sections.NodeConfig`); no lambdas at scale 1, so the method's
    defaults apply."""
    get = p.__getitem__ if isinstance(p, Mapping) else p.get
    kw: dict[str, Any] = {s.learner_field: get(s.name) for s in PARAMS if s.learner_field}
    scale = get("training.lambda_scale")
    if scale != 1.0:
        kw["lambdas"] = scaled_lambdas(kw["method"], scale, kw["variant"])
    return LearnerConfig(**kw)
